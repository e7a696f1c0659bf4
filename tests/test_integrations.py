"""The nerfstudio plugin's own logic, without nerfstudio (rayinit.integrations.cached_run): cache key, option
mapping, resolving a folder (run once, then the cache; an output folder as it is), which images are kept,
masks. The plugin with the real nerfstudio: scripts/check_nerfstudio.sh (slow, separate venv)."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import inspect
import json
import os
import shutil
import subprocess
import tomllib
from dataclasses import asdict, fields, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image, ImageOps
from scipy.spatial.transform import Rotation

from rayinit import run
from rayinit.conventions import intrinsics_matrix
from rayinit.integrations import cached_run
from rayinit.integrations.cached_run import RunOptions
from rayinit.io import write_transforms
from rayinit.scene import Cameras, Scene

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "rayinit" / "integrations" / "nerfstudio.py"
FOX4 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg"]
# a value other than the default for every option
OTHER = {"mode": "rays", "sfm": "global", "refine": False, "bboxes": Path("boxes.json"),
         "masks": Path("masks"), "model": "other", "method": "regression", "samples": 3, "guidance": "off",
         "steps": 0, "device": "cuda", "seed": 7, "fast": True, "features": "xfeat-mnn"}


def photo_folder(root: Path, n: int = 3, seed: int = 0) -> Path:
    root.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)).save(root / f"img{i}.png")
    return root


def fake_output(out: Path, sources: list[str], extra: list[dict] | None = None) -> Scene:
    """A rayinit output folder: images/, transforms.json (written by rayinit's writer), report.json."""
    n = len(sources)
    R = Rotation.random(n, random_state=1).as_matrix()
    t = np.random.default_rng(1).normal(size=(n, 3))
    K = intrinsics_matrix(np.full(n, 40.0), np.full(n, 41.0), np.full(n, 16.0), np.full(n, 12.0))
    (out / "images").mkdir(parents=True)
    images = [out / "images" / f"v{i}.png" for i in range(n)]
    for p in images:
        Image.new("RGB", (32, 24)).save(p)
    scene = Scene(Cameras(R, t, K, np.tile([32, 24], (n, 1))), images)
    write_transforms(scene, out / "transforms.json")
    records = [{"name": p.name, "source": s, "width": 32, "height": 24, **(extra[i] if extra else {})}
               for i, (p, s) in enumerate(zip(images, sources, strict=True))]
    (out / "report.json").write_text(json.dumps({"images": records, "skipped": []}))
    return scene


# ----------------------------------------------------------------------------------------------------
# options


def test_run_options_map_to_rayinit_run():
    """Every option reaches rayinit.run.main under its parameter name; the defaults are the command line's."""
    options = RunOptions.from_config(SimpleNamespace(**OTHER, unrelated=1))
    kwargs = options.main_kwargs()
    assert kwargs == {"mode": "rays", "sfm_strategy": "global", "refine_poses": False,
                      "bboxes": Path("boxes.json"), "masks": Path("masks"), "model": "other",
                      "method": "regression", "samples": 3, "guidance": "off", "steps": 0, "device": "cuda",
                      "seed": 7, "conf": "fast", "unsupported": "keep", "features": "xfeat-mnn"}
    assert set(kwargs) <= set(inspect.signature(run.main).parameters)
    assert RunOptions().main_kwargs()["conf"] == "default"
    with pytest.raises(AttributeError):
        RunOptions.from_config(SimpleNamespace(mode="auto"))
    subparsers = argparse.ArgumentParser().add_subparsers()
    cli_defaults = vars(run.register(subparsers).parse_args(["photos", "-o", "out"]))
    for name, value in asdict(RunOptions()).items():
        assert cli_defaults[name] == value, name


def _plugin_config_fields() -> dict:
    """Annotated fields of RayinitDataParserConfig and their literal defaults, read from the source."""
    tree = ast.parse(PLUGIN.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RayinitDataParserConfig")
    out = {}
    for node in cls.body:
        if isinstance(node, ast.AnnAssign) and node.value is not None:
            try:
                out[node.target.id] = ast.literal_eval(node.value)
            except ValueError:
                out[node.target.id] = ast.unparse(node.value)
    return out


def test_plugin_config_has_every_run_option_with_its_default():
    config = _plugin_config_fields()
    for f in fields(RunOptions):
        assert f.name in config, f.name
        assert config[f.name] == f.default, f.name
    # nerfstudio-data's own options, with its defaults (nerfstudio 1.1.5)
    nerfstudio_data = {"orientation_method": "up", "center_method": "poses", "auto_scale_poses": True,
                       "eval_mode": "fraction", "train_split_fraction": 0.9, "eval_interval": 8,
                       "scale_factor": 1.0, "scene_scale": 1.0}
    assert {k: config[k] for k in nerfstudio_data} == nerfstudio_data
    assert config["keep_unsupported"] is False


def test_entry_point_and_extra_in_pyproject():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    target = meta["entry-points"]["nerfstudio.dataparser_configs"]["rayinit-data"]
    module, name = target.split(":")
    assert ROOT / Path(*module.split(".")).with_suffix(".py") == PLUGIN
    body = ast.parse(PLUGIN.read_text()).body
    assigned = [t.id for n in body if isinstance(n, ast.Assign) for t in n.targets]
    assert name in assigned
    assert any(d.startswith("nerfstudio==1.1.5") for d in meta["optional-dependencies"]["nerfstudio"])
    assert not any("nerfstudio" in d for d in meta["dependencies"])


@pytest.mark.skipif(importlib.util.find_spec("nerfstudio") is not None, reason="nerfstudio is installed")
def test_plugin_without_nerfstudio_says_how_to_install():
    with pytest.raises(ImportError, match=r"pip install rayinit\[nerfstudio\]"):
        import rayinit.integrations.nerfstudio  # noqa: F401


# ----------------------------------------------------------------------------------------------------
# cache key


def test_cache_key_follows_images_and_options_only(tmp_path):
    photos = photo_folder(tmp_path / "photos")
    key = cached_run.cache_key(photos, RunOptions())
    assert len(key) == cached_run.KEY_LENGTH and key == cached_run.cache_key(photos, RunOptions())
    # not the place, nor modification times, nor what is not an input image (the cache itself included)
    moved = tmp_path / "elsewhere"
    shutil.copytree(photos, moved)
    (moved / "img0.png").touch()
    (moved / "notes.txt").write_text("x")
    (moved / ".hidden.png").write_bytes(b"x")
    (moved / ".rayinit" / key).mkdir(parents=True)
    (moved / ".rayinit" / key / "report.json").write_text("{}")
    assert cached_run.cache_key(moved, RunOptions()) == key
    # any image byte, an added image, a renamed image
    data = bytearray((moved / "img1.png").read_bytes())
    data[-20] ^= 1
    (moved / "img1.png").write_bytes(bytes(data))
    changed = cached_run.cache_key(moved, RunOptions())
    assert changed != key
    shutil.copyfile(photos / "img0.png", photos / "img3.png")
    assert cached_run.cache_key(photos, RunOptions()) not in (key, changed)
    (photos / "img3.png").rename(photos / "img4.png")
    keys = {key, changed, cached_run.cache_key(photos, RunOptions())}
    (photos / "img4.png").unlink()
    assert len(keys) == 3


def test_cache_key_follows_every_option_and_the_files_they_name(tmp_path):
    photos = photo_folder(tmp_path / "photos")
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([[0, 0, 5, 5]] * 3))
    masks = tmp_path / "masks"
    masks.mkdir()
    for i in range(3):
        Image.new("L", (32, 24), 255).save(masks / f"img{i}.png")
    values = {**OTHER, "bboxes": boxes, "masks": masks}
    base = cached_run.cache_key(photos, RunOptions())
    keys = {cached_run.cache_key(photos, replace(RunOptions(), **{name: value}))
            for name, value in values.items()}
    assert len(keys) == len(values) and base not in keys
    with_boxes = cached_run.cache_key(photos, RunOptions(bboxes=boxes))
    boxes.write_text(json.dumps([[0, 0, 6, 5]] * 3))
    assert cached_run.cache_key(photos, RunOptions(bboxes=boxes)) != with_boxes
    with_masks = cached_run.cache_key(photos, RunOptions(masks=masks))
    Image.new("L", (32, 24), 0).save(masks / "img1.png")
    assert cached_run.cache_key(photos, RunOptions(masks=masks)) != with_masks
    model = tmp_path / "model.safetensors"
    model.write_bytes(b"a")
    with_model = cached_run.cache_key(photos, RunOptions(model=str(model)))
    model.write_bytes(b"ab")
    assert cached_run.cache_key(photos, RunOptions(model=str(model))) != with_model


# ----------------------------------------------------------------------------------------------------
# resolve: run once, then the cache; an output folder as it is


@pytest.fixture
def fake_run(monkeypatch, tmp_path):
    """rayinit.run.main replaced by a recorder that writes a minimal output folder; the default cache
    under tmp_path."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    calls = []

    def main(images_dir, out_dir, **kwargs):
        calls.append((Path(images_dir), Path(out_dir), kwargs))
        fake_output(Path(out_dir), ["sfm", "sfm"])
        return {}

    monkeypatch.setattr(run, "main", main)
    return calls


def test_resolve_runs_once_per_key(tmp_path, fake_run):
    photos = photo_folder(tmp_path / "photos")
    options = RunOptions(seed=3)
    cache = tmp_path / "xdg" / "rayinit" / "runs"
    assert cached_run.default_cache_dir() == cache
    first = cached_run.resolve(photos, options)
    assert first.how == "ran" and first.out_dir == cache / cached_run.cache_key(photos, options)
    assert fake_run == [(photos, first.out_dir, options.main_kwargs())]
    again = cached_run.resolve(photos, options)
    assert (again.how, again.out_dir, len(fake_run)) == ("cached", first.out_dir, 1)
    other = cached_run.resolve(photos, RunOptions(seed=4))
    assert other.how == "ran" and other.out_dir != first.out_dir and len(fake_run) == 2
    given = cached_run.resolve(first.out_dir, RunOptions(mode="rays"))
    assert (given.how, given.out_dir, len(fake_run)) == ("output", first.out_dir, 2)
    elsewhere = cached_run.resolve(photos, options, cache_dir=tmp_path / "cache")
    assert elsewhere.how == "ran" and elsewhere.out_dir.parent == tmp_path / "cache"
    with pytest.raises(FileNotFoundError, match="not a folder"):
        cached_run.resolve(photos / "img0.png", options)
    assert sorted(p.name for p in photos.iterdir()) == ["img0.png", "img1.png", "img2.png"]  # nothing written


def test_the_sfm_strategy_reaches_rayinit_run():
    assert RunOptions(sfm="global").main_kwargs()["sfm_strategy"] == "global"
    assert RunOptions().main_kwargs()["sfm_strategy"] == "auto"


def test_a_half_written_cache_folder_is_not_used(tmp_path, fake_run):
    photos = photo_folder(tmp_path / "photos")
    out = cached_run.default_cache_dir() / cached_run.cache_key(photos, RunOptions())
    out.mkdir(parents=True)
    (out / "transforms.json").write_text("{}")  # no report.json: not a finished run
    assert not cached_run.is_output(out)
    shutil.rmtree(out)
    assert cached_run.resolve(photos, RunOptions()).how == "ran"


# ----------------------------------------------------------------------------------------------------
# which images


@pytest.mark.parametrize("record, supported", [
    ({"source": "sfm"}, True), ({"source": "rays+ba"}, True), ({"source": "rays"}, False),
    ({"source": "rays", "supported": True}, True), ({"source": "sfm", "supported": False}, False),
    ({"source": "rays", "confidence": "guided"}, True),
    ({"source": "sfm", "confidence": "unsupported"}, False),
    ({"source": "rays", "confidence": {"level": "refined"}}, True),
    ({"source": "sfm", "confidence": {"level": "unsupported"}}, False),
    ({"source": "rays+ba", "confidence": {"level": "unanchored"}}, False),
    ({"source": "rays+ba", "confidence": "unanchored"}, False),
])
def test_is_supported(record, supported):
    assert cached_run.is_supported(record) is supported


def test_load_leaves_out_unsupported_guesses(tmp_path):
    scene = fake_output(tmp_path / "out", ["sfm", "rays", "rays+ba", "rays"])
    loaded = cached_run.load(tmp_path / "out")
    assert [p.name for p in loaded.scene.images] == ["v0.png", "v2.png"]
    assert loaded.left_out == ["v1.png", "v3.png"]
    assert [r["name"] for r in loaded.records] == ["v0.png", "v2.png"]
    np.testing.assert_allclose(loaded.scene.cameras.R, scene.cameras.R[[0, 2]], atol=1e-12)
    np.testing.assert_allclose(loaded.scene.cameras.K, scene.cameras.K[[0, 2]], atol=1e-12)
    kept = cached_run.load(tmp_path / "out", keep_unsupported=True)
    assert len(kept.scene) == 4 and kept.left_out == []


def test_load_refuses_when_nothing_is_supported_or_report_lacks_an_image(tmp_path):
    fake_output(tmp_path / "a", ["rays", "rays"])
    for keep in (False, True):  # not even with keep_unsupported: there would be nothing but guesses
        with pytest.raises(cached_run.NoSupportedPose, match="no pose is supported by the images: all 2 are "
                           "learned guesses"):
            cached_run.load(tmp_path / "a", keep_unsupported=keep)
    fake_output(tmp_path / "b", ["sfm", "sfm"])
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    report["images"] = report["images"][:1]
    (tmp_path / "b" / "report.json").write_text(json.dumps(report))
    with pytest.raises(ValueError, match="no entry for v1.png"):
        cached_run.load(tmp_path / "b")


def test_plugin_refuses_a_real_run_where_no_pose_is_supported(tmp_path, tiny_model):
    """Photos that share nothing (noise), posed by a real cached run: rayinit run would exit 3; the plugin's
    load raises NoSupportedPose (a ValueError: nerfstudio stops with its message) instead of training on
    the guesses, with or without keep_unsupported."""
    from test_run import noise_folder

    photos = noise_folder(tmp_path)
    resolved = cached_run.resolve(photos, RunOptions(mode="rays", model=str(tiny_model), fast=True),
                                  tmp_path / "cache")
    assert resolved.how == "ran"
    for keep in (False, True):
        with pytest.raises(cached_run.NoSupportedPose, match="rayinit run exits 3 for this"):
            cached_run.load(resolved.out_dir, keep_unsupported=keep)


def test_masks_in_the_pixels_of_the_upright_images(tmp_path):
    """A mask stored like its EXIF-rotated photo is written upright (as PIL's exif_transpose turns the photo);
    an upright mask is used as it is."""
    fake_output(tmp_path / "out", ["sfm", "sfm"], extra=[{"exif_orientation": 6}, {}])
    masks = tmp_path / "masks"
    masks.mkdir()
    stored = np.random.default_rng(0).integers(0, 2, (32, 24), dtype=np.uint8) * 255  # 24 wide, 32 high
    photo = Image.fromarray(stored)
    exif = photo.getexif()
    exif[0x0112] = 6
    photo.save(tmp_path / "tagged.png", exif=exif.tobytes())
    Image.fromarray(stored).save(masks / "v0.png")
    Image.new("L", (32, 24), 255).save(masks / "v1.png")
    loaded = cached_run.load(tmp_path / "out")
    paths = cached_run.mask_paths(masks, loaded, tmp_path / "out" / "masks_upright")
    assert paths == [tmp_path / "out" / "masks_upright" / "v0.png", masks / "v1.png"]
    with Image.open(tmp_path / "tagged.png") as tagged:
        expected = np.asarray(ImageOps.exif_transpose(tagged))
    assert np.array_equal(np.asarray(Image.open(paths[0])), expected) and expected.shape == (24, 32)
    Image.new("L", (30, 24)).save(masks / "v1.png")
    with pytest.raises(ValueError, match="is 30 x 24 but v1.png is 32 x 24"):
        cached_run.mask_paths(masks, loaded, tmp_path / "up")
    (masks / "v1.png").unlink()
    with pytest.raises(ValueError, match="no mask for v1.png"):
        cached_run.mask_paths(masks, loaded, tmp_path / "up")


@pytest.mark.slow
def test_real_run_then_cache_on_fox(tmp_path, shared_data, monkeypatch):
    """rayinit run on 4 fox photos through resolve, then the cache without running; load keeps all (SfM)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))  # not the user cache: it may hold this run
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in FOX4:
        shutil.copyfile(shared_data / "fox" / "images" / name, photos / name)
    first = cached_run.resolve(photos, RunOptions(fast=True))
    assert first.how == "ran"
    monkeypatch.setattr(run, "main", lambda *a, **k: pytest.fail("ran again"))
    assert cached_run.resolve(photos, RunOptions(fast=True)).how == "cached"
    loaded = cached_run.load(first.out_dir)
    assert [p.name for p in loaded.scene.images] == FOX4 and loaded.left_out == []
    report = json.loads((first.out_dir / "report.json").read_text())
    np.testing.assert_allclose(loaded.scene.cameras.K, [r["K"] for r in report["images"]], atol=1e-6)


@pytest.mark.slow
def test_check_nerfstudio_script(shared_data):
    """scripts/check_nerfstudio.sh against the real nerfstudio, where its venv exists (the script makes it:
    ~8 GB, so the test suite does not)."""
    venv = Path(os.environ.get("RAYINIT_NS_VENV", Path.home() / ".cache" / "rayinit-nerfstudio-venv"))
    if not (venv / "bin" / "ns-train").exists():
        pytest.skip(f"no nerfstudio venv at {venv}: run bash scripts/check_nerfstudio.sh once")
    env = {**os.environ, "RAYINIT_NS_VENV": str(venv), "RAYINIT_FOX": str(shared_data / "fox")}
    result = subprocess.run(["bash", str(ROOT / "scripts" / "check_nerfstudio.sh")], cwd=ROOT, env=env,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "all nerfstudio checks passed" in result.stdout


def test_plugin_features_choices_are_the_features_confs():
    from rayinit.stages.sfm import features

    tree = ast.parse(PLUGIN.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RayinitDataParserConfig")
    node = next(n for n in cls.body if isinstance(n, ast.AnnAssign) and n.target.id == "features")
    literal = next(n for n in ast.walk(node.annotation) if isinstance(n, ast.Subscript)
                   and ast.unparse(n.value) == "Literal")
    assert tuple(ast.literal_eval(literal.slice)) == features.NAMES


def test_plugin_method_choices_are_the_predictors():
    from rayinit import predictors

    tree = ast.parse(PLUGIN.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RayinitDataParserConfig")
    node = next(n for n in cls.body if isinstance(n, ast.AnnAssign) and n.target.id == "method")
    assert tuple(ast.literal_eval(node.annotation.slice)) == predictors.NAMES
