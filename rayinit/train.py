"""``rayinit train --config configs/train/X.json``: train a ray model (diffusion, regression or R+T).

One process on CPU or one GPU, or several GPUs / nodes with ``torchrun`` (DistributedDataParallel; gloo
on CPU, nccl on GPU; rank 0 alone writes). The mode (diffusion / regression / rt) is the model config's
``mode`` (``configs/model/*.json``); a train config may override it with a top-level ``"mode"``.

Data are a pure function of (seed, step, rank): step s of rank r uses the samples at global positions
(s * world + r) * B + j, so resuming needs only the step number and batches never repeat across ranks.
On-the-fly synthetic scenes draw one N per step (the same on every rank: equal work, no padding);
finite datasets (scene folders, CO3D) walk a seeded permutation per epoch (a stateless
DistributedSampler) and pad mixed N. Source "mix" makes each sample real (a train scene of the split
``data.real_split``, with photometric and wide-baseline view augmentation) with probability
``data.real_ratio``, else synthetic, all with the step's N. Source "fixed" draws random ordered view
subsets of a fixed set of ``data.scenes`` synthetic scenes (the learnability check: validate on the same
seeds). ``data.style`` is the synthetic scene style;
``data.curriculum`` keeps synthetic views close together early on (easier first). The diffusion noise
generator is re-seeded per (seed, step, rank), so ``--resume`` continues exactly: model, optimizer,
scheduler, scaler, step and RNG states are saved. ``init_from`` starts a fresh run from saved weights
(fine-tuning; fresh optimizer).

Outputs in ``--out`` (default ``runs/<config name>``): ``checkpoint.pt`` (atomic, every
``checkpoint_every`` steps and at the end), ``latest.safetensors`` + ``latest.json`` (``save_model``),
``metrics.csv`` (step, loss, lr, sec_per_step, val_*), ``config.json`` (the resolved train config).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import random
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rayinit import validation as val_lib
from rayinit.config_files import read_json_config
from rayinit.data import STYLES

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "configs" / "train"

DEFAULT_CONF: dict = {
    "name": None,  # default: the config file's stem
    "model": "cpu",  # a configs/model name, a JSON path (relative to the repo or the config) or a dict
    "mode": None,  # optional override of the model config's mode
    "data": {
        "source": "synthetic",  # "synthetic" (rendered on the fly) | "fixed" | "folder" | "co3d" | "mix"
        "root": None,  # folder(s) of scenes ("folder"), the CO3D root ("co3d"), or the split's root ("mix")
        "n_views": [2, 8],
        "seed": 0,
        "augment": True,
        "render_size": 224,  # synthetic
        "rig": None,  # synthetic
        "photo_dir": None,  # synthetic
        "style": "floating",  # synthetic, mix, fixed: the scene style, "floating" | "capture"
        # synthetic, mix: null, or {"max_arc_deg_start", "max_arc_deg_end", "steps"}: each scene's views at
        # most that angle from its first view, widening linearly from start to end over the first steps
        "curriculum": None,
        "categories": "seen",  # co3d
        "split": "train",  # co3d
        "subset": "fewview_dev",  # co3d
        "repeats": 1,  # folder, co3d
        "real_split": "train_real",  # mix: the split (configs/splits) whose train scenes are the real ones
        "real_ratio": 0.5,  # mix: probability that a sample is real (else synthetic)
        "wide_prob": 0.5,  # mix: probability that a real sample's views are wide-baseline ones
        "scenes": 16,  # fixed: the synthetic scenes of seeds seed .. seed + scenes - 1, as rayinit.validation
        "views": 8,  # fixed: views rendered per scene; each sample is a random ordered subset of them
    },
    "batch_size": 4,  # scenes per step per process
    "steps": 1000,  # length of the lr schedule (and default stopping step)
    "optim": {"lr": 3e-4, "weight_decay": 0.05, "betas": [0.9, 0.999], "warmup_steps": 100,
              "min_lr_ratio": 0.1, "clip_grad": 1.0},
    "amp": "bf16",  # on CUDA only: "bf16" | "fp16" (with GradScaler) | "none"
    "seed": 0,
    "threads": None,  # torch CPU threads (None: leave as is)
    "num_workers": 1,  # DataLoader workers rendering / loading batches ahead
    "worker_start": None,  # how workers start: "fork" | "spawn" | "forkserver" (None: the platform's default)
    "log_every": 10,
    "checkpoint_every": 200,
    "val_every": 1000,  # 0: never (except with --val-at-end)
    "val": copy.deepcopy(val_lib.DEFAULT_CONF),
    "dinov2_weights": None,  # for DINOv2 backbones (else $RAYINIT_DINOV2_WEIGHTS)
    "init_from": None,  # fresh runs: start from these weights (a model path or name load_model accepts)
    "find_unused_parameters": False,
    "_comment": "",  # free text, ignored
}
_SOURCES = ("synthetic", "fixed", "folder", "co3d", "mix")


# ----------------------------------------------------------------------------------------------
# config


def _merge(base: dict, new: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in new.items():
        if key not in out:
            raise ValueError(f"unknown train config entry {where}{key!r} (known: {sorted(out)})")
        if isinstance(out[key], dict) and key != "model":
            if not isinstance(value, dict):
                raise ValueError(f"train config {where}{key!r} must be an object")
            out[key] = _merge(out[key], value, f"{where}{key}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config(config: str | os.PathLike | dict) -> dict:
    """A train config (JSON path, name under configs/train, or dict) -> complete, validated config with
    ``model`` resolved to a full model config (``rayinit.models.resolve_config``)."""
    from rayinit.models import resolve_config

    base_dir = REPO
    if not isinstance(config, dict):
        path, raw = read_json_config(config, CONFIG_DIR, "train config")
        raw.setdefault("name", path.stem)
        base_dir = path.resolve().parent
    else:
        raw = config
    conf = _merge(DEFAULT_CONF, raw, "")
    conf["name"] = conf["name"] or "train"
    model = conf["model"]
    if isinstance(model, str) and model.endswith(".json"):
        cand = [Path(model), base_dir / model, REPO / model]
        model = next((p for p in cand if p.is_file()), cand[0])
    model_conf = resolve_config(model)
    if conf["mode"] is not None:
        model_conf = resolve_config({**model_conf, "mode": conf["mode"]})
    conf["model"] = model_conf
    conf["mode"] = model_conf["mode"]
    data = conf["data"]
    if data["source"] not in _SOURCES:
        raise ValueError(f"data.source must be one of {_SOURCES}, got {data['source']!r}")
    if data["source"] in ("folder", "co3d") and not data["root"]:
        raise ValueError(f"data.source {data['source']!r} needs data.root")
    nv = data["n_views"]
    lo, hi = (nv, nv) if isinstance(nv, int) else nv
    if not 1 <= lo <= hi <= model_conf["transformer"]["max_images"]:
        top = model_conf["transformer"]["max_images"]
        raise ValueError(f"data.n_views {nv} must lie in 1..max_images={top}")
    if data["source"] == "fixed" and not 1 <= hi <= data["views"]:
        raise ValueError(f"data.n_views {nv} must lie in 1..data.views={data['views']} (source 'fixed')")
    if data["style"] not in STYLES:
        raise ValueError(f"data.style must be one of {STYLES}, got {data['style']!r}")
    _check_curriculum(data)
    for key in ("real_ratio", "wide_prob"):
        if isinstance(data[key], bool) or not isinstance(data[key], int | float) or not 0 <= data[key] <= 1:
            raise ValueError(f"data.{key} must be a number in [0, 1], got {data[key]!r}")
    if conf["init_from"] is not None and not isinstance(conf["init_from"], str):
        raise ValueError(f"init_from must be a model path or name (or null), got {conf['init_from']!r}")
    for key in ("batch_size", "steps", "log_every", "checkpoint_every"):
        if not isinstance(conf[key], int) or conf[key] < 1:
            raise ValueError(f"train config {key} must be a positive int, got {conf[key]!r}")
    if conf["worker_start"] not in (None, "fork", "spawn", "forkserver"):
        raise ValueError("worker_start must be null, 'fork', 'spawn' or 'forkserver', "
                         f"got {conf['worker_start']!r}")
    if conf["amp"] not in ("bf16", "fp16", "none"):
        raise ValueError(f"amp must be 'bf16', 'fp16' or 'none', got {conf['amp']!r}")
    conf["val"] = val_lib.resolve_conf(conf["val"])
    return conf


def _check_curriculum(data: dict) -> None:
    cur, keys = data["curriculum"], ["max_arc_deg_end", "max_arc_deg_start", "steps"]
    if cur is None:
        return
    if not isinstance(cur, dict) or sorted(cur) != keys:
        raise ValueError(f"data.curriculum must be null or an object with exactly {keys}, got {cur!r}")
    if data["source"] not in ("synthetic", "mix"):
        raise ValueError(f"data.curriculum needs data.source 'synthetic' or 'mix', got {data['source']!r}")
    for key in keys[:2]:
        value = cur[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value <= 180:
            raise ValueError(f"data.curriculum.{key} must be a number in (0, 180], got {value!r}")
    if isinstance(cur["steps"], bool) or not isinstance(cur["steps"], int) or cur["steps"] < 1:
        raise ValueError(f"data.curriculum.steps must be a positive int, got {cur['steps']!r}")


# ----------------------------------------------------------------------------------------------
# data


class StepBatches(torch.utils.data.Dataset):
    """Item ``step`` = this rank's collated batch of that step (see the module docstring).

    Source "mix": every sample of a step has the step's N; the sample at global position p is real with
    probability ``data.real_ratio`` (drawn from (seed, p)), else the synthetic sample p. Real samples
    walk a seeded permutation of the split's train scenes per epoch, with fresh views every epoch.
    """

    def __init__(self, conf: dict, rank: int = 0, world: int = 1) -> None:
        from rayinit.data.crops import CropConfig

        self.conf, self.data, self.rank, self.world = conf, conf["data"], rank, world
        self.batch_size = conf["batch_size"]
        self.crop = CropConfig(size=conf["model"]["image_size"])
        self.grid = conf["model"]["grid"]
        nv = self.data["n_views"]
        self.n_views = (nv, nv) if isinstance(nv, int) else tuple(nv)
        source = self.data["source"]
        self.finite = None if source in ("synthetic", "mix", "fixed") else self._finite_dataset()
        self.fixed: list[dict] | None = None  # source "fixed": the scenes, rendered on first use
        self.real = self._real_dataset() if source == "mix" else None
        self._synthetic: dict[int, torch.utils.data.Dataset] = {}

    def _finite_dataset(self) -> torch.utils.data.Dataset:
        d = self.data
        roots = d["root"] if isinstance(d["root"], list) else [d["root"]]
        for root in roots:
            if not Path(root).exists():
                raise FileNotFoundError(f"data root not found: {root} (data.root of the train config)")
        common = dict(n_views=self.n_views, repeats=d["repeats"], seed=d["seed"], augment=d["augment"],
                      crop=self.crop, grid=self.grid)
        if d["source"] == "co3d":
            from rayinit.data.co3d import CO3DDataset

            return CO3DDataset(roots[0], d["categories"], d["split"], d["subset"], **common)
        from rayinit.data.scene_dataset import SceneFolderDataset

        return SceneFolderDataset(roots, **common)

    def _real_dataset(self) -> torch.utils.data.Dataset:
        """The split's train scenes (validation scenes never), each able to give the largest N; index
        e * S + k is scene k's draw of epoch e (``repeats`` makes room for 2**40 epochs)."""
        from rayinit.data.augment import PhotoAugConfig
        from rayinit.data.scene_dataset import SceneFolderDataset
        from rayinit.data.splits import load_split

        d = self.data
        try:
            split = load_split(d["real_split"], d["root"])
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{err} (data.real_split / data.root of the train config)") from err
        if not split.train:
            raise ValueError(f"split {split.name}: no training scene under {split.root}")
        n_max = self.n_views[1]
        photometric = PhotoAugConfig() if d["augment"] else None
        return SceneFolderDataset(split.train, n_views=(n_max, n_max), repeats=2**40, seed=d["seed"],
                                  augment=d["augment"], crop=self.crop, grid=self.grid,
                                  wide_prob=d["wide_prob"], photometric=photometric)

    def __len__(self) -> int:
        return 2**62

    def _synthetic_for(self, n: int) -> torch.utils.data.Dataset:
        from rayinit.data.synthetic_dataset import SyntheticDataset

        if n not in self._synthetic:
            d = self.data
            self._synthetic[n] = SyntheticDataset(2**62, n, d["seed"], d["augment"], self.crop, self.grid,
                                                  d["render_size"], d["rig"], d["photo_dir"], d["style"])
        return self._synthetic[n]

    def max_arc(self, step: int) -> float | None:
        """``data.curriculum``: the largest angle (deg) from a synthetic sample's first view to its others
        at ``step``; None without a curriculum."""
        cur = self.data["curriculum"]
        if cur is None:
            return None
        start, end = cur["max_arc_deg_start"], cur["max_arc_deg_end"]
        return start + (end - start) * min(step / cur["steps"], 1.0)

    def indices(self, step: int) -> list[int]:
        base = (step * self.world + self.rank) * self.batch_size
        return list(range(base, base + self.batch_size))

    def step_views(self, step: int) -> int:
        """N of every sample of ``step`` (on-the-fly sources: synthetic, mix)."""
        rng = np.random.default_rng([self.data["seed"], step, 7])
        return int(rng.integers(self.n_views[0], self.n_views[1] + 1))

    def is_real(self, position: int) -> bool:
        """Source "mix": whether the sample at global ``position`` is a real one."""
        draw = np.random.default_rng([self.data["seed"], position, 13]).random()
        return bool(draw < self.data["real_ratio"])

    def _real_sample(self, position: int, n: int) -> dict:
        S = len(self.real.scenes)
        epoch = position // S
        scene = int(np.random.default_rng([self.data["seed"], epoch, 17]).permutation(S)[position % S])
        return self.real.sample(epoch * S + scene, n)

    def _mixed_sample(self, position: int, n: int, max_arc: float | None) -> dict:
        if self.is_real(position):
            return self._real_sample(position, n)
        sample = self._synthetic_for(n).sample(position, max_arc)
        sample.pop("scene_seed")  # real samples have none: keep the keys equal for collation
        return sample

    def _fixed_sample(self, position: int, n: int) -> dict:
        """Source "fixed": a random scene of the fixed set and a random ordered subset of n of its views
        (the learnability check: the validation block with the same seed, scenes and views scores the
        very scenes trained on)."""
        from rayinit.data.scene_dataset import make_sample

        d = self.data
        if self.fixed is None:
            self.fixed = val_lib.load_scenes({"scenes": d["scenes"], "seed": d["seed"], "views": d["views"],
                                              "render_size": d["render_size"], "n_views": [2],
                                              "style": d["style"]})
        rng = np.random.default_rng([d["seed"], position, 19])
        scene = self.fixed[int(rng.integers(len(self.fixed)))]
        ids = rng.permutation(len(scene["images"]))[:n].tolist()
        return make_sample([scene["images"][i] for i in ids], scene["cameras"].subset(ids), scene["name"],
                           bboxes=[scene["boxes"][i] for i in ids], crop=self.crop,
                           grid=self.grid, rng=rng if d["augment"] else None, view_ids=ids)

    def __getitem__(self, step: int) -> dict:
        from rayinit.data.collate import pad_collate

        if self.data["source"] == "fixed":
            n = self.step_views(step)
            return pad_collate([self._fixed_sample(p, n) for p in self.indices(step)])

        if self.real is not None:
            n = self.step_views(step)
            return pad_collate([self._mixed_sample(p, n, self.max_arc(step)) for p in self.indices(step)])
        if self.finite is None:
            ds = self._synthetic_for(self.step_views(step))
            return pad_collate([ds.sample(i, self.max_arc(step)) for i in self.indices(step)])
        L = len(self.finite)
        samples = []
        for p in self.indices(step):
            perm = np.random.default_rng([self.data["seed"], p // L, 11]).permutation(L)
            samples.append(self.finite[int(perm[p % L])])
        return pad_collate(samples)


# ----------------------------------------------------------------------------------------------
# distributed


def dist_setup(device: str) -> tuple[int, int, int]:
    """Init the process group from torchrun's env vars (if WORLD_SIZE > 1): (rank, world, local_rank)."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), dist.get_world_size(), local


def _all_mean(x: float, world: int, device: torch.device) -> float:
    if world == 1:
        return x
    import torch.distributed as dist

    t = torch.tensor([x], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t) / world


def _any(flag: bool, world: int, device: torch.device) -> bool:
    if world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([float(flag)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# ----------------------------------------------------------------------------------------------
# optimisation, checkpoints, logs


def lr_factor(step: int, conf: dict) -> float:
    """Linear warmup to 1, then cosine to ``min_lr_ratio`` at ``steps``."""
    o = conf["optim"]
    warm, total, floor = o["warmup_steps"], conf["steps"], o["min_lr_ratio"]
    if step < warm:
        return (step + 1) / warm
    p = min(1.0, (step - warm) / max(1, total - warm))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p))


def step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    """The diffusion noise / timestep generator of one (step, rank)."""
    s = np.random.SeedSequence([seed, step, rank, 3]).generate_state(2, np.uint32)
    return torch.Generator().manual_seed(int(s[0]) << 32 | int(s[1]))


def rng_states() -> dict:
    states = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002
              "python": random.getstate()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])  # noqa: NPY002
    random.setstate(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary sibling, fsync, then rename over ``path`` (atomic)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def export_model(model: torch.nn.Module, stem: str | os.PathLike, training: dict,
                 dtype: torch.dtype = torch.float32) -> tuple[Path, Path]:
    """``save_model`` to ``stem`` atomically (both files written beside, then renamed); ``dtype`` float16
    halves the file (the schedule buffers stay float32; loading casts back to float32)."""
    from rayinit.models import save_model

    stem = Path(stem)
    if dtype != torch.float32:
        model = copy.deepcopy(model).to(dtype)
        model.noise_scheduler.float()
        training = {**training, "export_dtype": str(dtype).removeprefix("torch.")}
    tmp = stem.with_name(f".{stem.name}.tmp")
    weights, meta = save_model(model, tmp, training)
    final = stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")
    os.replace(weights, final[0])
    os.replace(meta, final[1])
    os.chmod(final[0], 0o644)  # safetensors creates its file owner-only
    return final


class MetricsLog:
    """``metrics.csv``: one row per log step; validation columns filled where validation ran."""

    def __init__(self, path: Path, val_keys: list[str], resume_step: int | None) -> None:
        self.path = path
        self.fields = ["step", "loss", "lr", "sec_per_step"] + [f"val_{k}" for k in val_keys]
        rows = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in self.fields} for r in rows)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow({k: _fmt(row.get(k, "")) for k in self.fields})


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def _to_device(batch: dict, device: torch.device) -> dict:
    nb = device.type == "cuda"
    return {k: v.to(device, non_blocking=nb) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


# ----------------------------------------------------------------------------------------------
# fine-tuning


def _model_source(name: str) -> str | Path:
    """``init_from`` -> what ``load_model`` takes: a bare name as is (a shipped model), a path as given
    if absolute or found from the working directory, else from the repository root."""
    p = Path(name)
    if len(p.parts) == 1 and not p.suffix:
        return name
    local = p.exists() or p.with_name(p.name + ".safetensors").exists()
    return p if p.is_absolute() or local else REPO / p


def _flatten(conf: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in conf.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_diff(a: dict, b: dict) -> list[str]:
    """Model config entries (dotted) where ``a`` and ``b`` differ, as 'key: a vs b' (names and training
    records left out)."""
    fa, fb = _flatten(a), _flatten(b)
    keys = sorted(k for k in set(fa) | set(fb) if k.split(".")[0] not in ("name", "training"))
    return [f"{k}: {fa.get(k)!r} vs {fb.get(k)!r}" for k in keys if fa.get(k) != fb.get(k)]


def init_weights(model: torch.nn.Module, source: str) -> None:
    """Load the weights of model ``source`` (a path or name ``load_model`` accepts) into ``model``, strictly;
    ValueError with the mismatched keys and the differing config entries if they do not fit."""
    from rayinit.models import load_model
    from rayinit.models.raymodel import load_state_dict_strict

    init = load_model(_model_source(source))
    try:
        load_state_dict_strict(model, init.state_dict(), f"init_from {source!r}")
    except ValueError as err:
        diff = "; ".join(config_diff(init.config, model.config)) or "none"
        raise ValueError(f"{err}. Model config entries that differ (init_from vs this run): {diff}") from err


# ----------------------------------------------------------------------------------------------
# main


@dataclass
class _Session:
    """One training session's state: what ``_set_up`` builds and ``main``'s loop reads and advances."""

    conf: dict
    out: Path
    rank: int
    world: int
    local: int
    dev: torch.device
    owns_group: bool  # this session initialised the process group (and so destroys it)
    end: int  # the step this session stops at
    batches: StepBatches
    model: torch.nn.Module
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    use_amp: bool
    amp_dtype: torch.dtype
    net: torch.nn.Module | None = None  # the model, or its DistributedDataParallel wrapper
    step: int = 0
    totals: dict = field(default_factory=lambda: {"wall_s": 0.0, "cpu_s": 0.0})
    val_keys: list[str] = field(default_factory=list)
    log: MetricsLog | None = None  # rank 0 only
    val_scenes: list | None = None  # loaded at the first validation

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def checkpoint(self) -> None:
        """Rank 0: ``checkpoint.pt`` (atomic) and the ``latest`` weights."""
        if self.rank != 0:
            return
        state = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "scheduler": self.sched.state_dict(), "scaler": self.scaler.state_dict(), "step": self.step,
                 "totals": self.totals, "rng": rng_states(), "config": self.conf, "world_size": self.world}
        save_checkpoint(self.ckpt_path, state)
        info = _training_info(self.conf, self.step, self.totals, self.world)
        export_model(self.model, self.out / "latest", info)

    def validate(self) -> dict:
        """The validation metrics of the model now (the scenes loaded once)."""
        if self.val_scenes is None:
            self.val_scenes = val_lib.load_scenes(self.conf["val"])
        self.model.eval()
        res = val_lib.evaluate(self.model, self.conf["val"], scenes=self.val_scenes, device=self.dev)
        self.model.train()
        return res


def _check_checkpoint(ckpt_path: Path, resume: bool) -> None:
    """``--resume`` needs a checkpoint; a fresh run must not overwrite one."""
    if resume and not ckpt_path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
    if not resume and ckpt_path.is_file():
        raise FileExistsError(f"{ckpt_path} exists: pass --resume to continue it, or choose another --out")


def _optimiser(model: torch.nn.Module, conf: dict, dev: torch.device) -> dict:
    """The ``_Session`` fields of the optimisation: params, opt (AdamW), sched, scaler, use_amp, amp_dtype."""
    params = [p for p in model.parameters() if p.requires_grad]
    o = conf["optim"]
    opt = torch.optim.AdamW(params, lr=o["lr"], betas=tuple(o["betas"]), weight_decay=o["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, conf))
    use_amp = dev.type == "cuda" and conf["amp"] != "none"
    amp_dtype = torch.float16 if conf["amp"] == "fp16" else torch.bfloat16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and conf["amp"] == "fp16")
    return {"params": params, "opt": opt, "sched": sched, "scaler": scaler, "use_amp": use_amp,
            "amp_dtype": amp_dtype}


def _load_checkpoint(s: _Session) -> None:
    """``--resume``: model, optimiser, scheduler, scaler, step, totals and RNG states from the checkpoint."""
    state = torch.load(s.ckpt_path, map_location="cpu", weights_only=False)
    s.model.load_state_dict(state["model"])
    s.opt.load_state_dict(state["optimizer"])
    s.sched.load_state_dict(state["scheduler"])
    s.scaler.load_state_dict(state["scaler"])
    s.step, s.totals = state["step"], state["totals"]
    set_rng_states(state["rng"])
    if state.get("world_size", 1) != s.world and s.rank == 0:
        print(f"note: checkpoint written with {state['world_size']} processes, resuming with {s.world}: "
              "data continue from the same step but the per-rank split differs", file=sys.stderr)


def _open_outputs(s: _Session, resume: bool) -> None:
    """Rank 0: the output folder, config.json and metrics.csv (kept up to the resumed step); the banner."""
    from rayinit.models import count_parameters

    s.out.mkdir(parents=True, exist_ok=True)
    (s.out / "config.json").write_text(json.dumps(s.conf, indent=2) + "\n")
    s.log = MetricsLog(s.out / "metrics.csv", s.val_keys, s.step if resume else None)
    n_par = count_parameters(s.model)["total"]
    conf = s.conf
    print(f"rayinit train {conf['name']}: mode {conf['mode']}, {n_par / 1e6:.2f} M parameters, "
          f"{s.world} process(es) on {s.dev}, batch {conf['batch_size']} x {s.world}, steps {s.step} -> "
          f"{s.end}, out {s.out}", file=sys.stderr)


def _set_up(conf: dict, out: str | os.PathLike | None, resume: bool, max_steps: int | None,
            device: str | None) -> _Session:
    """Device and process group, the output checks, data, seeded model, optimiser, the checkpoint's state
    (``resume``), the DDP wrapper (several processes); rank 0 also opens the outputs."""
    from rayinit.models import build_model

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available")
    import torch.distributed as dist

    owns_group = not (dist.is_available() and dist.is_initialized())
    rank, world, local = dist_setup(device)
    dev = torch.device(f"cuda:{local}" if device == "cuda" else device)
    if conf["threads"]:
        torch.set_num_threads(int(conf["threads"]))
    out = Path(out or REPO / "runs" / conf["name"])
    _check_checkpoint(out / "checkpoint.pt", resume)
    end = conf["steps"] if max_steps is None else max_steps
    batches = StepBatches(conf, rank, world)  # checks data roots early

    torch.manual_seed(conf["seed"])
    np.random.seed(conf["seed"])  # noqa: NPY002 - the legacy global generator, for third-party code
    random.seed(conf["seed"])
    model = build_model(conf["model"], conf["dinov2_weights"])
    if conf["init_from"] and not resume:
        init_weights(model, conf["init_from"])
    model = model.to(dev)
    s = _Session(conf=conf, out=out, rank=rank, world=world, local=local, dev=dev, owns_group=owns_group,
                 end=end, batches=batches, model=model, **_optimiser(model, conf, dev))
    if resume:
        _load_checkpoint(s)
    s.net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        s.net = DDP(model, device_ids=[local] if dev.type == "cuda" else None,
                    find_unused_parameters=conf["find_unused_parameters"])
    s.val_keys = val_lib.metric_keys(conf["val"])
    if rank == 0:
        _open_outputs(s, resume)
    return s


def _loader(s: _Session) -> torch.utils.data.DataLoader:
    """The batches of steps ``s.step`` .. ``s.end - 1``, made ahead by ``num_workers`` workers."""
    workers = s.conf["num_workers"]
    return torch.utils.data.DataLoader(
        s.batches, batch_size=None, sampler=range(s.step, s.end), num_workers=workers,
        pin_memory=s.dev.type == "cuda", prefetch_factor=2 if workers else None,
        worker_init_fn=_worker_init if workers else None,
        multiprocessing_context=s.conf["worker_start"] if workers else None)


def _progress_bar(s: _Session, progress: bool):
    """The tqdm bar of steps (rank 0 with ``progress`` only; rarer updates when stderr is no terminal)."""
    from tqdm import tqdm

    return tqdm(total=s.end, initial=s.step, desc=f"train {s.conf['name']}", unit="step",
                disable=s.rank != 0 or not progress, file=sys.stderr,
                mininterval=1.0 if sys.stderr.isatty() else 30.0, dynamic_ncols=True)


def _train_step(s: _Session, data: dict) -> tuple[torch.Tensor, float]:
    """One optimiser step on the batch ``data`` of step ``s.step``: (its loss, the lr it used)."""
    batch = _to_device(data, s.dev)
    ctx = torch.autocast("cuda", dtype=s.amp_dtype) if s.use_amp else nullcontext()
    with ctx:
        loss = s.net(batch, generator=step_generator(s.conf["seed"], s.step, s.rank))["loss"]
    s.opt.zero_grad(set_to_none=True)
    s.scaler.scale(loss).backward()
    clip = s.conf["optim"]["clip_grad"]
    if clip:
        s.scaler.unscale_(s.opt)
        torch.nn.utils.clip_grad_norm_(s.params, clip)
    s.scaler.step(s.opt)
    s.scaler.update()
    lr = s.opt.param_groups[0]["lr"]
    s.sched.step()
    return loss, lr


def _finish(s: _Session, export: str | os.PathLike | None, export_dtype: str) -> None:
    """After the loop: a checkpoint if none exists yet, the ``export`` (rank 0), the process group closed."""
    if s.step > 0 and not s.ckpt_path.is_file() and s.rank == 0:
        s.checkpoint()
    if export is not None and s.rank == 0:
        dtype = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[export_dtype]
        paths = export_model(s.model, export, _training_info(s.conf, s.step, s.totals, s.world), dtype)
        print(f"exported {paths[0]} ({paths[0].stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    if s.world > 1:
        import torch.distributed as dist

        dist.barrier()
        if s.owns_group:
            dist.destroy_process_group()


def main(conf: dict | str | os.PathLike, out: str | os.PathLike | None = None, resume: bool = False,
         max_steps: int | None = None, device: str | None = None, max_minutes: float | None = None,
         export: str | os.PathLike | None = None, export_dtype: str = "float32",
         val_at_end: bool = False, progress: bool = True, steps: int | None = None) -> dict:
    """Train; returns {"step", "loss", "out", "val" (last validation or None), "wall_s", "cpu_s", "model"}.

    Stops at ``max_steps`` (default: the schedule length) or once ``max_minutes`` of this session
    have passed (then checkpoints). ``steps`` overrides the config's schedule length (e.g. to re-plan
    the cosine on resume). ``export``: also write the final weights there (``export_dtype``).
    """
    conf = load_config(conf)
    if steps is not None:
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        conf["steps"] = steps
    s = _set_up(conf, out, resume, max_steps, device)
    loader = _loader(s)
    t_session = time.perf_counter()
    bar = _progress_bar(s, progress)
    losses, times, last_val, loss_avg = [], [], None, float("nan")
    s.model.train()
    t_prev, c_prev = time.perf_counter(), time.process_time()
    stopped_early = False
    for data in loader:
        loss, lr = _train_step(s, data)
        s.step += 1
        now, cnow = time.perf_counter(), time.process_time()
        times.append(now - t_prev)
        s.totals["wall_s"] += now - t_prev
        s.totals["cpu_s"] += cnow - c_prev
        t_prev, c_prev = now, cnow
        losses.append(float(loss.detach()))
        if not math.isfinite(losses[-1]):
            raise FloatingPointError(f"loss is {losses[-1]} at step {s.step}")
        bar.update(1)
        timeout = max_minutes is not None and (now - t_session) / 60 >= max_minutes
        stop = _any(timeout, s.world, s.dev) and s.step < s.end
        last = s.step == s.end or stop
        row = None
        if s.step % conf["log_every"] == 0 or last:
            loss_avg = _all_mean(float(np.mean(losses)), s.world, s.dev)
            row = {"step": s.step, "loss": loss_avg, "lr": lr, "sec_per_step": float(np.mean(times))}
            bar.set_postfix(loss=f"{loss_avg:.4f}", lr=f"{lr:.2e}", s_step=f"{np.mean(times):.2f}")
            losses, times = [], []
        periodic = bool(conf["val_every"]) and s.step % conf["val_every"] == 0
        if (periodic or (val_at_end and last)) and s.rank == 0:
            t_val = time.perf_counter()
            last_val = s.validate()
            row = row or {"step": s.step}
            row.update({f"val_{k}": last_val[k] for k in s.val_keys})
            summary = ", ".join(f"{k} {last_val[k]:.3f}" for k in s.val_keys if k.endswith("mean"))
            bar.write(f"step {s.step}: validation {summary} ({time.perf_counter() - t_val:.0f} s)")
            t_prev += time.perf_counter() - t_val  # validation time is not step time
        if row is not None and s.rank == 0:
            s.log.write(row)
        if s.step % conf["checkpoint_every"] == 0 or last:
            s.checkpoint()
        if stop:
            stopped_early = True
            bar.write(f"stopping at step {s.step}: --max-minutes {max_minutes} reached")
            break
    bar.close()
    _finish(s, export, export_dtype)
    return {"step": s.step, "loss": loss_avg, "out": s.out, "val": last_val, "stopped_early": stopped_early,
            **s.totals, "model": s.model, "rank": s.rank, "world_size": s.world}


def _training_info(conf: dict, step: int, totals: dict, world: int) -> dict:
    return {"train_config": conf["name"], "step": step, "batch_size": conf["batch_size"], "world_size": world,
            "data": conf["data"], "init_from": conf["init_from"], "wall_s": round(totals["wall_s"], 1),
            "cpu_s": round(totals["cpu_s"], 1)}


def _worker_init(worker_id: int) -> None:
    from rayinit.data.collate import worker_init

    worker_init(worker_id)


# ----------------------------------------------------------------------------------------------
# CLI


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command."""
    parser = subparsers.add_parser(
        "train", help="train a ray model (diffusion / regression / R+T) on synthetic scenes, folders or CO3D",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="train config JSON (or a name in configs/train)")
    parser.add_argument("--out", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--max-steps", type=int, default=None, metavar="N",
                        help="stop at global step N (default: the config's steps; the lr schedule "
                        "always spans the config's steps)")
    parser.add_argument("--steps", type=int, default=None, metavar="S",
                        help="override the config's schedule length (warmup + cosine over S steps)")
    parser.add_argument("--max-minutes", type=float, default=None, metavar="M",
                        help="stop cleanly (checkpoint) after M minutes of this session")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda if available)")
    parser.add_argument("--export", default=None, metavar="STEM",
                        help="also write the final weights to STEM.safetensors + STEM.json")
    parser.add_argument("--export-dtype", default="float32", choices=("float32", "float16", "bfloat16"))
    parser.add_argument("--val-at-end", action="store_true", help="validate once more at the last step")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    res = main(args.config, args.out, args.resume, args.max_steps, args.device, args.max_minutes, args.export,
               args.export_dtype, args.val_at_end, not args.no_progress, args.steps)
    if int(os.environ.get("RANK", "0")) == 0:
        ckpt = res["out"] / "checkpoint.pt"
        print(f"trained to step {res['step']} (loss {res['loss']:.4f}); checkpoint {ckpt}")
    return 0
