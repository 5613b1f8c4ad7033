"""The layering of the packages, read from the source (no imports run): no import cycles, the
environments independent of the training code, the library independent of its scripts.

Every ``import`` statement of ``idb_jax/**/*.py`` and ``envs/**/*.py`` is an edge from its
module to the module it names (``from a import b`` names ``a.b`` when that is a module, else
``a``). The cycle check follows the imports that run when a module is imported: those at module
level (in ``if``/``try``/``with`` blocks and class bodies too), not those inside functions,
which run later, nor ``if TYPE_CHECKING:`` blocks. The layering checks follow every import,
wherever it is.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("idb_jax", "envs")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {
    module_name(path): path for package in PACKAGES for path in (ROOT / package).rglob("*.py")
}


def resolve(name: str) -> str | None:
    """The module of ours that ``name`` is, or is an attribute of (None: not ours)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imported(node: ast.Import | ast.ImportFrom, module: str) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:  # relative: from the module's package
        package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
        base = importlib.util.resolve_name("." * node.level + base, package)
    # ``from a import b``: the module a.b if there is one, else (an attribute of) a
    return [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES] or [base]


def import_time_nodes(node: ast.AST):
    """The import statements that run when the module is imported: not those in functions
    (they run when called) nor in ``if TYPE_CHECKING:`` blocks (they never run)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.Import | ast.ImportFrom):
            yield child
        elif not runs_later(child):
            yield from import_time_nodes(child)


def runs_later(node: ast.AST) -> bool:
    """Code under ``node`` runs after the import (a function's) or never (TYPE_CHECKING's)."""
    if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
        return True
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def graph(import_time: bool) -> dict[str, set[str]]:
    edges = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        nodes = (
            import_time_nodes(tree)
            if import_time
            else (n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom))
        )
        targets = set()
        for node in nodes:
            for name in imported(node, module):
                targets.add(name)
        edges[module] = targets
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle found by a depth-first search over our modules (one per back edge)."""
    found, state, stack = [], {}, []

    def visit(module):
        state[module] = "open"
        stack.append(module)
        for name in sorted(edges.get(module, ())):
            target = resolve(name)
            if target is None or target == module:
                continue
            if state.get(target) == "open":
                found.append(stack[stack.index(target) :] + [target])
            elif target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module)
    return found


def test_the_graph_is_read():
    edges = graph(import_time=True)
    assert "idb_jax.trainer" in edges["idb_jax.loop"]
    assert "idb_jax.ops" in edges["idb_jax.algos.a2c"]
    assert {"envs", "idb_jax"} <= {m.split(".")[0] for m in MODULES}
    assert cycles({"idb_jax.ops": {"idb_jax.keys.train_key"}, "idb_jax.keys": {"idb_jax.ops"}})


def test_no_circular_imports():
    assert cycles(graph(import_time=True)) == []


def test_envs_never_import_idb_jax():
    bad = {
        module: sorted(n for n in names if n.split(".")[0] == "idb_jax")
        for module, names in graph(import_time=False).items()
        if module.split(".")[0] == "envs"
    }
    assert {m: n for m, n in bad.items() if n} == {}


def test_idb_jax_never_imports_its_scripts():
    """Not the benchmarks, not ``train.py``; and only the plotting command draws figures."""
    bad = {}
    for module, names in graph(import_time=False).items():
        if module.split(".")[0] != "idb_jax":
            continue
        for name in names:
            top = name.split(".")[0]
            figures = name in ("idb_jax.figures", "idb_jax.plot")
            if top in ("benchmarks", "train", "tests") or (figures and module != "idb_jax.plot"):
                bad.setdefault(module, []).append(name)
    assert bad == {}
