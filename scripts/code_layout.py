"""The code's layout as a picture, and the rules it follows (``tests/test_layout.py`` checks them).

    .venv/bin/python scripts/code_layout.py [--png docs/images/code_layout.png]

Every module of ``rayinit/`` is one of: the recipe (``rayinit.run``: the command line and the stages in
order), a module of a stage (a stage is a module or a subpackage directly under ``rayinit/stages/``,
numbered in the first line of its own docstring, the module's or the subpackage's ``__init__.py``:
"Stage 2: ..."; a subpackage's other modules are that stage's own helpers), a tool (commands and
programs beside the pipeline: benchmark, train, demo, ...) or infrastructure (everything else: the data
the stages pass and share, the database, geometry, conventions, file formats, models). A imports B where
A imports B anywhere (also inside a function). The rules:

- no import cycles between modules;
- a module of one stage imports no module of another stage (the stages are peers: what two of them
  share is infrastructure, and the recipe hands each stage's output to the next);
- infrastructure imports no stage, no tool and not the recipe;
- the recipe imports no tool; no stage and no infrastructure imports the recipe (``pipelines/*.py`` run
  it: a script names its own inputs and options, not the stages, where the recipe takes its input);
- no function of a stage changes a parameter named ``report`` or ``timings`` (an item or attribute set,
  ``|=``, ``del``, ``update`` ...): a stage returns its ``rayinit.record.Record``, the recipe merges them.

The picture draws the recipe on top, the stages below it in their order (each box: what the stage reads
and writes, its own helper modules, the infrastructure it uses), an arrow from each stage to the next
(the recipe hands it on), infrastructure at the bottom and the tools beside.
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
    "sfm": "ImageSet -> database (features, verified matches) -> SfMResult (checked mapping)",
    "fallback": "ImageSet, SfM solution, database -> Starts (learned, guided, two-view)",
    "refine": "Starts, database -> Refined: one Solution (BA, choice of start)",
    "export": "Solution, the run's Record -> confidence levels; transforms.json, sparse/0, report.json, ...",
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


def stage_number(source: str) -> int | None:
    """2 for a docstring that starts "Stage 2:", None without one."""
    doc = ast.get_docstring(ast.parse(source)) or ""
    m = re.match(r"Stage (\d+):", doc)
    return None if m is None else int(m.group(1))


def kind(name: str) -> str:
    if name == RECIPE:
        return "recipe"
    if name.startswith("rayinit.stages."):
        return "stage"
    return "tool" if name in TOOLS else "infrastructure"


def stage_of(name: str) -> str | None:
    """The stage a module belongs to: ``rayinit.stages.X`` for ``rayinit.stages.X`` and its submodules
    (None for a module outside the stages)."""
    parts = name.split(".")
    return ".".join(parts[:3]) if kind(name) == "stage" else None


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


RUN_DICTS = ("report", "timings")
_CHANGES = {"update", "setdefault", "pop", "popitem", "clear", "append", "extend", "insert", "remove"}


def changed_parameters(source: str) -> list[tuple[int, str, str]]:
    """(line, function, parameter) where a function of ``source`` changes a parameter named in
    ``RUN_DICTS``: sets an item or attribute of it (at any depth), ``|=`` / ``+=`` it, ``del`` from it or
    calls a changing method (``update``, ``setdefault``, ...) on it or on an item of it."""
    found = []

    def root(node: ast.AST) -> str | None:
        while isinstance(node, ast.Subscript | ast.Attribute):
            node = node.value
        return node.id if isinstance(node, ast.Name) else None

    for func in ast.walk(ast.parse(source)):
        if not isinstance(func, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        args = func.args
        names = {a.arg for a in [*args.posonlyargs, *args.args, *args.kwonlyargs]} & set(RUN_DICTS)
        for node in ast.walk(func):
            targets = []
            if isinstance(node, ast.Assign | ast.Delete):
                targets = [t for t in node.targets if isinstance(t, ast.Subscript | ast.Attribute)]
            elif isinstance(node, ast.AugAssign):
                targets = [node.target]
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                  and node.func.attr in _CHANGES):
                targets = [node.func.value]
            found += [(node.lineno, func.name, root(t)) for t in targets if root(t) in names]
    return sorted(set(found))


def violations(root: Path = ROOT) -> list[str]:
    """Every break of the module docstring's rules, one line each (empty: the layout holds)."""
    deps = graph(root)
    files = {module_name(p, root): p for p in (root / "rayinit").rglob("*.py")}
    out = [f"import cycle: {' -> '.join(c + c[:1])}" for c in cycles(deps)]
    out += [f"{m}: a stage without 'Stage N:' at the start of its docstring" for m in stages(deps)
            if stage_number(files[m].read_text()) is None]
    out += [f"{m}:{line} {func} changes its parameter {name}: a stage returns a Record" for m in sorted(files)
            if kind(m) == "stage" for line, func, name in changed_parameters(files[m].read_text())]
    for m, ds in sorted(deps.items()):
        for d in sorted(ds):
            km, kd = kind(m), kind(d)
            if km == "stage" and kd == "stage" and stage_of(m) != stage_of(d):
                out.append(f"{m} imports {d} of another stage, {stage_of(d)}")
            elif km in ("stage", "infrastructure") and kd in ("tool", "recipe"):
                out.append(f"{m} ({km}) imports the {kd} {d}")
            elif km == "infrastructure" and kd == "stage" and m != "rayinit":
                out.append(f"{m} (infrastructure) imports the stage {d}")
            elif km == "recipe" and kd == "tool" and d != "rayinit.cli":
                out.append(f"{m} (the recipe) imports the tool {d}")
    return out


def stages(deps: dict[str, set[str]]) -> list[str]:
    """The stages (a module or subpackage directly under ``rayinit.stages``), by name."""
    return sorted({stage_of(m) for m in deps if kind(m) == "stage" and m != "rayinit.stages"})


def draw(png: Path, root: Path = ROOT) -> None:
    """The picture of the module docstring."""
    from PIL import Image, ImageDraw

    from rayinit.drawing import font

    deps = graph(root)
    files = {module_name(p, root): p for p in (root / "rayinit").rglob("*.py")}
    infra = sorted(m for m in deps if kind(m) == "infrastructure" and m.count(".") == 1
                   and m not in ("rayinit.stages", "rayinit.io", "rayinit.models", "rayinit.data"))
    order = sorted(stages(deps), key=lambda m: (stage_number(files[m].read_text()) or 0, m))
    W, box_w, box_h, gap = 1500, 760, 78, 34
    H = 150 + len(order) * (box_h + gap) + 110
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    title = ("rayinit: the pipeline as peer stages over shared infrastructure. The recipe calls them in "
             "order and hands each one's output to the next; no stage imports another")
    _wrap(d, title, 20, 8, W - 40, font(18), "black")
    x0 = 60 + (W - 380 - box_w) // 2
    where: list[tuple[int, int, int, int]] = []

    def box(label: str, lines: list[str], y: int, fill: str) -> None:
        d.rectangle((x0, y, x0 + box_w, y + box_h), fill=fill, outline="#333333", width=2)
        d.text((x0 + 8, y + 6), label, fill="black", font=font(15))
        for k, line in enumerate(lines):
            d.text((x0 + 8, y + 30 + 20 * k), line, fill="#333333", font=font(12))
        where.append((x0, y, x0 + box_w, y + box_h))

    box("rayinit.run (rayinit run) / pipelines/",
        [f"the command line; calls stages 1 .. {len(order)} in order, hands each one's output to the next"],
        56, "#fde9c9")
    y = 56 + box_h + gap
    for m in order:
        short = m.rpartition(".")[2]
        number = stage_number(files[m].read_text())
        d.text((20, y + 26), str(number), fill="#555555", font=font(18))
        own = sorted(h.rpartition(".")[2] for h in deps if stage_of(h) == m and h != m)
        used = sorted({_top(i, files) for h in deps if stage_of(h) == m for i in deps[h]
                       if kind(i) == "infrastructure" and i != "rayinit"})
        label = f"stages.{short}" + (f"/  (own helpers: {', '.join(own)})" if own else "")
        box(label, [ROLES.get(short, ""), "uses: " + ", ".join(used)], y, "#dbe9f7")
        y += box_h + gap
    for a, b in zip(where, where[1:], strict=False):
        _arrow(d, [((a[0] + a[2]) // 2, a[3]), ((b[0] + b[2]) // 2, b[1])])
    d.rectangle((40, y, W - 360, y + 80), outline="#888888", width=2, fill="#f2f2f2")
    d.text((52, y + 8), "infrastructure (what the stages share; imports no stage, no tool, not the recipe)",
           fill="black", font=font(15))
    _wrap(d, ", ".join(m.removeprefix("rayinit.") for m in infra) + "; io/, models/, data/", 52, y + 34,
          W - 420, font(13))
    tools = sorted(m for m in deps if kind(m) == "tool" and m.count(".") == 1)
    d.rectangle((W - 330, 56, W - 20, y + 80), outline="#888888", width=2, fill="#f7f2fb")
    d.text((W - 318, 64), "tools (beside the pipeline)", fill="black", font=font(15))
    for k, m in enumerate(tools):
        d.text((W - 318, 92 + 22 * k), m.removeprefix("rayinit."), fill="#333333", font=font(13))
    png.parent.mkdir(parents=True, exist_ok=True)
    img.save(png)


def _top(name: str, files: dict[str, Path]) -> str:
    """An infrastructure module as the picture names it: ``geometry``; ``io/`` for ``rayinit.io.colmap``."""
    top = ".".join(name.split(".")[:2])
    return top.removeprefix("rayinit.") + ("/" if files[top].name == "__init__.py" else "")


def _wrap(d, text: str, x: int, y: int, width: int, f, fill: str = "#333333") -> None:
    line = ""
    for word in text.split(" "):
        if d.textlength(line + " " + word, font=f) > width:
            d.text((x, y), line, fill=fill, font=f)
            y, line = y + 22, word
        else:
            line = f"{line} {word}".strip()
    d.text((x, y), line, fill=fill, font=f)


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
    print("\n".join(broken) if broken else "the layout holds: no cycles, no stage imports another")
    draw(args.png)
    print(f"wrote {args.png}")
