"""The code's layout: no function in ``rayinit/`` longer than 80 lines unless the line above it says why."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rayinit"
MAX_LINES = 80
REASON = "# long:"

# being rewritten on another branch; remove when merged
EXCLUDED = {
    "rayinit/run.py",
    "rayinit/stages/refine.py",
    "rayinit/stages/export.py",
    "rayinit/stages/images.py",
    "rayinit/io/colmap.py",
    "rayinit/solution.py",
    "rayinit/data/scene_dataset.py",
}


def long_functions(source: str, max_lines: int = MAX_LINES) -> list[tuple[int, str, int]]:
    """(line, name, length) of each function in ``source`` over ``max_lines`` lines (``def`` to its last
    line, decorators excluded) unless the line above its ``def`` and decorators is a ``# long:`` reason."""
    lines = source.splitlines()
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        length = node.end_lineno - node.lineno + 1
        if length <= max_lines:
            continue
        top = min([node.lineno] + [d.lineno for d in node.decorator_list])
        above = lines[top - 2].strip() if top >= 2 else ""
        if above.startswith(REASON) and above[len(REASON) :].strip():
            continue
        found.append((node.lineno, node.name, length))
    return sorted(found)


def test_long_functions_are_found():
    body = [f"    x{i} = {i}" for i in range(MAX_LINES)]
    source = [
        "def too_long():", *body,  # line 1, 81 lines
        "# long: one table", "@staticmethod", "def reasoned():", *body,
        "# long:", "def empty_reason():", *body,  # no reason given
        "def short():", *body[1:],
    ]
    empty_reason = source.index("def empty_reason():") + 1
    expected = [(1, "too_long", MAX_LINES + 1), (empty_reason, "empty_reason", MAX_LINES + 1)]
    assert long_functions("\n".join(source)) == expected


def test_no_long_functions():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(ROOT).as_posix()
        if relative in EXCLUDED:
            continue
        for line, name, length in long_functions(path.read_text()):
            offenders.append(f"{relative}:{line} {name} {length} lines")
    assert not offenders, (
        f"functions over {MAX_LINES} lines; split them, or say why in a '{REASON}' comment above the def:\n"
        + "\n".join(offenders)
    )
