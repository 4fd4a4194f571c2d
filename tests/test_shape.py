"""The size rules of the package, checked on the source: modules of at most 600 lines,
functions of at most 80 (from the ``def`` line to the last line, docstring included).

What breaks a rule today is listed in :data:`ALLOWED` with its size then; the list may only
shrink: an entry that now keeps the rule, or a listed module or function that grew, fails.
"""

from __future__ import annotations

import ast

import pytest
from test_layers import package_sources

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80

#: ``{"module" or "module:function": lines}`` that break a rule today (shrink it, never grow).
ALLOWED: dict[str, int] = {}


def module_sizes(sources: dict[str, str]) -> dict[str, int]:
    return {module: len(source.splitlines()) for module, source in sources.items()}


def function_sizes(sources: dict[str, str]) -> dict[str, int]:
    """``{"module:qualified.name": lines}`` of every function and method."""
    sizes: dict[str, int] = {}

    def visit(node: ast.AST, module: str, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                assert child.end_lineno is not None
                sizes[f"{module}:{name}"] = child.end_lineno - child.lineno + 1
                visit(child, module, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, module, f"{prefix}{child.name}.")

    for module, source in sources.items():
        visit(ast.parse(source), module, "")
    return sizes


def violations(sources: dict[str, str]) -> dict[str, int]:
    """What breaks a size rule: ``{"module" or "module:function": lines}``."""
    big_modules = {m: n for m, n in module_sizes(sources).items() if n > MAX_MODULE_LINES}
    big_functions = {f: n for f, n in function_sizes(sources).items() if n > MAX_FUNCTION_LINES}
    return {**big_modules, **big_functions}


def test_modules_and_functions_keep_their_size():
    found = violations(package_sources())
    new = {k: n for k, n in found.items() if k not in ALLOWED}
    grown = {k: (ALLOWED[k], n) for k, n in found.items() if k in ALLOWED and n > ALLOWED[k]}
    assert not new, (
        f"over {MAX_MODULE_LINES} lines a module / {MAX_FUNCTION_LINES} a function: {new}"
    )
    assert not grown, f"listed in ALLOWED and grown (allowed, now): {grown}"


def test_the_allow_list_only_shrinks():
    found = violations(package_sources())
    fixed = sorted(set(ALLOWED) - set(found))
    assert not fixed, f"these keep the size rules now: remove them from ALLOWED: {fixed}"


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("x = 1\n" * 601, {"mod": 601}),
        ("def f():\n" + "    pass\n" * 80, {"mod:f": 81}),
        ("class A:\n    def g(self):\n" + "        pass\n" * 80, {"mod:A.g": 81}),
        ("def f():\n" + "    pass\n" * 79, {}),
    ],
)
def test_the_rule_can_fail(source, expected):
    assert violations({"mod": source}) == expected
