"""The package's import graph (docs/architecture.md, "Package layers"): no module imports,
at load time or inside a function, one that imports it back, and the robot side does not
reach the training side."""

from __future__ import annotations

import ast
from pathlib import Path

from hmt_jax.testing import REPO

PACKAGE = REPO / "hmt_jax"


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _nodes(tree: ast.AST, load_time: bool):
    """Every node of ``tree``; with ``load_time``, none inside a function's body."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if load_time and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        todo.extend(ast.iter_child_nodes(node))


def import_graph(load_time: bool = False) -> dict[str, set[str]]:
    """{module: the hmt_jax modules it imports anywhere in its body (``load_time``: when it is
    imported, not inside its functions)}; ``from P import m`` where ``P.m`` is a module counts
    as importing ``P.m`` (not the package ``P``)."""
    names = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in names.items():
        deps = set()
        for node in _nodes(ast.parse(path.read_text(), str(path)), load_time):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if not node.module.startswith("hmt_jax"):
                    continue
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    deps.add(sub if sub in names else node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("hmt_jax")}
        graph[name] = {d for d in deps if d in names and d != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _reachable(graph, start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for w in graph[todo.pop()] - seen:
            seen.add(w)
            todo.append(w)
    return seen


# docs/architecture.md, "Package layers": bottom to top; a module's row is that of the longest
# prefix listed.
ROWS = (
    ("base", ("hmt_jax.config", "hmt_jax.levers", "hmt_jax.cli", "hmt_jax.files",
              "hmt_jax.parallel")),
    ("grasps", ("hmt_jax.grasp",)),
    ("network", ("hmt_jax.models", "hmt_jax.ops")),
    ("robot side", ("hmt_jax.deploy",)),
    ("data", ("hmt_jax.data", "hmt_jax.datasets")),
    ("state", ("hmt_jax.train",)),
    ("run", ("hmt_jax.train.trainer", "hmt_jax.evaluate", "hmt_jax.sim", "hmt_jax.figures")),
    ("commands", ("hmt_jax.experiments", "hmt_jax.tools", "hmt_jax.testing", "hmt_jax")),
)  # fmt: skip
# The imports that go up a row today, each inside the function that needs it (the
# architecture doc names them): loading a checkpoint from the robot side, and the
# physics-labelled dataset driving the simulator.
UPWARD = {
    ("hmt_jax.deploy.export", "hmt_jax.train.checkpoints"),
    ("hmt_jax.deploy.predictor", "hmt_jax.train.checkpoints"),
    ("hmt_jax.data.sim_grasp", "hmt_jax.sim.camera"),
    ("hmt_jax.data.sim_grasp", "hmt_jax.sim.gripper"),
    ("hmt_jax.data.sim_grasp", "hmt_jax.sim.policies"),
    ("hmt_jax.data.sim_grasp", "hmt_jax.sim.scenes"),
}


def _row(module: str) -> int:
    best = max(
        ((i, len(p)) for i, (_, ps) in enumerate(ROWS) for p in ps
         if module == p or module.startswith(p + ".")),
        key=lambda x: x[1],
        default=None,
    )  # fmt: skip
    assert best is not None, f"{module} has no row in ROWS (docs/architecture.md)"
    return best[0]


def test_imports_go_down_the_rows():
    graph = import_graph()
    up = {(m, d) for m, deps in graph.items() for d in deps if _row(d) > _row(m)}
    assert up == UPWARD


def test_the_cycle_finder_finds_a_planted_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_no_import_circles():
    graph = import_graph()
    assert "hmt_jax.train.trainer" in graph and graph["hmt_jax.train.trainer"]
    assert _cycles(graph) == []


def test_the_robot_side_does_not_load_the_training_side():
    """What a robot imports (the predictor and the planner) loads no training module; only
    ``GraspPredictor.from_checkpoint`` reaches them, when called (tests/test_packaging.py runs
    the robot side where the training packages are not installed)."""
    graph = import_graph(load_time=True)
    training = ("hmt_jax.train", "hmt_jax.evaluate", "hmt_jax.data")
    for robot in ("predictor", "planning", "inference"):
        reached = _reachable(graph, "hmt_jax.deploy." + robot)
        assert not {m for m in reached if m.startswith(training)}, robot
    # the graph sees imports
    assert "hmt_jax.deploy.predictor" in _reachable(graph, "hmt_jax.deploy.planning")
    assert "hmt_jax.train.checkpoints" in _reachable(import_graph(), "hmt_jax.deploy.predictor")
