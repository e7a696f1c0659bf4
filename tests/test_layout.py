"""The code's layout: no function in ``rayinit/`` longer than 80 lines unless the line above it says why."""

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rayinit"
MAX_LINES = 80
REASON = "# long:"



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
        for line, name, length in long_functions(path.read_text()):
            offenders.append(f"{relative}:{line} {name} {length} lines")
    assert not offenders, (
        f"functions over {MAX_LINES} lines; split them, or say why in a '{REASON}' comment above the def:\n"
        + "\n".join(offenders)
    )


def _layout():
    spec = importlib.util.spec_from_file_location("code_layout", ROOT / "scripts" / "code_layout.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_no_import_cycle_and_no_stage_imports_another():
    """scripts/code_layout.py's rules on the real tree: no cycles, no module of one stage imports a module of
    another stage (they share infrastructure only), infrastructure no stage, no stage or infrastructure the
    recipe."""
    assert _layout().violations() == []


def test_layout_rules_catch_each_break(tmp_path):
    files = {
        "rayinit/__init__.py": "",
        "rayinit/run.py": "from rayinit.stages import images\nfrom rayinit import benchmark\n",
        "rayinit/benchmark.py": "from rayinit import run\n",
        "rayinit/geometry.py": "from rayinit.stages import export\n",
        "rayinit/two_view.py": "",
        "rayinit/stages/__init__.py": '"""The stages."""\n',
        "rayinit/stages/images.py": '"""Stage 1: images."""\nfrom rayinit.stages import export\n',
        "rayinit/stages/sfm/__init__.py": '"""Stage 2: SfM."""\nfrom rayinit.stages.sfm import checks\n',
        "rayinit/stages/sfm/checks.py": '"""A helper: no number."""\nfrom rayinit import two_view\n',
        "rayinit/stages/export/__init__.py": '"""Stage 5: outputs."""\nfrom rayinit.stages.images import x\n',
        "rayinit/stages/export/confidence.py": '"""Levels."""\n\ndef f():\n    from rayinit import run\n',
        "rayinit/stages/export/table.py": ('"""A helper."""\nfrom rayinit.stages.export import confidence\n'
                                          "from rayinit.stages.sfm.checks import agreement\n"),
        "rayinit/stages/nameless.py": '"""No number."""\n',
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = _layout().violations(tmp_path)
    assert any(v.startswith("import cycle: rayinit.stages.export -> rayinit.stages.images") or
               v.startswith("import cycle: rayinit.stages.images -> rayinit.stages.export") for v in found)
    # a stage imports another stage, and a stage's helper another stage's helper (its own helper: allowed)
    other = "of another stage, rayinit.stages"
    assert f"rayinit.stages.images imports rayinit.stages.export {other}.export" in found
    assert f"rayinit.stages.export.table imports rayinit.stages.sfm.checks {other}.sfm" in found
    assert not [v for v in found if "confidence of another stage" in v or v.startswith("rayinit.stages.sfm ")]
    assert "rayinit.geometry (infrastructure) imports the stage rayinit.stages.export" in found
    assert "rayinit.run (the recipe) imports the tool rayinit.benchmark" in found
    assert "rayinit.stages.export.confidence (stage) imports the recipe rayinit.run" in found
    # only a stage's own module needs its number, not its helpers
    assert [v for v in found if "without 'Stage N:'" in v] == [
        "rayinit.stages.nameless: a stage without 'Stage N:' at the start of its docstring"]
    assert len(found) == 9, found  # the two cycles, export -> images too; nothing else


def test_the_rule_finds_a_stage_that_changes_the_runs_dicts(tmp_path):
    layout = _layout()
    source = ("def main(conf, starts, report, timings):\n    report['a']['b'] = 1\n    timings |= {'x': 1}\n"
              "    report.setdefault('t', {})['e'] = 2\n    kept = report['a']\n    starts.x = 3\n"
              "def local(conf):\n    report = {}\n    report['a'] = 1\n")
    assert layout.changed_parameters(source) == [(2, "main", "report"), (3, "main", "timings"),
                                                 (4, "main", "report")]
    (tmp_path / "rayinit" / "stages").mkdir(parents=True)
    (tmp_path / "rayinit" / "__init__.py").write_text("")
    (tmp_path / "rayinit" / "stages" / "__init__.py").write_text("")
    (tmp_path / "rayinit" / "stages" / "refine.py").write_text('"""Stage 4: refine."""\n' + source)
    assert layout.violations(tmp_path) == [
        f"rayinit.stages.refine:{line} main changes its parameter {name}: a stage returns a Record"
        for line, name in ((3, "report"), (4, "timings"), (5, "report"))]


def test_every_stage_main_has_the_one_shape():
    """``main(conf, <inputs>, <paths>) -> <output>`` (rayinit/stages/__init__.py): conf first, no
    parameter for the run's report or timings, a return annotation; the output of a stage that adds to
    report.json or the timings carries its ``Record`` (export returns report.json as written)."""
    import dataclasses
    import inspect
    import typing

    from rayinit.record import Record
    from rayinit.stages import export, fallback, images, refine, sfm

    stages = {"images": images, "sfm": sfm, "fallback": fallback, "refine": refine, "export": export}
    layout = _layout()
    assert sorted(stages) == sorted(m.rpartition(".")[2] for m in layout.stages(layout.graph()))
    for name, module in stages.items():
        params = list(inspect.signature(module.main).parameters.values())
        hints = typing.get_type_hints(module.main)
        assert params[0].name == "conf" and hints["conf"] is dict and "default" in module.confs, name
        assert not {p.name for p in params} & {"report", "timings"}, name
        assert "return" in hints, name
        if name in ("sfm", "fallback", "refine"):
            fields = {f.name: f.type for f in dataclasses.fields(hints["return"])}
            assert fields.get("record") in (Record, "Record"), name


RECIPE = ("fallback.main", "refine.main", "export.main")


def stage_calls(source: str) -> set[str]:
    """The ``module.main`` calls among ``RECIPE`` in ``source``."""
    calls = set()
    for node in ast.walk(ast.parse(source)):
        func = node.func if isinstance(node, ast.Call) else None
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
            calls.add(f"{func.value.id}.{func.attr}")
    return calls & set(RECIPE)


def test_the_stage_sequence_is_written_once():
    """Stages 3-5 are called from rayinit/run.py's recipe only (stage 5's ``export.main`` runs its own
    ``confidence.main``); pipelines/, the benchmark and the plugin call the recipe (``run.main``,
    ``run.place_and_refine``, ``run.write_outputs``)."""
    assert stage_calls("from x import fallback\ns = fallback.main(c)\nexport.main(c, s)\n") == {
        "fallback.main", "export.main"}
    found = {}
    folders = [ROOT / name for name in ("pipelines", "benchmarks", "scripts")]
    for path in [*PACKAGE.rglob("*.py"), *(p for folder in folders for p in folder.glob("*.py"))]:
        calls = stage_calls(path.read_text())
        if calls:
            found[str(path.relative_to(ROOT))] = calls
    assert found == {"rayinit/run.py": set(RECIPE)}


def repeated_blocks(sources: dict[str, str], size: int = 6) -> list[tuple[str, int, str, int]]:
    """(file, line, file, line) of each block of ``size`` code lines (stripped; blank and comment lines
    skipped) that appears a second time, in another file or further on in the same one."""
    first: dict[tuple, tuple[str, int]] = {}
    found = []
    for name, source in sources.items():
        lines = [(n, text.strip()) for n, text in enumerate(source.splitlines(), 1)]
        lines = [(n, text) for n, text in lines if text and not text.startswith("#")]
        for k in range(len(lines) - size + 1):
            block = tuple(text for _, text in lines[k:k + size])
            where = (name, lines[k][0])
            seen = first.setdefault(block, where)
            if seen != where and (seen[0] != name or where[1] - seen[1] >= size):
                found.append((*seen, *where))
    return found


def test_no_block_of_six_lines_is_repeated_between_the_recipe_pipelines_and_stages():
    body = "\n".join(f"x{i} = f({i})" for i in range(6))
    assert repeated_blocks({"a.py": body, "b.py": "# a copy\n" + body.replace("\n", "\n\n")}) == [
        ("a.py", 1, "b.py", 2)]
    assert repeated_blocks({"a.py": body + "\n" + body}) == [("a.py", 1, "a.py", 7)]
    assert repeated_blocks({"a.py": body, "b.py": body.replace("f(5)", "g(5)")}) == []
    paths = [PACKAGE / "run.py", *sorted((ROOT / "pipelines").glob("*.py")),
             *sorted((PACKAGE / "stages").rglob("*.py"))]
    sources = {path.relative_to(ROOT).as_posix(): path.read_text() for path in paths}
    assert repeated_blocks(sources) == []
