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


def _components(tasks):
    """Return a function word -> its connected part of the bipartite graph of ``tasks``.

    A verb (``('v', verb)``) and a noun (``('n', noun)``) are joined by every task that has
    both; in a two-way additive model ``V[verb] + N[noun]`` is fixed by ``tasks`` when the
    two lie in one part, and contrasts between two verbs (or nouns) when they do.
    """
    parent = {}

    def root(a):
        while parent.setdefault(a, a) != a:
            a = parent[a]
        return a
    for t in tasks:
        parent[root(('v', t.verb))] = root(('n', t.noun))
    return root


def additive_fit(pbs, tasks, verbs, nouns, noun_dims=0):
    """Fit ``PB ~ V[verb] + N[noun]`` by least squares; return a dict.

    ``noun_dims`` k > 0 (``cfg.pb_noun_dims``): the blocks' structure, PB = [V[verb], N[noun]],
    the verb fitted on all dims but the last k and the noun on those.  Keys: ``r2`` (1 -
    residual / total sum of squares around the mean PB), ``r2_chance`` (its expected value for
    i.i.d. noise), ``predict(tasks)`` (the fitted sums; NaN rows for cells the fit does not
    determine), ``estimable(verb, noun)``, ``parts`` (V (verbs, D), N (nouns, D); zero rows for
    words the tasks lack) and ``component(word)`` (``_components``).
    """
    y = np.asarray(pbs, dtype=np.float64)
    x = design(tasks, verbs, nouns)
    nv, dim = len(verbs), y.shape[1]
    v_part, n_part = np.zeros((nv, dim)), np.zeros((len(nouns), dim))
    if noun_dims:
        v_part[:, :-noun_dims] = np.linalg.lstsq(x[:, :nv], y[:, :-noun_dims], rcond=None)[0]
        n_part[:, -noun_dims:] = np.linalg.lstsq(x[:, nv:], y[:, -noun_dims:], rcond=None)[0]
    else:
        coef = np.linalg.lstsq(x, y, rcond=None)[0]
        v_part, n_part = coef[:nv], coef[nv:]
    coef = np.concatenate([v_part, n_part])
    rank = np.linalg.matrix_rank(x)
    res = float(((y - x @ coef) ** 2).sum())
    tot = float(((y - y.mean(0)) ** 2).sum())
    root = _components(tasks)
    seen = {('v', t.verb) for t in tasks} | {('n', t.noun) for t in tasks}

    def estimable(verb, noun):
        if ('v', verb) not in seen or ('n', noun) not in seen:
            return False
        return bool(noun_dims) or root(('v', verb)) == root(('n', noun))

    def predict(cells):
        out = design(cells, verbs, nouns) @ coef
        out[[not estimable(t.verb, t.noun) for t in cells]] = np.nan
        return out
    n = len(y)
    return {'r2': 1.0 - res / tot if tot > 0 else 1.0,
            'r2_chance': (rank - 1) / (n - 1) if n > 1 else 1.0,
            'predict': predict, 'estimable': estimable, 'parts': (v_part, n_part),
            'component': root}


def noun_in_verb_span(fit, tasks, verbs, nouns):
    """Return how much of each noun's part lies in the span of the verbs' parts, and chance.

    On the parts of ``additive_fit`` (``fit``), within the largest connected part of the
    trained cells (outside it the contrasts are not fixed by the data): each noun's centred
    part ``N[noun] - mean N`` against the span of the centred verb parts, as the share of its
    length inside that span.  0: the noun is on directions no verb uses (as with
    ``pb_noun_dims``); 1: every change of noun is one a change of verb makes too.  Returns
    ``(shares, chance)``: a dict noun -> share, and ``sqrt(r / D)`` (about the share of a
    random direction in the D-dim PB inside a span of rank r).
    """
    v_part, n_part = fit['parts']
    root = fit['component']
    sizes = {}
    for t in tasks:
        sizes[root(('n', t.noun))] = sizes.get(root(('n', t.noun)), 0) + 1
    if not sizes:
        return {}, 0.0
    main = max(sizes, key=sizes.get)
    vs = [i for i, v in enumerate(verbs) if any(t.verb == v for t in tasks)
          and root(('v', v)) == main]
    ns = [j for j, n in enumerate(nouns) if any(t.noun == n for t in tasks)
          and root(('n', n)) == main]
    scale = max(np.abs(v_part).max(initial=0.0), np.abs(n_part).max(initial=0.0), 1e-12)
    _, s, vt = np.linalg.svd(v_part[vs] - v_part[vs].mean(0), full_matrices=False)
    span = vt[s > 1e-6 * scale]
    shares = {}
    if len(ns) > 1:
        for j, d in zip(ns, n_part[ns] - n_part[ns].mean(0)):
            norm = np.linalg.norm(d)
            shares[nouns[j]] = float(np.linalg.norm(span @ d) / norm) if norm > 0 else 0.0
    return shares, float(np.sqrt(len(span) / v_part.shape[1]))
