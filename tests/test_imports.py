"""The import graph of the project, read from the source (no imports run): no import cycle, and
no import from a lower layer (``LAYERS``) to a higher one.

Every ``import`` and ``from ... import`` anywhere in a module of ``idb_jax``, ``envs``,
``benchmarks`` or ``train.py`` is an edge from its module to the module it names: at module
level, inside a function and under ``if TYPE_CHECKING:`` alike (an import that runs later is
still a dependency: two modules that import each other, however lazily, cannot be read, tested
or moved apart). ``from a import b`` names ``a.b`` when that is a module, else ``a``; relative
names are resolved from the importing module's package. Importing ``a.b`` is not counted as
importing the package ``a`` (Python runs ``a/__init__.py`` first, whoever imports ``a.b``).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("idb_jax", "envs", "benchmarks")
SCRIPTS = ("train.py",)

# Low to high: a module may import from its own layer and the layers below it, never from one
# above. ``"pkg.*"`` is the package ``pkg`` and every module under it; any other entry is one
# module. Every module of the project is in exactly one layer (a new one must be placed here).
LAYERS = [
    ("environments", ["envs.*"]),
    (
        "building blocks: pure functions and networks",
        [
            "idb_jax.ops",
            "idb_jax.keys",
            "idb_jax.networks",
            "idb_jax.normalization",
            "idb_jax.returns",
            "idb_jax.rollout",
        ],
    ),
    (
        "the parts a Trainer is made of: its config, algorithms and baselines",
        [
            "idb_jax.config",
            "idb_jax.config_checks",
            "idb_jax.presets",
            "idb_jax.sweep",
            "idb_jax.sharding",
            "idb_jax.algos.*",
            "idb_jax.baselines.*",
        ],
    ),
    ("the compiled training step", ["idb_jax.trainer"]),
    (
        "host work on a Trainer: testing, run folders, checkpoints, progress",
        [
            "idb_jax.evaluate",
            "idb_jax.runs",
            "idb_jax.run_logs",
            "idb_jax.resume",
            "idb_jax.checkpoint",
            "idb_jax.progress",
            "idb_jax.guards",
            "idb_jax.history",
        ],
    ),
    ("the host loop of a run", ["idb_jax.loop"]),
    (
        "the public package, the commands and the scripts",
        [
            "idb_jax",
            "idb_jax.plot",
            "idb_jax.figures",
            "idb_jax.cli",
            "idb_jax.command",
            "train",
            "benchmarks.*",
        ],
    ),
]


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def find_modules(root: Path, packages=PACKAGES, scripts=SCRIPTS) -> dict[str, Path]:
    """``{module name: its file}`` for every module of ``packages`` and every script."""
    paths = [path for package in packages for path in (root / package).rglob("*.py")]
    paths += [root / script for script in scripts]
    return {module_name(path, root): path for path in paths}


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module of ours that ``name`` is, or is an attribute of (None: not ours)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def named(node: ast.Import | ast.ImportFrom, module: str, modules: dict[str, Path]) -> list[str]:
    """What one import statement of ``module`` names, relative names resolved."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:  # relative: from the module's package
        is_package = modules[module].name == "__init__.py"
        package = module if is_package else module.rpartition(".")[0]
        base = importlib.util.resolve_name("." * node.level + base, package)
    # ``from a import b``: the module a.b if there is one, else (an attribute of) a
    return [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules] or [base]


def imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: every name it imports}``, from every import statement of its file."""
    edges = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        nodes = (n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom))
        edges[module] = {name for node in nodes for name in named(node, module, modules)}
    return edges


def graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: the other modules of ours it imports}``."""
    edges = {}
    for module, names in imports(modules).items():
        targets = {resolve(name, modules) for name in names}
        edges[module] = {t for t in targets if t is not None and t != module}
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Cycles of ``edges`` found by a depth-first search, one per edge back into the search's
    stack (so at least one for every set of modules that import each other)."""
    found, state, stack = [], {}, []

    def visit(module):
        state[module] = "open"
        stack.append(module)
        for target in sorted(edges.get(module, ())):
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


def layer_of(module: str, layers=LAYERS) -> list[int]:
    """The index of every layer whose entries hold ``module`` (exactly one, if it is placed)."""

    def holds(entry: str) -> bool:
        if entry.endswith(".*"):
            package = entry[:-2]
            return module == package or module.startswith(package + ".")
        return module == entry

    return [i for i, (_, entries) in enumerate(layers) if any(map(holds, entries))]


def upward_imports(edges: dict[str, set[str]], layers=LAYERS) -> list[str]:
    """Every import of a module from a layer above its own, as ``a (layer) imports b (layer)``."""
    found = []
    for module, targets in sorted(edges.items()):
        low = layer_of(module, layers)
        for target in sorted(targets):
            high = layer_of(target, layers)
            if len(low) == len(high) == 1 and high > low:  # misplaced: test_every_module_...
                found.append(
                    f"{module} ({layers[low[0]][0]}) imports {target} ({layers[high[0]][0]}), "
                    f"a higher layer"
                )
    return found


def shown(cycles_found: list[list[str]]) -> str:
    return "\n".join(" -> ".join(cycle) for cycle in cycles_found)


MODULES = find_modules(ROOT)


def test_the_graph_is_read():
    edges = graph(MODULES)
    assert "idb_jax.trainer" in edges["idb_jax.loop"]
    assert "idb_jax.ops" in edges["idb_jax.algos.a2c"]
    assert "envs.abr.clock" in edges["envs.abr.env"]  # ``from envs.abr import clock``
    assert "envs.mjx.c_physics" in edges["envs.mjx.physics"]  # inside make_physics
    assert "idb_jax.runs" in edges["idb_jax.loop"]  # inside functions only
    assert {"envs", "idb_jax", "benchmarks", "train"} <= {m.split(".")[0] for m in MODULES}


def test_no_import_cycle():
    found = cycles(graph(MODULES))
    assert not found, "import cycles (function-level imports count):\n" + shown(found)


def test_every_module_has_one_layer():
    misplaced = {m: [LAYERS[i][0] for i in layer_of(m)] for m in MODULES}
    assert {m: ls for m, ls in misplaced.items() if len(ls) != 1} == {}


def test_no_import_from_a_higher_layer():
    found = upward_imports(graph(MODULES))
    assert not found, "\n".join(found)


def test_idb_jax_never_imports_its_scripts():
    """Not the benchmarks, not ``train.py``, not the tests; and only the plotting command
    draws figures."""
    bad = {}
    for module, names in imports(MODULES).items():
        if module.split(".")[0] != "idb_jax":
            continue
        for name in names:
            scripts = name.split(".")[0] in ("benchmarks", "train", "tests")
            figures = resolve(name, MODULES) == "idb_jax.figures" and module != "idb_jax.plot"
            if scripts or figures:
                bad.setdefault(module, []).append(name)
    assert bad == {}


# --- the checks themselves, on a tiny synthetic project ---------------------------------------
@pytest.fixture
def tiny(tmp_path):
    """``pkg.low`` imports ``pkg.high`` inside a function, ``pkg.high`` imports ``pkg.low`` at
    module level (relatively): a cycle, and an upward import under ``TINY_LAYERS``."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "low.py").write_text("def f():\n    from pkg.high import g\n    return g\n")
    (tmp_path / "pkg" / "high.py").write_text("from . import low\n\n\ndef g():\n    return low\n")
    (tmp_path / "pkg" / "other.py").write_text("import pkg.low\nfrom pkg.high import g\n")
    return find_modules(tmp_path, packages=("pkg",), scripts=())


TINY_LAYERS = [("low", ["pkg", "pkg.low"]), ("high", ["pkg.high", "pkg.other"])]


def test_the_cycle_check_sees_function_level_and_relative_imports(tiny):
    edges = graph(tiny)
    assert edges["pkg.low"] == {"pkg.high"} and edges["pkg.high"] == {"pkg.low"}
    assert edges["pkg.other"] == {"pkg.low", "pkg.high"}
    assert cycles(edges) == [["pkg.high", "pkg.low", "pkg.high"]]
    assert shown(cycles(edges)) == "pkg.high -> pkg.low -> pkg.high"
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_the_layer_check_sees_an_upward_import(tiny):
    found = upward_imports(graph(tiny), TINY_LAYERS)
    assert found == ["pkg.low (low) imports pkg.high (high), a higher layer"]
    assert layer_of("pkg.high.deep", [("all", ["pkg.*"])]) == [0]
    assert layer_of("pkg.unplaced", TINY_LAYERS) == []
    assert upward_imports({"pkg.high": {"pkg.low"}}, TINY_LAYERS) == []
