"""The package's plan, held by its imports (docs/architecture.md).

Every module of ``src/dvrk_radioguide`` is read with ``ast`` (nothing is imported): its imports
of the package must follow the layers, must not form a circle, and may sit inside a function
only to keep an optional heavy dependency optional. ROS stays in ``ros/``.
"""
import ast
import os

import pytest

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src", "dvrk_radioguide")

#: layer -> the layers its modules may import (besides their own). ``base`` is the top level:
#: config.py, paths.py, array_backend.py.
ALLOWED = {
    "base": set(),
    "robot": {"base"},
    "probe": {"base"},
    "control": {"base", "robot", "probe"},
    "sim": {"base", "robot", "probe", "control"},
    "learning": {"base", "robot", "probe", "control", "sim"},
    "run": {"base", "robot", "probe", "control"},
    "ros": {"base", "robot", "probe", "control", "run", "sim"},
}
#: Third-party modules a function may import: optional or heavy, so the modules that need them
#: only sometimes do not pay for them at import time (or keep working without them).
OPTIONAL = {"matplotlib", "filterpy", "torch", "tqdm", "rosbag", "urdf_parser_py"}
ROS_ONLY = {"rospy", "rosbag", "roslaunch", "rosgraph", "rostest", "genpy", "rosgraph_msgs", "std_msgs",
            "sensor_msgs", "geometry_msgs", "visualization_msgs", "crtk_msgs"}


def _modules():
    out = {}
    for folder, _, files in os.walk(SRC):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                rel = os.path.relpath(path, SRC)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(["dvrk_radioguide"] + rel)] = path
    return out


MODULES = _modules()


def _layer(module):
    parts = module.split(".")
    if len(parts) >= 3 and parts[1] in ALLOWED:
        return parts[1]
    return "base"


def _is_package(module):
    return os.path.basename(MODULES[module]) == "__init__.py"


def _imports(module):
    """(imported module, line, inside a function) for every import of ``module``."""
    tree = ast.parse(open(MODULES[module]).read(), MODULES[module])
    package = module if _is_package(module) else module.rsplit(".", 1)[0]
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.Import):
                found.extend((alias.name, child.lineno, in_function) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")
                    base = base[:len(base) - (child.level - 1)]
                    target = ".".join(base + ([child.module] if child.module else []))
                else:
                    target = child.module
                found.append((target, child.lineno, in_function))
                # ``from . import x``: x may be a module of its own
                for alias in child.names:
                    candidate = target + "." + alias.name
                    if candidate in MODULES:
                        found.append((candidate, child.lineno, in_function))
            visit(child, inner)

    visit(tree, False)
    return found


def _package_edges():
    edges = {}
    for module in MODULES:
        deps = set()
        for target, _, _ in _imports(module):
            while target and target not in MODULES:
                target = target.rsplit(".", 1)[0] if "." in target else None
            if target and target != module and target != "dvrk_radioguide" and not target.endswith(".msg"):
                deps.add(target)
        edges[module] = deps
    return edges


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_follow_the_layers(module):
    layer = _layer(module)
    for target in _package_edges()[module]:
        other = _layer(target)
        assert other == layer or other in ALLOWED[layer], \
            "%s (%s) imports %s (%s): %s may import only %s" % (module, layer, target, other, layer,
                                                               sorted(ALLOWED[layer] | {layer}))


def test_no_import_circles():
    edges = _package_edges()
    # Tarjan's strongly connected components: a circle is a component of two or more modules.
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def strongconnect(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            strongconnect(v)
    assert circles == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_inside_functions_only_for_optional_dependencies(module):
    for target, line, in_function in _imports(module):
        if in_function:
            top = target.split(".")[0]
            assert top != "dvrk_radioguide", "%s:%d imports %s inside a function" % (MODULES[module], line, target)
            assert top in OPTIONAL, "%s:%d imports %s inside a function (optional ones: %s)" % (
                MODULES[module], line, target, sorted(OPTIONAL))


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _layer(m) != "ros"))
def test_ros_only_in_the_ros_layer(module):
    for target, line, _ in _imports(module):
        assert target.split(".")[0] not in ROS_ONLY, "%s:%d imports %s outside ros/" % (MODULES[module], line, target)


def test_the_layers_exist():
    layers = {_layer(m) for m in MODULES}
    assert layers == set(ALLOWED)
