"""Word-wise structure of the parametric bias: ``PB(verb, noun) ~ V[verb] + N[noun]``.

The paper's account of generalisation is that the PB space organises itself by verb and noun
(its Figure 5).  ``additive_fit`` fits that structure to the PBs of learned sentences by least
squares; its prediction for a composition never learned is where the structure puts it.
``fep analyse pb`` measures how well it holds; the planner's ``start='compose'`` starts an
unlearned sentence's PB there.  A verb is the verb with its direction or base (``Task.verb``:
``grasp``, ``move left``, ``put on green``), a noun the manipulated cube's colour.
"""

import numpy as np


def design(tasks, verbs, nouns):
    """Return the one-hot matrix (n, V + N) of the verb and the noun of each task."""
    x = np.zeros((len(tasks), len(verbs) + len(nouns)))
    for i, t in enumerate(tasks):
        x[i, verbs.index(t.verb)] = 1.0
        x[i, len(verbs) + nouns.index(t.noun)] = 1.0
    return x


def _estimable(tasks, verbs, nouns):
    """Return a function (verb, noun) -> whether V[verb] + N[noun] is fixed by ``tasks``.

    In a two-way additive model it is when verb and noun lie in one connected part of the
    bipartite graph of the fitted cells (any verb joined to any noun it was fitted with).
    """
    parent = {}

    def root(a):
        while parent.setdefault(a, a) != a:
            a = parent[a]
        return a
    for t in tasks:
        parent[root(('v', t.verb))] = root(('n', t.noun))
    seen = {('v', t.verb) for t in tasks} | {('n', t.noun) for t in tasks}
    return lambda verb, noun: (('v', verb) in seen and ('n', noun) in seen
                               and root(('v', verb)) == root(('n', noun)))


def additive_fit(pbs, tasks, verbs, nouns):
    """Fit ``PB ~ V[verb] + N[noun]`` by least squares; return a dict.

    Keys: ``r2`` (1 - residual / total sum of squares around the mean PB), ``r2_chance`` (its
    expected value for i.i.d. noise), ``predict(tasks)`` (the fitted sums; NaN rows for cells
    the fit does not determine) and ``estimable(verb, noun)``.
    """
    y = np.asarray(pbs, dtype=np.float64)
    x = design(tasks, verbs, nouns)
    coef, _, rank, _ = np.linalg.lstsq(x, y, rcond=None)
    res = float(((y - x @ coef) ** 2).sum())
    tot = float(((y - y.mean(0)) ** 2).sum())
    estimable = _estimable(tasks, verbs, nouns)

    def predict(cells):
        out = design(cells, verbs, nouns) @ coef
        out[[not estimable(t.verb, t.noun) for t in cells]] = np.nan
        return out
    n = len(y)
    return {'r2': 1.0 - res / tot if tot > 0 else 1.0,
            'r2_chance': (rank - 1) / (n - 1) if n > 1 else 1.0,
            'predict': predict, 'estimable': estimable}


def noun_in_verb_span(pbs, tasks, verbs, nouns):
    """Return how much of each noun contrast lies in the span of the verb contrasts, 0 to 1.

    The parts of the least-squares fit ``V[verb] + N[noun]``: for each noun but the first that
    the tasks hold, the length share of ``N[noun] - N[first]`` inside the span of the fitted
    ``V[verb] - V[first verb]``.  0: the noun can be read from a PB whatever its verb (the
    two lie on separate directions, as with ``pb_noun_dims``); near 1: a noun's change looks
    like a change of verb.  A dict noun -> share.
    """
    y = np.asarray(pbs, dtype=np.float64)
    coef = np.linalg.lstsq(design(tasks, verbs, nouns), y, rcond=None)[0]
    vs = [i for i, v in enumerate(verbs) if any(t.verb == v for t in tasks)]
    ns = [j for j, n in enumerate(nouns) if any(t.noun == n for t in tasks)]
    v_part, n_part = coef[:len(verbs)][vs], coef[len(verbs):][ns]
    _, s, vt = np.linalg.svd(v_part[1:] - v_part[0], full_matrices=False)
    span = vt[s > 1e-6 * max(s.max(initial=0.0), 1e-12)]
    shares = {}
    for j, d in zip(ns[1:], n_part[1:] - n_part[0]):
        norm = np.linalg.norm(d)
        shares[nouns[j]] = float(np.linalg.norm(span @ d) / norm) if norm > 0 else 0.0
    return shares
