"""The import graph of the two packages: no circle, and imports run down the layers only.

Layers, bottom to top (README "Where things are"):

0. ``fep_language_robot.core``: task language, joints, atomic files, node start-up, episode
   markers and rates, ROS message builders; imports nothing else of the project.
1. ``fep_sim_bridge`` (but its nodes): the simulator, the scripted demonstrator, bags.
2. ``fep_language_robot.model``, the loader, checkpoints, the device picker, observations,
   inference.
3. The nodes of both packages and the tools (``fep`` subcommands, demo, training, evaluation).

Imports are parsed with ``ast``, those inside functions included; every project module must
import its project modules at the top, except the modules in ``LAZY`` (for the reason given).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('fep_language_robot', 'fep_sim_bridge')
LAYER_2 = ('fep_language_robot.model', 'fep_language_robot.data', 'fep_language_robot.checkpoint',
           'fep_language_robot.device', 'fep_language_robot.observations',
           'fep_language_robot.inference', 'fep_language_robot.splits',
           'fep_language_robot.worker')
# Modules allowed to import project modules inside functions, and why.
LAZY = {'fep_language_robot.cli': 'fep --help and light subcommands do not import torch or '
                                  'PyBullet: each subcommand imports its module when it runs'}


def module_name(path):
    """Return the dotted module name of a source file under ROOT."""
    parts = path.relative_to(ROOT).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def modules():
    """Return {module name: path} of every source file of both packages."""
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob('*.py'))}


def layer(mod):
    """Return the layer (0 bottom .. 3 top) of a module."""
    if mod == 'fep_language_robot' or mod.startswith('fep_language_robot.core'):
        return 0
    if mod.endswith('_node'):
        return 3
    if mod.startswith('fep_sim_bridge'):
        return 1
    if any(mod == m or mod.startswith(m + '.') for m in LAYER_2):
        return 2
    return 3


def imports(mod, path, known):
    """Return [(imported project module, inside a function)] of one source file."""
    out = []

    def visit(node, inner):
        for child in ast.iter_child_nodes(node):
            deeper = inner or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            names = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ''
                if child.level:
                    keep = len(mod.split('.')) - child.level + (path.name == '__init__.py')
                    base = '.'.join(mod.split('.')[:keep] + ([base] if base else []))
                names = [f'{base}.{a.name}' if f'{base}.{a.name}' in known else base
                         for a in child.names]
            out.extend((n, inner) for n in names if n.split('.')[0] in PACKAGES)
            visit(child, deeper)
    visit(ast.parse(path.read_text(), str(path)), False)
    return [(n if n in known else n.rsplit('.', 1)[0], inner) for n, inner in out]


def graph():
    """Return {module: {(imported module, inside a function)}} for the project's modules."""
    known = modules()
    return {m: set(imports(m, p, known)) for m, p in known.items()}


def test_every_import_is_known_and_at_the_top():
    g = graph()
    for mod, deps in g.items():
        for dep, inner in deps:
            assert dep in g, f'{mod} imports {dep}, which is not a module of the project'
            assert not inner or mod in LAZY, f'{mod} imports {dep} inside a function'


def test_imports_run_down_the_layers():
    wrong = [f'{mod} (layer {layer(mod)}) imports {dep} (layer {layer(dep)})'
             for mod, deps in graph().items() for dep, _ in deps if layer(dep) > layer(mod)]
    assert not wrong, 'imports going up:\n' + '\n'.join(wrong)


def test_no_import_circle():
    g = {m: sorted({d for d, _ in deps if d != m}) for m, deps in graph().items()}
    done, stack = set(), []

    def walk(m):
        if m in stack:
            raise AssertionError('import circle: ' + ' -> '.join(stack[stack.index(m):] + [m]))
        if m in done:
            return
        stack.append(m)
        for d in g.get(m, []):
            walk(d)
        stack.pop()
        done.add(m)
    for m in g:
        walk(m)


def test_layers_are_checked_on_the_real_graph():
    # The checks above would pass on an empty or unparsed graph: make sure they saw the project.
    g = graph()
    assert layer('fep_language_robot.core.language') == 0 and layer('fep_sim_bridge.sim') == 1
    assert layer('fep_language_robot.inference') == 2 and layer('fep_sim_bridge.sim_node') == 3
    assert ('fep_language_robot.core.language', False) in g['fep_sim_bridge.sim']
    assert ('fep_language_robot.train', True) in g['fep_language_robot.cli']


# Names a module may pass on although another module defines them, and why.
PASSED_ON = {('fep_sim_bridge.sim', 'pybullet'): 'imported with its start-up banner silenced',
             ('fep_sim_bridge.sim', 'bullet_client'): 'imported after pybullet, silenced'}


def top_level_names(path):
    """Return the names a module defines itself (functions, classes, assignments)."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names.update(n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
    return names


def test_every_name_is_imported_from_its_home():
    # One name per thing: nobody imports a name through a module that only imports it itself.
    known = modules()
    defined = {m: top_level_names(p) for m, p in known.items()}
    files = list(known.values()) + sorted((ROOT / 'test').glob('*.py'))
    wrong = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.module in known):
                continue
            for a in node.names:
                if (f'{node.module}.{a.name}' not in known and a.name not in defined[node.module]
                        and (node.module, a.name) not in PASSED_ON):
                    wrong.append(f'{path.relative_to(ROOT)}: {a.name} from {node.module}')
    assert not wrong, 'names imported through another module:\n' + '\n'.join(wrong)
