"""The code's layout as a picture, and the rules it follows (``tests/test_layout.py`` checks them).

    .venv/bin/python scripts/code_layout.py [--png docs/images/code_layout.png]

Every module of ``rayinit/`` is one of: the recipe (``rayinit.run``: the command line and the stages in
order), a stage (``rayinit/stages/``, numbered in the first line of its docstring: "Stage 2b: ..."), a
tool (commands and programs beside the pipeline: benchmark, train, demo, ...) or infrastructure
(everything else: the data every stage passes, geometry, conventions, file formats, models). An arrow
A -> B means A imports B (anywhere in A, also inside a function). The rules:

- no import cycles between modules;
- a stage imports only stages of the same or an earlier number, and infrastructure;
- infrastructure imports no stage, no tool and not the recipe;
- the recipe imports no tool; no stage and no infrastructure imports the recipe (``pipelines/*.py`` run
  it: a script names its own inputs and options, not the stages, where the recipe takes its input).

The picture draws the recipe on top, the stages below it in their order, infrastructure at the bottom and
the tools beside; each stage's box says what it reads and writes, and an arrow A -> B that stage B
builds on stage A (imports it; only the links no longer chain of imports already makes).
"""

from __future__ import annotations

import argparse
import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = "rayinit.run"
TOOLS = {"rayinit.benchmark", "rayinit.benchmark_report", "rayinit.cli", "rayinit.convert", "rayinit.demo",
         "rayinit.device_train", "rayinit.synth", "rayinit.train", "rayinit.validation",
         "rayinit.integrations", "rayinit.integrations.cached_run", "rayinit.integrations.nerfstudio"}
# what each stage reads and writes, for the picture
ROLES = {
    "images": "photo folder -> ImageSet (processing copies)",
    "features": "ImageSet -> features + verified matches (database)",
    "matches": "database -> matches per pair (the one reader)",
    "sfm": "database -> SfMResult (mapping strategies)",
    "sfm_checks": "models -> the checked images",
    "two_view": "verified pairs -> relative poses, chained",
    "fallback": "ImageSet, SfMResult -> Starts (learned, guided)",
    "align": "prediction -> the SfM world, intrinsics",
    "refine": "Starts -> Solution (BA, choice of start)",
    "confidence": "Solution -> levels, which images to write",
    "export": "Solution -> transforms.json, sparse/0, ...",
}


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, name: str, is_package: bool = False) -> set[str]:
    """The ``rayinit`` modules a module's source imports (``from rayinit import x`` counts as importing
    ``rayinit.x`` where that is a module, else ``rayinit``)."""
    out = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "rayinit"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            if base.split(".")[0] == "rayinit":
                out |= {f"{base}.{a.name}" for a in node.names} | {base}
    return out


def graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the rayinit modules it imports (only names that are modules of ``root/rayinit``)."""
    files = {module_name(p, root): p for p in sorted((root / "rayinit").rglob("*.py"))}
    out = {}
    for name, path in files.items():
        found = imports_of(path.read_text(), name, path.name == "__init__.py")
        out[name] = {m for m in found if m in files and m != name and not name.startswith(m + ".")}
    return out


def stage_number(source: str) -> float | None:
    """2.2 for a docstring that starts "Stage 2b:" (a -> .1, b -> .2), None without one."""
    doc = ast.get_docstring(ast.parse(source)) or ""
    m = re.match(r"Stage (\d)([ab]?):", doc)
    return None if m is None else int(m.group(1)) + {"": 0.0, "a": 0.1, "b": 0.2}[m.group(2)]


def kind(name: str) -> str:
    if name == RECIPE:
        return "recipe"
    if name.startswith("rayinit.stages."):
        return "stage"
    return "tool" if name in TOOLS else "infrastructure"


def cycles(deps: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles (each as a list of modules, once), by depth-first search."""
    found, state, stack = [], {}, []

    def visit(m: str) -> None:
        state[m] = "open"
        stack.append(m)
        for d in sorted(deps.get(m, ())):
            if state.get(d) == "open":
                cycle = stack[stack.index(d):]
                if sorted(cycle) not in [sorted(c) for c in found]:
                    found.append(cycle)
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in sorted(deps):
        if m not in state:
            visit(m)
    return found


def violations(root: Path = ROOT) -> list[str]:
    """Every break of the module docstring's rules, one line each (empty: the layout holds)."""
    deps = graph(root)
    files = {module_name(p, root): p for p in (root / "rayinit").rglob("*.py")}
    numbers = {m: stage_number(files[m].read_text()) for m in deps if kind(m) == "stage"}
    out = [f"import cycle: {' -> '.join(c + c[:1])}" for c in cycles(deps)]
    out += [f"{m}: a stage without 'Stage N:' at the start of its docstring" for m, n in numbers.items()
            if n is None and m != "rayinit.stages"]
    for m, ds in sorted(deps.items()):
        for d in sorted(ds):
            km, kd = kind(m), kind(d)
            if km == "stage" and kd == "stage" and None not in (numbers[m], numbers[d]) and \
                    numbers[d] > numbers[m]:
                out.append(f"{m} (stage {numbers[m]:g}) imports the later stage {d} ({numbers[d]:g})")
            elif km in ("stage", "infrastructure") and kd in ("tool", "recipe"):
                out.append(f"{m} ({km}) imports the {kd} {d}")
            elif km == "infrastructure" and kd == "stage" and m != "rayinit":
                out.append(f"{m} (infrastructure) imports the stage {d}")
            elif km == "recipe" and kd == "tool" and d != "rayinit.cli":
                out.append(f"{m} (the recipe) imports the tool {d}")
    return out


def draw(png: Path, root: Path = ROOT) -> None:
    """The picture of the module docstring."""
    from PIL import Image, ImageDraw

    from rayinit.drawing import font

    deps = graph(root)
    files = {module_name(p, root): p for p in (root / "rayinit").rglob("*.py")}
    stages = sorted((m for m in deps if kind(m) == "stage" and m != "rayinit.stages"),
                    key=lambda m: (stage_number(files[m].read_text()), m))
    rows: dict[float, list[str]] = {}
    for m in stages:
        rows.setdefault(stage_number(files[m].read_text()), []).append(m)
    W, box_w, box_h, gap = 1500, 300, 58, 36
    H = 150 + len(rows) * (box_h + gap) + 110
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    title = ("rayinit: the pipeline as a package of stages. Arrow A -> B: B builds on A (imports it); every "
             "arrow runs down the recipe")
    d.text((20, 14), title, fill="black", font=font(20))
    where: dict[str, tuple[int, int, int, int]] = {}

    def box(name: str, label: str, role: str, x: int, y: int, fill: str) -> None:
        d.rectangle((x, y, x + box_w, y + box_h), fill=fill, outline="#333333", width=2)
        d.text((x + 8, y + 6), label, fill="black", font=font(15))
        d.text((x + 8, y + 30), role, fill="#333333", font=font(12))
        where[name] = (x, y, x + box_w, y + box_h)

    box(RECIPE, "rayinit.run (rayinit run) / pipelines/", "the command line; calls stages 1 .. 5b in order",
        40 + (W - 380 - box_w) // 2, 56, "#fde9c9")
    y = 56 + box_h + gap + 10
    for number, members in sorted(rows.items()):
        label = f"{int(number)}{'' if number == int(number) else 'ab'[round((number % 1) * 10) - 1]}"
        d.text((12, y + 18), label, fill="#555555", font=font(18))
        x0 = 50 + (W - 380 - len(members) * (box_w + 20)) // 2
        for k, m in enumerate(members):
            short = m.rpartition(".")[2]
            box(m, f"stages.{short}", ROLES.get(short, ""), x0 + k * (box_w + 20), y, "#dbe9f7")
        y += box_h + gap
    infra = sorted(m for m in deps if kind(m) == "infrastructure" and m.count(".") == 1
                   and m not in ("rayinit.stages", "rayinit.io", "rayinit.models", "rayinit.data"))
    d.rectangle((40, y, W - 360, y + 80), outline="#888888", width=2, fill="#f2f2f2")
    d.text((52, y + 8), "infrastructure (imported by every layer above; imports none of them)", fill="black",
           font=font(15))
    _wrap(d, ", ".join(m.removeprefix("rayinit.") for m in infra) + "; io/, models/, data/", 52, y + 34,
          W - 420, font(13))
    tools = sorted(m for m in deps if kind(m) == "tool" and m.count(".") == 1)
    d.rectangle((W - 330, 56, W - 20, y + 80), outline="#888888", width=2, fill="#f7f2fb")
    d.text((W - 318, 64), "tools (beside the pipeline)", fill="black", font=font(15))
    for k, m in enumerate(tools):
        d.text((W - 318, 92 + 22 * k), m.removeprefix("rayinit."), fill="#333333", font=font(13))
    left = min(x for x, _, _, _ in where.values()) - 24
    for earlier, later in builds_on(deps, stages):
        a, b = where[earlier], where[later]
        if b[1] - a[3] > gap + 5:  # past a row: round the boxes on the left
            path = [(a[0], (a[1] + a[3]) // 2), (left, (a[1] + a[3]) // 2), (left, (b[1] + b[3]) // 2),
                    (b[0], (b[1] + b[3]) // 2)]
            left -= 10
            _arrow(d, path)
        else:
            _arrow(d, _ends(a, b))
    _arrow(d, _ends(where[RECIPE], where[stages[0]]))
    png.parent.mkdir(parents=True, exist_ok=True)
    img.save(png)


def builds_on(deps: dict[str, set[str]], stages: list[str]) -> list[tuple[str, str]]:
    """(earlier, later) for each stage a later stage imports, without the pairs a longer chain of such
    imports already links (the transitive reduction: the picture's arrows)."""
    edges = {(d, m) for m in stages for d in deps[m] if d in stages}
    reach = {m: {d for d in deps[m] if d in stages} for m in stages}
    changed = True
    while changed:  # reach[m]: every stage m builds on, directly or not
        changed = False
        for m in stages:
            more = set().union(*(reach[d] for d in reach[m])) - reach[m]
            if more:
                reach[m] |= more
                changed = True
    return sorted((a, b) for a, b in edges
                  if not any(a in reach[c] for c in reach[b] if c != a))


def _wrap(d, text: str, x: int, y: int, width: int, f) -> None:
    line = ""
    for word in text.split(" "):
        if d.textlength(line + " " + word, font=f) > width:
            d.text((x, y), line, fill="#333333", font=f)
            y, line = y + 20, word
        else:
            line = f"{line} {word}".strip()
    d.text((x, y), line, fill="#333333", font=f)


def _ends(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> list[tuple[int, int]]:
    """From box a to box b: bottom centre to top centre (side to side within a row)."""
    if a[1] == b[1]:
        ya, yb = (a[1] + a[3]) // 2, (b[1] + b[3]) // 2
        return [(a[0], ya), (b[2], yb)] if a[0] > b[0] else [(a[2], ya), (b[0], yb)]
    return [((a[0] + a[2]) // 2, a[3]), ((b[0] + b[2]) // 2, b[1])]


def _arrow(d, path: list[tuple[int, int]]) -> None:
    """A polyline with a head at its last point."""
    import math

    d.line(path, fill="#1f4e79", width=2)
    (x0, y0), (x1, y1) = path[-2], path[-1]
    angle = math.atan2(y1 - y0, x1 - x0)
    for turn in (2.6, -2.6):
        d.line([(x1, y1), (x1 + 12 * math.cos(angle + turn), y1 + 12 * math.sin(angle + turn))],
               fill="#1f4e79", width=2)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--png", type=Path, default=ROOT / "docs" / "images" / "code_layout.png")
    args = parser.parse_args()
    broken = violations()
    print("\n".join(broken) if broken else "the layout holds: no cycles, no import runs back up")
    draw(args.png)
    print(f"wrote {args.png}")
