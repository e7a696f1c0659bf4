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
from rayinit.models import RayModel, load_model, save_model
from rayinit.models.shards import join, split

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
    # and files of at most 50 KiB, so that the weights (130 KB) come back in 3 shards
    # (a 2-minute budget: the dry run's fixed steps must not be cut short on a loaded machine)
    cmd = ["bash", "scripts/device_train.sh", "--dry-run", "--config", "device_cnn_small", "--worker-start",
           "spawn", "--max-file-mib", "0.05", "--budget-minutes", "2"]
    subprocess.run(cmd, cwd=REPO, env=env, check=True, timeout=300, capture_output=True)
    shards = [f"model-0000{i}-of-00003.safetensors" for i in (1, 2, 3)]
    others = {"model.json", "metrics.csv", "summary.json", "log.txt"}
    assert {p.name for p in out.iterdir()} == {*shards, *others}
    assert all(p.stat().st_size <= 0.05 * 2**20 for p in out.iterdir())
    summary = json.loads((out / "summary.json").read_text(), parse_constant=pytest.fail)  # no NaN
    assert summary["dry_run"] and summary["raycaster"] == "torch" and summary["render_device"] == "cpu"
    probe = summary["probes"][0]
    assert summary["steps"] == summary["planned_steps"] == probe["steps"] + device_train.DRY_STEPS
    assert summary["samples"] == 2 * summary["steps"] and summary["samples_per_s"] > 0
    assert summary["wall_s"] <= summary["budget_s"]
    assert summary["weights"]["dtype"] == "float32" and summary["weights"]["files"] == shards
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(1, summary["steps"] + 1))
    assert summary["loss"] == float(rows[-1]["loss"])
    model = load_model(join(out / "model", tmp_path / "joined" / "model"))
    assert model.config["name"] == "dry_run" and model.training_info["step"] == summary["steps"]
    assert "device_train:" in (out / "log.txt").read_text()


def test_the_default_recipe_reads_the_carried_efficientnet_weights(tmp_path):
    """The default device recipe (EfficientNet-Lite0 backbone): its dry run loads the weight file at
    runs/device/efficientnet-lite0.pth, where the command carries it (the device has no pip), exactly."""
    from rayinit.models.efficientnet import WEIGHTS_ENV, load_lite0, weights_path

    repo = tmp_path / "repo"  # the command's working tree, with the carried file
    repo.mkdir()
    for name in ("rayinit", "configs", "scripts"):
        (repo / name).symlink_to(REPO / name)
    (repo / "runs" / "device").mkdir(parents=True)
    sd = torch.load(weights_path(), weights_only=True)
    sd["_conv_stem.weight"] = 2 * sd["_conv_stem.weight"]  # marked: these must be the weights it trains on
    torch.save(sd, repo / "runs" / "device" / "efficientnet-lite0.pth")
    out = tmp_path / "OUT"
    env = {**without_device_missing_packages(), "OUT": str(out)}
    env.pop(WEIGHTS_ENV, None)
    subprocess.run(["bash", "scripts/device_train.sh", "--dry-run", "--budget-minutes", "2"], cwd=repo,
                   env=env, check=True, timeout=300, capture_output=True)
    assert json.loads((out / "summary.json").read_text())["config"] == "device_effnet_capture-dry-run"
    model = load_model(out / "model")
    assert model.config["backbone"]["name"] == "efficientnet"
    stem = model.feature_extractor.net._conv_stem.weight
    assert torch.equal(stem, 2 * load_lite0()._conv_stem.weight)  # the carried file's, frozen in training
    (repo / "runs" / "device" / "efficientnet-lite0.pth").unlink()
    env[WEIGHTS_ENV] = str(tmp_path / "missing.pth")
    failed = subprocess.run(["bash", "scripts/device_train.sh", "--dry-run"], cwd=repo, env=env,
                            timeout=300, capture_output=True, text=True)
    assert failed.returncode != 0 and "missing.pth" in failed.stdout + failed.stderr


def test_rayinit_train_runs_without_them(tmp_path):
    env = {**without_device_missing_packages(), "PYTHONPATH": f"{REPO}:{REPO / 'tests' / 'blocked'}"}
    cmd = [sys.executable, "-m", "rayinit.cli", "train", "--config", "tiny_test", "--max-steps", "1",
           "--out", str(tmp_path / "run"), "--no-progress"]
    subprocess.run(cmd, cwd=REPO, env=env, check=True, timeout=120, capture_output=True)
    assert (tmp_path / "run" / "latest.safetensors").is_file()


def test_plan_steps_and_export_dtype():
    assert device_train.plan_steps(10, 0.5, 5.0, 105.0) == 10 + 194  # 3% margin
    assert device_train.plan_steps(10, 0.1, 5.0, 2.0) == 10
    mib = 2**20
    assert device_train.export_dtype(40 * mib, 16 * mib) == "float32"  # the cpu model: 39 MiB, 3 shards
    assert device_train.export_dtype(100 * mib, 16 * mib) == "float16"
    with pytest.raises(ValueError, match="56 MiB"):
        device_train.export_dtype(120 * mib, 16 * mib)


def test_shards_split_and_join(tmp_path):
    model = RayModel({"name": "t", "grid": 2, "image_size": 32, "transformer": {"hidden": 32, "depth": 2,
                      "heads": 2, "mlp_ratio": 2.0, "max_images": 8},
                      "backbone": {"name": "cnn", "feature_dim": 16, "channels": [8, 8, 8]}})
    weights, _ = save_model(model, tmp_path / "m")
    assert split(tmp_path / "m", 1 << 30) == [weights]  # small enough: left as it is
    parts = split(tmp_path / "m", 100_000)
    assert len(parts) > 1 and not weights.exists() and all(p.stat().st_size <= 100_000 for p in parts)
    loaded = load_model(join(tmp_path / "m", tmp_path / "back" / "m"))
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    with pytest.raises(ValueError, match="more than a shard"):
        split(tmp_path / "back" / "m", 1000)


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
