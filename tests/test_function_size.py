"""Function size in python/magrs: none over 100 lines, at most three over 80.

A function's length is the lines from its ``def`` to the end of its body, the
docstring not counted (decorators are not part of it; a nested function counts
in its parent and on its own). Ruff's C901 / PLR0912 / PLR0915 (pyproject.toml)
bound the complexity; this bounds the length.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "python" / "magrs"
HARD_LIMIT = 100
SOFT_LIMIT = 80
MAX_OVER_SOFT = 3


def function_lengths(path: Path) -> list[tuple[str, int, int]]:
    """(qualified name, first line, length) of every function in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                length = (child.end_lineno or child.lineno) - child.lineno + 1
                first = child.body[0]
                if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                    if isinstance(first.value.value, str):
                        length -= (first.end_lineno or first.lineno) - first.lineno + 1
                out.append((name, child.lineno, length))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def all_lengths() -> list[tuple[str, int]]:
    """(``path:line function``, length) for every function of the package, longest first."""
    rows = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT)
        rows += [(f"{rel}:{line} {name}", n) for name, line, n in function_lengths(path)]
    return sorted(rows, key=lambda r: -r[1])


def test_function_length() -> None:
    rows = all_lengths()
    over_hard = [r for r in rows if r[1] > HARD_LIMIT]
    over_soft = [r for r in rows if r[1] > SOFT_LIMIT]
    report = "\n  ".join(f"{n:4d} lines  {where}" for where, n in over_soft)
    print(f"functions over {SOFT_LIMIT} lines:\n  {report or '(none)'}")
    problems = []
    if over_hard:
        problems.append(f"{len(over_hard)} function(s) over {HARD_LIMIT} lines")
    if len(over_soft) > MAX_OVER_SOFT:
        problems.append(f"{len(over_soft)} functions over {SOFT_LIMIT} lines (at most {MAX_OVER_SOFT})")
    if problems:
        pytest.fail("; ".join(problems) + f":\n  {report}", pytrace=False)


def test_length_counts_body_without_docstring(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "class A:\n"
        "    @staticmethod\n"
        "    def f(x):\n"
        '        """Doc\n'
        '        string."""\n'
        "        def g():\n"
        "            return 1\n"
        "        return g()\n",
        encoding="utf-8",
    )
    assert function_lengths(src) == [("A.f", 3, 4), ("A.f.g", 6, 2)]
