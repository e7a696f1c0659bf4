"""Training (single process, exact resume, 2-process DDP on gloo), validation metrics and config errors."""

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rayinit import train
from rayinit import validation as val_lib
from rayinit.cli import main as cli_main

REPO = Path(__file__).resolve().parents[1]
TINY_MODEL = {
    "name": "tiny", "mode": "diffusion", "image_size": 32, "grid": 2,
    "backbone": {"name": "cnn", "feature_dim": 16, "channels": [8, 8, 8]},
    "transformer": {"hidden": 32, "depth": 1, "heads": 2, "mlp_ratio": 2.0, "max_images": 4},
}
TINY = {
    "name": "tiny", "model": TINY_MODEL,
    "data": {"source": "synthetic", "n_views": [2, 3], "render_size": 32},
    "batch_size": 2, "steps": 6, "optim": {"lr": 1e-3, "warmup_steps": 2},
    "num_workers": 0, "threads": 1, "log_every": 1, "checkpoint_every": 2, "val_every": 0,
    "val": {"scenes": 1, "views": 3, "n_views": [2, 3], "render_size": 32, "steps": 2},
}


def tiny(**changes) -> dict:
    conf = copy.deepcopy(TINY)
    conf.update(changes)
    return conf


def test_single_process_run_writes_checkpoint_metrics_and_weights(tmp_path):
    from rayinit.models import load_model

    res = train.main(tiny(val_every=2), tmp_path / "run", max_steps=3, progress=False)
    assert res["step"] == 3
    out = tmp_path / "run"
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["step"] == 3 and {"model", "optimizer", "scheduler", "scaler", "rng"} <= set(state)
    rows = (out / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:4] == ["step", "loss", "lr", "sec_per_step"]
    assert "val_rot@15_N2" in header and "val_cc@0.1_mean" in header
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    assert rows[2].split(",")[header.index("val_rot@15_mean")] != ""  # validated at step 2
    model = load_model(out / "latest")
    assert model.training_info["step"] == 3
    with pytest.raises(FileExistsError, match="--resume"):
        train.main(tiny(), out, max_steps=4, progress=False)


def test_resume_is_exact(tmp_path):
    straight = train.main(tiny(), tmp_path / "a", max_steps=4, progress=False)["model"].state_dict()
    train.main(tiny(), tmp_path / "b", max_steps=2, progress=False)
    resumed = train.main(tiny(), tmp_path / "b", resume=True, max_steps=4, progress=False)
    assert resumed["step"] == 4
    sd = resumed["model"].state_dict()
    for key, value in straight.items():
        assert torch.equal(value, sd[key]), key
    steps = [r.split(",")[0] for r in (tmp_path / "b" / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == ["1", "2", "3", "4"]


@pytest.mark.parametrize("mode", ["regression", "rt"])
def test_other_modes_train(tmp_path, mode):
    conf = train.load_config(tiny(mode=mode))
    assert conf["mode"] == conf["model"]["mode"] == mode
    res = train.main(conf, tmp_path / mode, max_steps=1, progress=False)
    assert np.isfinite(res["loss"])
    val = val_lib.evaluate(res["model"], conf["val"])
    assert set(val_lib.metric_keys(conf["val"])) <= set(val)


def test_shipped_train_configs_resolve():
    modes = {}
    for path in sorted((REPO / "configs" / "train").glob("*.json")):
        conf = train.load_config(path)
        modes[path.stem] = conf["mode"]
    assert modes["synthetic_cpu"] == "diffusion"
    assert modes["synthetic_cpu_regression"] == "regression"
    assert modes["synthetic_cpu_rt"] == "rt"
    assert modes["co3d_paper"] == "diffusion"
    capture = train.load_config("capture_cpu")
    assert capture["data"]["style"] == capture["val"]["style"] == "capture"


def test_scene_style_and_curriculum():
    conf = train.load_config(tiny(data={**TINY["data"], "style": "capture",
                                        "curriculum": {"max_arc_deg_start": 10, "max_arc_deg_end": 90,
                                                       "steps": 4}}))
    batches = train.StepBatches(conf)
    assert [batches.max_arc(s) for s in (0, 2, 4, 9)] == [10, 50, 90, 90]
    ds = batches._synthetic_for(batches.step_views(0))
    assert ds.style == "capture"
    batch, expected = batches[0], [ds.sample(i, 10) for i in batches.indices(0)]
    assert torch.equal(batch["images"], torch.stack([e["images"] for e in expected]))
    assert not torch.equal(batch["R"], torch.stack([ds[i]["R"] for i in batches.indices(0)]))
    scenes = val_lib.load_scenes({"scenes": 1, "views": 3, "n_views": [2, 3], "render_size": 32,
                                  "style": "capture"})
    from rayinit.data.synthetic import synthesize

    assert np.array_equal(scenes[0]["images"][1], synthesize(0, 3, 32, style="capture").images[1])
    bad = [({"style": "room"}, "data.style"), ({"curriculum": {"max_arc_deg_start": 10}}, "exactly"),
           ({"curriculum": {"max_arc_deg_start": 0, "max_arc_deg_end": 90, "steps": 4}}, "in \\(0, 180\\]"),
           ({"curriculum": {"max_arc_deg_start": 10, "max_arc_deg_end": 90, "steps": 0}}, "positive int"),
           ({"source": "folder", "root": "x", "curriculum": {"max_arc_deg_start": 10, "max_arc_deg_end": 90,
                                                            "steps": 4}}, "needs data.source")]
    for data, match in bad:
        with pytest.raises(ValueError, match=match):
            train.load_config(tiny(data={**TINY["data"], **data}))
    with pytest.raises(ValueError, match="validation style"):
        train.load_config(tiny(val={**TINY["val"], "style": "room"}))


DDP_SCRIPT = """
import sys, torch
from rayinit import train
conf, out = sys.argv[1], sys.argv[2]
res = train.main(conf, out, max_steps=3, device="cpu", progress=False)
assert res["world_size"] == 2
torch.save(res["model"].state_dict(), f"{out}/rank{res['rank']}.pt")
"""


def test_two_process_ddp_gloo(tmp_path):
    conf_path = tmp_path / "tiny.json"
    conf_path.write_text(json.dumps(tiny(batch_size=1, val_every=3)))
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(script), str(conf_path), str(tmp_path / "run")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=180, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    a = torch.load(tmp_path / "run" / "rank0.pt")
    b = torch.load(tmp_path / "run" / "rank1.pt")
    for key in a:
        assert torch.equal(a[key], b[key]), key
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 3 and state["world_size"] == 2
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[-1].split(",")[-1] != ""  # rank 0 logged 3 steps, validated at 3
    from rayinit.models import build_model

    torch.manual_seed(0)  # the trainer's initialisation: the weights did move
    fresh = build_model(train.load_config(str(conf_path))["model"]).state_dict()
    key = "ray_predictor.x_embedder.proj.weight"
    assert not torch.equal(fresh[key], a[key])


def test_ddp_ranks_draw_disjoint_scenes():
    conf = train.load_config(tiny())
    r0, r1 = train.StepBatches(conf, 0, 2), train.StepBatches(conf, 1, 2)
    seen = [i for s in range(3) for b in (r0, r1) for i in b.indices(s)]
    assert len(seen) == len(set(seen))


def test_validation_keys_and_oracle(monkeypatch):
    """Ground-truth rays through the validation pipeline score 1.0 everywhere."""
    from rayinit.models import RayModel

    conf = val_lib.resolve_conf({"scenes": 2, "views": 4, "n_views": [2, 3, 4], "render_size": 64})
    model = RayModel({**TINY_MODEL, "image_size": 64, "grid": 4})
    current = {}
    real_draw = val_lib.draw_sample

    def remember(*args, **kwargs):
        current["sample"] = real_draw(*args, **kwargs)
        return current["sample"]

    monkeypatch.setattr(val_lib, "draw_sample", remember)
    monkeypatch.setattr(model, "sample", lambda *a, **k: current["sample"]["rays"][None])
    res = val_lib.evaluate(model, conf)
    keys = val_lib.metric_keys(conf)
    assert keys == ["rot@15_N2", "rot@15_N3", "rot@15_N4", "cc@0.1_N2", "cc@0.1_N3", "cc@0.1_N4",
                    "rot@15_mean", "cc@0.1_mean"]
    assert all(res[k] == pytest.approx(1.0) for k in keys), {k: res[k] for k in keys}
    assert res["samples"] == 6 and set(res["per_n"]) == {2, 3, 4}
    assert "| tiny | rot@15 |" in val_lib.format_table({"tiny": res}, conf)


def test_bad_config_and_missing_data_root(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="train config not found"):
        train.load_config(tmp_path / "nope.json")
    assert cli_main(["train", "--config", str(tmp_path / "nope.json")]) == 2
    assert "train config not found" in capsys.readouterr().err
    bad = tiny(data={"source": "co3d", "root": str(tmp_path / "no_co3d"), "n_views": [2, 3]})
    with pytest.raises(FileNotFoundError, match="data root not found"):
        train.main(bad, tmp_path / "run", max_steps=1, progress=False)
    with pytest.raises(ValueError, match="unknown train config entry"):
        train.load_config(tiny(learning_rate=1.0))
    with pytest.raises(ValueError, match="needs data.root"):
        train.load_config(tiny(data={"source": "folder", "n_views": 2}))
    with pytest.raises(ValueError, match="worker_start"):
        train.load_config(tiny(worker_start="thread"))
    with pytest.raises(FileNotFoundError, match="--resume"):
        train.main(tiny(), tmp_path / "fresh", resume=True, progress=False)
