"""The device-machine training command: its dry run where open3d, pycolmap and trimesh are missing."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rayinit import device_train
from rayinit.data import raycast
from rayinit.models import load_model

REPO = Path(__file__).resolve().parents[1]
MISSING_ON_DEVICE = "open3d,pycolmap,trimesh"


def without_device_missing_packages() -> dict:
    """A subprocess environment in which the packages the device machine lacks cannot be imported."""
    blocker = str(REPO / "tests" / "blocked")
    return {**os.environ, "PYTHON": sys.executable, "BLOCKED_IMPORTS": MISSING_ON_DEVICE,
            "PYTHONPATH": blocker, "OMP_NUM_THREADS": "1"}


def test_dry_run_writes_the_returned_files(tmp_path):
    out = tmp_path / "OUT"
    env = {**without_device_missing_packages(), "OUT": str(out)}
    # spawned workers, as for rendering on CUDA: they must start and import without the blocked packages
    subprocess.run(["bash", "scripts/device_train.sh", "--dry-run", "--worker-start", "spawn"], cwd=REPO,
                   env=env, check=True, timeout=300, capture_output=True)
    files = {p.name for p in out.iterdir()}
    assert files == {"model.safetensors", "model.json", "metrics.csv", "summary.json", "log.txt"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dry_run"] and summary["raycaster"] == "torch" and summary["render_device"] == "cpu"
    probe = summary["probes"][0]
    assert summary["steps"] == summary["planned_steps"] == probe["steps"] + device_train.DRY_STEPS
    assert summary["samples"] == 2 * summary["steps"] and summary["samples_per_s"] > 0
    assert summary["wall_s"] <= summary["budget_s"] and summary["weights"]["dtype"] == "float32"
    with open(out / "metrics.csv", newline="") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == list(range(1, summary["steps"] + 1))
    model = load_model(out / "model")
    assert model.config["name"] == "dry_run" and model.training_info["step"] == summary["steps"]
    assert "device_train:" in (out / "log.txt").read_text()


def test_rayinit_train_runs_without_them(tmp_path):
    env = {**without_device_missing_packages(), "PYTHONPATH": f"{REPO}:{REPO / 'tests' / 'blocked'}"}
    cmd = [sys.executable, "-m", "rayinit.cli", "train", "--config", "tiny_test", "--max-steps", "1",
           "--out", str(tmp_path / "run"), "--no-progress"]
    subprocess.run(cmd, cwd=REPO, env=env, check=True, timeout=120, capture_output=True)
    assert (tmp_path / "run" / "latest.safetensors").is_file()


def test_plan_steps_and_export_dtype():
    assert device_train.plan_steps(10, 0.5, 5.0, 105.0) == 10 + 194  # 3% margin
    assert device_train.plan_steps(10, 0.1, 5.0, 2.0) == 10
    assert device_train.export_dtype(10 * 2**20) == "float32"
    assert device_train.export_dtype(20 * 2**20) == "float16"
    with pytest.raises(ValueError, match="16 MiB"):
        device_train.export_dtype(40 * 2**20)


def test_a_failed_probe_falls_back_to_the_other_render_device(tmp_path, monkeypatch):
    monkeypatch.setenv(raycast.BACKEND_ENV, "torch")
    monkeypatch.setenv(raycast.DEVICE_ENV, "cpu")  # restored afterwards: probes set it
    conf = device_train.device_config("synthetic_cpu", dry_run=True, workers=0, cuda=False)
    probes = device_train.run_probes(conf, ["cuda", "cpu"], tmp_path, 0.5, "cpu")
    if torch.cuda.is_available():
        assert [p["render_device"] for p in probes] == ["cuda", "cpu"]
    else:  # casting on CUDA fails here: only the CPU probe remains
        assert [p["render_device"] for p in probes] == ["cpu"]
    assert probes[0]["steps"] >= 1 and (tmp_path / probes[0]["render_device"] / "checkpoint.pt").is_file()
