"""Real-photo training: photometric augmentation, wide-baseline views, the real/synthetic mix, init_from."""

import copy
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train import TINY, TINY_MODEL

from rayinit import train
from rayinit.data.augment import PhotoAugConfig, augment_photo
from rayinit.data.scene_dataset import SceneFolderDataset, make_sample, optical_axes
from rayinit.data.splits import load_split

REPO = Path(__file__).resolve().parents[1]
TINY_MIX = {
    **copy.deepcopy(TINY), "name": "tiny_mix", "batch_size": 4, "steps": 2,
    "data": {"source": "mix", "n_views": [2, 3], "render_size": 32, "real_ratio": 0.5, "wide_prob": 0.5},
    "optim": {"lr": 1e-3, "warmup_steps": 1},
}
ALL_ON = PhotoAugConfig(jitter_prob=1.0, blur_prob=1.0, noise_prob=1.0)


def tiny_mix(**data) -> dict:
    conf = copy.deepcopy(TINY_MIX)
    conf["data"].update(data)
    return conf


def _image(seed: int = 0) -> np.ndarray:
    """A smooth colourful uint8 test image (not constant, so every augmentation shows)."""
    y, x = np.mgrid[0:32, 0:40].astype(np.float32)
    rgb = np.stack([x * 5, y * 6, 120 + 60 * np.sin((x + y + seed) / 4)], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def test_augment_is_deterministic_changes_pixels_and_stays_uint8():
    img = _image()
    a = augment_photo(img, np.random.default_rng(1), ALL_ON)
    b = augment_photo(img, np.random.default_rng(1), ALL_ON)
    c = augment_photo(img, np.random.default_rng(2), ALL_ON)
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a.astype(int) - img).mean() > 2
    off = PhotoAugConfig(jitter_prob=0.0, blur_prob=0.0, noise_prob=0.0)
    assert np.array_equal(augment_photo(img, np.random.default_rng(1), off), img)
    changed = [not np.array_equal(augment_photo(img, np.random.default_rng(s)), img) for s in range(10)]
    assert sum(changed) >= 7  # the defaults augment most crops
    with pytest.raises(ValueError, match="uint8"):
        augment_photo(img.astype(np.float32), np.random.default_rng(0))


def test_make_sample_photometric_keeps_boxes_and_default_behaviour(shared_data):
    from rayinit.data.crops import CropConfig
    from rayinit.data.scene_dataset import load_views
    from rayinit.io import read_scene

    scene = read_scene(shared_data / "train_real" / "user_stitch_toy")
    images, masks, cams = load_views(scene, [0, 5, 9])
    crop = CropConfig(size=32)

    def sample(photometric=None, seed=3):
        return make_sample(images, cams, "s", masks=masks, crop=crop, grid=2, rng=np.random.default_rng(seed),
                           photometric=photometric)

    plain, photo = sample(), sample(ALL_ON)
    assert torch.equal(plain["crop_boxes"], photo["crop_boxes"]) and torch.equal(plain["rays"], photo["rays"])
    assert not torch.equal(plain["images"], photo["images"])
    assert photo["images"].min() >= -1 and photo["images"].max() <= 1
    assert torch.equal(sample(ALL_ON)["images"], photo["images"])
    no_rng = make_sample(images, cams, "s", masks=masks, crop=crop, grid=2, photometric=ALL_ON)  # no augment
    default = make_sample(images, cams, "s", masks=masks, crop=crop, grid=2)
    assert torch.equal(no_rng["images"], default["images"])


def _mean_pair_angle(axes: np.ndarray, ids: list[int]) -> float:
    pairs = list(itertools.combinations(ids, 2))
    return float(np.mean([np.degrees(np.arccos(np.clip(axes[i] @ axes[j], -1, 1))) for i, j in pairs]))


def test_wide_sampling_spreads_optical_axes(shared_data):
    folder = shared_data / "train_real" / "user_stitch_toy"
    uniform = SceneFolderDataset(folder, n_views=(4, 4), repeats=20)
    wide = SceneFolderDataset(folder, n_views=(4, 4), repeats=20, wide_prob=1.0)
    axes = optical_axes(uniform.scenes[0].cameras.R)
    draws = {name: [ds.choose_views(i, 4, ds.rng(i)) for i in range(20)]
             for name, ds in (("uniform", uniform), ("wide", wide))}
    assert all(len(set(ids)) == 4 for ids in draws["wide"])
    assert len({tuple(sorted(ids)) for ids in draws["wide"]}) > 10  # randomised, not one fixed set
    mean = {k: np.mean([_mean_pair_angle(axes, ids) for ids in v]) for k, v in draws.items()}
    assert mean["wide"] > mean["uniform"] + 10, mean
    s = wide.sample(3, 2)
    assert len(s["view_ids"]) == 2 and s["scene"] == "user_stitch_toy"
    assert torch.equal(s["images"], wide.sample(3, 2)["images"])
    with pytest.raises(ValueError, match="cannot draw"):
        wide.sample(0, len(wide.scenes[0]) + 1)


def test_mix_ratio_zero_is_the_synthetic_batch(shared_data):
    conf = train.load_config(tiny_mix(real_ratio=0.0))
    synth = train.load_config({**tiny_mix(), "data": {**TINY_MIX["data"], "source": "synthetic"}})
    mix, ref = train.StepBatches(conf)[1], train.StepBatches(synth)[1]
    assert all(name.startswith("synth-") for name in mix["scene"])
    assert torch.equal(mix["images"], ref["images"]) and torch.equal(mix["rays"], ref["rays"])


def test_mix_all_real_uses_train_scenes_only(shared_data):
    split = load_split("train_real")
    held = {p.name for p in split.validation}
    batches = train.StepBatches(train.load_config(tiny_mix(real_ratio=1.0)))
    names = [name for step in range(12) for name in batches[step]["scene"]]
    assert not held & set(names)
    assert set(names[: len(split.train)]) == {p.name for p in split.train}  # one epoch visits every scene


def test_mix_batches_share_n_and_are_deterministic(shared_data):
    conf = train.load_config(tiny_mix())
    a, b = train.StepBatches(conf), train.StepBatches(conf)
    kinds = set()
    for step in range(4):
        x, y = a[step], b[step]
        assert bool(x["valid"].all())  # one N per step: no padding
        assert x["images"].shape[1] == a.step_views(step)
        assert x["scene"] == y["scene"]
        for key in ("images", "rays", "crop_boxes", "view_ids"):
            assert torch.equal(x[key], y[key]), key
        kinds |= {name.startswith("synth-") for name in x["scene"]}
    assert kinds == {True, False}


def test_mix_missing_root_and_bad_ratio(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene root not found"):
        train.StepBatches(train.load_config(tiny_mix(root=str(tmp_path / "nope"))))
    with pytest.raises(ValueError, match="real_ratio"):
        train.load_config(tiny_mix(real_ratio=1.5))


def _saved_model(path: Path, **transformer) -> Path:
    from rayinit.models import RayModel, save_model

    torch.manual_seed(5)
    config = {**TINY_MODEL, "transformer": {**TINY_MODEL["transformer"], **transformer}}
    return save_model(RayModel(config), path)[0]


def test_init_from_loads_weights_exactly_and_rejects_other_architectures(tmp_path):
    from safetensors.torch import load_file

    from rayinit.models import build_model

    weights = _saved_model(tmp_path / "init")
    conf = {**tiny_mix(), "data": {"source": "synthetic", "n_views": [2, 3], "render_size": 32},
            "init_from": str(weights.with_suffix(""))}
    model = train.main(conf, tmp_path / "run", max_steps=0, progress=False)["model"]
    saved = load_file(str(weights))
    assert all(torch.equal(v, saved[k]) for k, v in model.state_dict().items())
    other = _saved_model(tmp_path / "wide", hidden=48)
    with pytest.raises(ValueError, match=r"transformer\.hidden: 48 vs 32"):
        train.init_weights(build_model(train.load_config(conf)["model"]), str(other))


def test_two_step_mix_run_records_init_from(tmp_path, shared_data):
    from rayinit.models import load_model

    weights = _saved_model(tmp_path / "init")
    conf = {**tiny_mix(), "init_from": str(weights)}
    res = train.main(conf, tmp_path / "run", progress=False)
    assert res["step"] == 2 and np.isfinite(res["loss"])
    info = load_model(tmp_path / "run" / "latest").training_info
    assert info["init_from"] == str(weights) and info["data"]["source"] == "mix"


def test_mixed_cpu_config_validates():
    conf = train.load_config("mixed_cpu")
    assert conf["data"]["source"] == "mix" and conf["data"]["real_ratio"] == 0.5
    assert conf["data"]["wide_prob"] == 0.5 and conf["val_every"] == 0 and conf["mode"] == "diffusion"
    assert (REPO / f"{conf['init_from']}.safetensors").is_file()
