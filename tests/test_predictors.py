"""The learned camera predictors' registry (``rayinit.predictors``): one module per predictor, whose names
the fallback stage, ``rayinit run --method``, the benchmark and the README's table read."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rayinit import predictors

ROOT = Path(__file__).resolve().parents[1]


def test_every_predictor_module_has_the_registry_interface():
    for name in predictors.NAMES:
        found = predictors.module(name)
        assert isinstance(found.LABEL, str) and callable(found.predict)
        assert {"model", "samples", "device", "seed"} <= set(found.confs["default"])
    with pytest.raises(ValueError, match="unknown predictor 'gan': choose from diffusion, regression"):
        predictors.module("gan")


def test_the_registry_predicts_what_predict_cameras_does(tiny_model):
    from rayinit.models import load_model, predict_cameras

    net = load_model(tiny_model)
    gen = np.random.default_rng(0)
    images = [gen.integers(0, 255, (60, 80, 3), dtype=np.uint8) for _ in range(3)]
    for name, steps in (("diffusion", 3), ("regression", None)):
        got = predictors.predict(name, images, None, {"model": net, "steps": steps, "samples": 2, "seed": 1})
        want = predict_cameras(images, model=net, method=name, steps=steps, samples=2, seed=1, guidance=None,
                               sampler_guidance=None)
        for a, b in zip(got, want, strict=True):
            for key in ("R", "t", "K", "rays"):
                np.testing.assert_array_equal(a[key], b[key])


def test_the_commands_list_what_the_registry_holds():
    from rayinit import benchmark, run
    from rayinit.cli import build_parser

    assert run.METHODS == predictors.NAMES and benchmark.KINDS[:len(predictors.NAMES)] == predictors.NAMES
    parser = build_parser(["run", "benchmark"])
    sub = next(a for a in parser._actions if a.dest == "command").choices
    method = next(a for a in sub["run"]._actions if a.dest == "method")
    assert tuple(method.choices) == predictors.NAMES
    assert all(f"  {name} " in sub["benchmark"].description for name in predictors.NAMES)


def test_the_readme_table_lists_the_predictors():
    readme = (ROOT / "README.md").read_text()
    rows = re.findall(r"^\| `--method (\w+)` \| `rayinit/predictors/(\w+)\.py` \|", readme, re.M)
    assert rows == [(name, name) for name in predictors.NAMES]


def test_the_registry_and_the_commands_import_no_torch():
    code = ("import sys\nfrom rayinit import predictors\nfrom rayinit.cli import build_parser\n"
            "[predictors.module(n) for n in predictors.NAMES]\nbuild_parser(['run', 'benchmark'])\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
