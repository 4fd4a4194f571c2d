"""The layer rules of the package, checked on the source (imports inside functions included).

Layers, imports flowing one way::

    core (geoaac_gym: types, geometry, selectors, wrappers, planner, make, tasks, seeding, utils)
      <- geoaac_gym.envs, geoaac_gym.policies   (each: core and itself only)
      <- geoaac_gym.harness                     (core, envs, policies)
      <- geoaac_gym.cli                         (anything; nothing imports it)

ruff sees only module-level imports, and most internal imports here are lazy (inside
functions, so that ``import geoaac_gym`` stays light): this AST walk is the guard. It also
refuses imports of another module's ``_private`` names and import cycles between modules,
and ``importlib.import_module("...")`` with a literal counts as an import.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS = ("core", "envs", "policies", "harness", "cli")
#: Which layers each layer may import.
ALLOWED = {
    "core": {"core"},
    "envs": {"core", "envs"},
    "policies": {"core", "policies"},
    "harness": {"core", "envs", "policies", "harness"},
    "cli": set(LAYERS),
    "script": {"core", "envs", "policies", "harness"},  # examples/, benchmarks/, experiments/
}


def layer_of(module: str) -> str:
    """The layer of a module of the package (``geoaac_gym.x.y``)."""
    parts = module.split(".")
    if parts[0] != "geoaac_gym":
        return "script"
    if len(parts) > 1 and parts[1] in ("envs", "policies", "harness", "cli"):
        return parts[1]
    return "core"


def package_sources(root: Path = ROOT) -> dict[str, str]:
    """``{module name: source}`` of every module of the package, from pyproject's package-dir
    mapping (``envs/`` installs as ``geoaac_gym.envs``, ``policies/`` as ``geoaac_gym.policies``)."""
    package_dir = {
        "geoaac_gym": "geoaac_gym",
        "geoaac_gym.envs": "envs",
        "geoaac_gym.policies": "policies",
    }
    mapping = ", ".join(f'"{k}" = "{v}"' for k, v in package_dir.items())
    assert f"package-dir = {{ {mapping} }}" in (root / "pyproject.toml").read_text()
    sources: dict[str, str] = {}
    for package, folder in package_dir.items():
        base = root / folder
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            sources[".".join((package, *rel))] = path.read_text()
    return sources


def script_sources(root: Path = ROOT) -> dict[str, str]:
    """The scripts (``examples/``, ``benchmarks/``, ``experiments/``): they may use the
    package, never ``_private`` names."""
    scripts = {
        f"{folder}.{path.stem}": path.read_text()
        for folder in ("examples", "benchmarks")
        for path in sorted((root / folder).glob("*.py"))
    }
    for path in sorted((root / "experiments").rglob("*.py")):
        scripts[".".join(path.relative_to(root).with_suffix("").parts)] = path.read_text()
    return scripts


def _imports(module: str, source: str, is_package: bool) -> Iterator[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every import in ``source``,
    function-level ones and ``importlib.import_module("literal")`` included."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")[: None if is_package else -1]
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parts, base] if base else parts)
            for alias in node.names:
                yield base, alias.name, node.lineno
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            yield node.args[0].value, None, node.lineno


def import_graph(sources: dict[str, str]) -> dict[str, set[tuple[str, str | None, int]]]:
    """``{module: {(target module, name, line)}}`` for imports of the package's own modules."""
    graph: dict[str, set[tuple[str, str | None, int]]] = {}
    for module, source in sources.items():
        is_package = module in _packages(sources)
        edges = set()
        for target, name, line in _imports(module, source, is_package):
            if target.split(".")[0] != "geoaac_gym":
                continue
            if name is not None and f"{target}.{name}" in sources:
                target, name = f"{target}.{name}", None  # "from pkg import module"
            edges.add((target, name, line))
        graph[module] = edges
    return graph


def _packages(sources: dict[str, str]) -> set[str]:
    return {m.rsplit(".", 1)[0] for m in sources if "." in m} | {"geoaac_gym"}


def layer_violations(sources: dict[str, str]) -> list[str]:
    """Every import that breaks :data:`ALLOWED`, as ``"module:line imports target"``."""
    found = []
    for module, edges in import_graph(sources).items():
        allowed = ALLOWED[layer_of(module)]
        for target, _, line in sorted(edges, key=lambda e: e[2]):
            if layer_of(target) not in allowed:
                found.append(
                    f"{module}:{line} ({layer_of(module)}) imports {target} ({layer_of(target)})"
                )
    return found


def private_imports(sources: dict[str, str]) -> list[str]:
    """Imports of another module's ``_private`` name (``from m import _x``, ``import m; m._x``)."""
    found = []
    graph = import_graph(sources)
    for module, edges in graph.items():
        for target, name, line in edges:
            if name and name.startswith("_") and not name.startswith("__") and target != module:
                found.append(f"{module}:{line} imports {target}.{name}")
        tree = ast.parse(sources[module])
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("geoaac_gym"):
                        aliases[alias.asname or alias.name] = alias.name
            elif (
                isinstance(node, ast.ImportFrom)
                and node.module
                and node.module.startswith("geoaac_gym")
            ):
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    if full in sources:
                        aliases[alias.asname or alias.name] = full
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and ast.unparse(node.value) in aliases
                and aliases[ast.unparse(node.value)] != module
            ):
                found.append(f"{module}:{node.lineno} uses {ast.unparse(node)}")
    return sorted(found)


def import_cycles(sources: dict[str, str]) -> list[list[str]]:
    """Groups of modules that import each other, directly or through others (Tarjan's SCCs).

    A package importing its own submodules in ``__init__`` is not a cycle: Python imports a
    parent package before any submodule, so that edge is implied, not written.
    """
    graph = {
        m: {t for t, _, _ in edges if t in sources} for m, edges in import_graph(sources).items()
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


# ----------------------------------------------------------------------------- the rules


@pytest.fixture(scope="module")
def sources() -> dict[str, str]:
    return package_sources()


def test_the_package_is_found(sources: dict[str, str]) -> None:
    for module in ("geoaac_gym", "geoaac_gym.wrappers", "geoaac_gym.envs.registry",
                   "geoaac_gym.policies.base", "geoaac_gym.harness.evaluation", "geoaac_gym.cli"):  # fmt: skip
        assert module in sources


def test_imports_follow_the_layers(sources: dict[str, str]) -> None:
    assert layer_violations(sources) == []


def test_no_module_imports_another_modules_private_names(sources: dict[str, str]) -> None:
    assert private_imports({**sources, **script_sources()}) == []


def test_no_import_cycles(sources: dict[str, str]) -> None:
    assert import_cycles(sources) == []


def test_nothing_imports_the_cli(sources: dict[str, str]) -> None:
    importers = {
        f"{module}:{line}"
        for module, edges in import_graph({**sources, **script_sources()}).items()
        for target, _, line in edges
        if layer_of(target) == "cli" and layer_of(module) != "cli"
    }
    assert importers == set()


# ------------------------------------------------------------- the guard can fail


def test_a_planted_lazy_core_to_harness_import_is_caught(sources: dict[str, str]) -> None:
    planted = dict(sources)
    planted["geoaac_gym.geometry"] += (
        "\n\ndef _planted():\n    from geoaac_gym.harness.evaluation import evaluate\n"
    )
    assert any(v.startswith("geoaac_gym.geometry:") for v in layer_violations(planted))


def test_planted_cycle_private_import_and_cli_import_are_caught(sources: dict[str, str]) -> None:
    planted = dict(sources)
    planted["geoaac_gym.types"] += "\n\ndef _planted():\n    import geoaac_gym.wrappers\n"
    assert any("geoaac_gym.types" in group for group in import_cycles(planted))
    planted["geoaac_gym.harness.evaluation"] += (
        "\n\ndef _planted():\n    from geoaac_gym.envs.registry import _perturbation\n"
        "    import importlib\n    importlib.import_module('geoaac_gym.cli')\n"
    )
    assert any("_perturbation" in v for v in private_imports(planted))
    assert any("imports geoaac_gym.cli (cli)" in v for v in layer_violations(planted))
    planted["geoaac_gym.envs.collect"] += (
        "\n\ndef _planted():\n    from geoaac_gym.policies import load\n"
    )
    assert any(v.startswith("geoaac_gym.envs.collect:") for v in layer_violations(planted))


def test_every_package_is_listed_for_the_wheel(sources: dict[str, str]) -> None:
    """A package missing from pyproject's ``packages`` works in the editable install and is
    silently left out of a built wheel."""
    text = (ROOT / "pyproject.toml").read_text()
    listed = text.split("\npackages = [", 1)[1].split("]", 1)[0]
    packages = {m for m in _packages(sources) if m in sources}
    missing = sorted(p for p in packages if f'"{p}"' not in listed)
    assert missing == []
