"""Intrinsics: the EXIF focal reader, cameras grouped by what made them, the priors given to pycolmap, the
intrinsics check, and the focal lengths ``rayinit run`` writes on real photos (fox: one phone, true focal
687.8 px at 540 x 960)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from rayinit.image_set import InputImage
from rayinit.stages import images, sfm
from rayinit.stages.sfm import checks as sfm_checks
from rayinit.stages.sfm import features

FOX = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "fox"
FOX_FOCAL = 687.8  # px at 540 x 960 (fox/transforms.json: fl_x 687.76, fl_y 687.25)


def _jpeg(path: Path, size=(64, 48), exif: Image.Exif | bytes | None = None, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    img = Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    img.save(path, "JPEG", quality=90, **({"exif": exif} if exif is not None else {}))
    return path


def _exif(focal=None, where="exif", make=None, model=None) -> Image.Exif:
    exif = Image.Exif()
    if focal is not None:
        (exif.get_ifd(images.EXIF_IFD) if where == "exif" else exif)[images.FOCAL_35MM] = focal
    if make:
        exif[images.MAKE] = make
    if model:
        exif[images.MODEL] = model
    return exif


def _read(exif) -> tuple:
    buf = io.BytesIO()
    Image.new("RGB", (32, 24)).save(buf, "JPEG", exif=exif)
    buf.seek(0)
    with Image.open(buf) as img:
        return images.read_exif(img)


# ----------------------------------------------------------------------------------------------------
# the one EXIF reader


def test_read_exif_finds_the_focal_in_the_exif_ifd_and_in_ifd0():
    assert _read(_exif(28, make="Apple", model="iPhone 12")) == (28.0, "Apple", "iPhone 12", None)
    assert _read(_exif(35, where="ifd0"))[0] == 35.0


@pytest.mark.parametrize("value", [2000, 65535, 0, 5])
def test_read_exif_ignores_implausible_focals_and_says_why(value):
    focal, _, _, note = _read(_exif(value))
    assert focal is None
    assert f"{value:g} mm lies outside 10-1000 mm" in note


@pytest.mark.filterwarnings("ignore:Corrupt EXIF")
def test_read_exif_names_damaged_exif():
    focal, _, _, note = _read(_exif("abc"))
    assert focal is None and "not a number" in note
    focal, _, _, note = _read(b"Exif\x00\x00MM\x00*\x00\x00\x00\x08\x00\x05\xff\xff")
    assert focal is None and "cannot be parsed" in note


def test_damaged_exif_is_one_warning_and_the_default_prior(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    _jpeg(folder / "a.jpg", exif=b"Exif\x00\x00MM\x00*\x00\x00\x00\x08\x00\x05\xff\xff")
    _jpeg(folder / "b.jpg", exif=_exif(2000), seed=1)
    result = subprocess.run([sys.executable, "-c", "import sys; from rayinit.stages import images; "
                             "s = images.main({}, sys.argv[1], sys.argv[2]); "
                             "print([im.prior_focal for im in s])", folder, tmp_path / "work"],
                            capture_output=True, text=True, check=True)
    assert result.stdout.strip() == str([1.2 * 64, 1.2 * 64])
    lines = [x for x in result.stderr.splitlines() if x.strip()]
    assert len(lines) == 2, lines  # one line per image, no Pillow warning
    assert "a.jpg: its EXIF cannot be parsed" in lines[0]
    assert "b.jpg: its EXIF FocalLengthIn35mmFilm" in lines[1]


# ----------------------------------------------------------------------------------------------------
# cameras grouped by what made them


def _image(name, size=(64, 48), make=None, model=None, focal=None) -> InputImage:
    return InputImage(name, Path(name), size, 1, Path(name), size, "RGB", make=make, model=model,
                             focal_35mm=focal)


def test_group_cameras_by_size_and_exif():
    ims = [_image("a"), _image("b"), _image("c", size=(48, 64)), _image("d", make="X", model="1", focal=28),
           _image("e", make="X", model="1", focal=28), _image("f", make="X", model="2", focal=28),
           _image("g", make="X", model="1", focal=50)]
    images.group_cameras(ims, "auto")
    assert [im.camera for im in ims] == [0, 0, 1, 2, 2, 3, 4]
    images.group_cameras(ims[:2] + ims[3:], "shared")
    assert {im.camera for im in ims[:2] + ims[3:]} == {0}
    images.group_cameras(ims, "per-image")
    assert [im.camera for im in ims] == list(range(7))


def test_shared_camera_needs_one_size():
    with pytest.raises(ValueError, match="--camera shared needs images of one size.*a is 64 x 48"):
        images.group_cameras([_image("a"), _image("c", size=(48, 64))], "shared")
    with pytest.raises(ValueError, match="unknown camera mode"):
        images.group_cameras([_image("a")], "one")


def test_bad_camera_option_is_exit_2(tmp_path):
    for k in range(2):
        _jpeg(tmp_path / f"{k}.jpg", seed=k)
    result = subprocess.run([sys.executable, "-m", "rayinit.cli", "run", str(tmp_path), "-o",
                             str(tmp_path / "out"), "--camera", "two"], capture_output=True, text=True)
    assert result.returncode == 2
    assert "argument --camera: invalid choice: 'two'" in result.stderr.splitlines()[-1]
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------------
# the database: one camera per group, rayinit's prior given explicitly


@pytest.mark.parametrize("kind", ["sift", "xfeat-mnn"])
def test_database_has_one_camera_per_group_with_rayinits_prior(tmp_path, kind):
    folder = tmp_path / "in"
    folder.mkdir()
    # a 2000 mm tag (ignored by rayinit) and a 28 mm tag; pycolmap would read both itself from the links
    _jpeg(folder / "a.jpg", size=(96, 64), exif=_exif(2000))
    _jpeg(folder / "b.jpg", size=(96, 64), exif=_exif(2000), seed=1)
    _jpeg(folder / "c.jpg", size=(96, 64), exif=_exif(28, make="X", model="1"), seed=2)
    image_set = images.main({}, folder, tmp_path / "work")
    assert all(im.work.is_symlink() for im in image_set)  # the originals' EXIF is what pycolmap would see
    assert image_set.cameras == [0, 0, 1]
    conf = {**sfm.confs["default"], "features": kind, "num_threads": 1}
    features.extract(conf, image_set, tmp_path / "db.db")
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    try:
        cams = {im.name: db.read_camera(im.camera_id) for im in db.read_all_images()}
    finally:
        db.close()
    a, b, c = (cams[n] for n in image_set.work_names)
    assert a.camera_id == b.camera_id != c.camera_id and len({x.camera_id for x in cams.values()}) == 2
    assert a.focal_length == pytest.approx(1.2 * 96) and not a.has_prior_focal_length
    assert c.focal_length == pytest.approx(28 / 36 * 96) and c.has_prior_focal_length
    assert list(c.principal_point_idxs()) and c.principal_point_x == 48 and c.principal_point_y == 32


# ----------------------------------------------------------------------------------------------------
# the intrinsics check


def test_intrinsics_check_bounds():
    conf = sfm_checks.confs["default"]
    ok = {"focal_prior": "default", "focal_ratio": 0.6, "principal_offset": 0.01, "distortion": 0.05}
    assert sfm_checks.intrinsics_pass(conf, ok)
    assert sfm_checks.intrinsics_pass(conf, {})  # records without the statistics (older evidence)
    for bad in ({"focal_ratio": 3.3}, {"focal_ratio": 0.2}, {"principal_offset": 0.3}, {"distortion": 14.0},
                {"focal_prior": "exif", "focal_ratio": 0.34}):
        assert not sfm_checks.intrinsics_pass(conf, {**ok, **bad}), bad


# ----------------------------------------------------------------------------------------------------
# rayinit run on real photos: every written focal within 10 % of the truth

needs_fox = pytest.mark.skipif(not FOX.is_dir(), reason="../shared/data/fox not present")


def _run(folder: Path, out: Path, *extra: str) -> tuple[dict, dict]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "rayinit.cli", "run", str(folder), "-o", str(out), "-q", *extra],
                   check=True, capture_output=True, env=env)
    return json.loads((out / "transforms.json").read_text()), json.loads((out / "report.json").read_text())


def _focals(meta: dict) -> list[float]:
    return [float(f.get("fl_x", meta.get("fl_x"))) for f in meta["frames"]]


def with_exif(jpeg: bytes, exif: Image.Exif) -> bytes:
    """The JPEG file ``jpeg`` with its EXIF segments replaced by ``exif``, pixels untouched (no re-encoding:
    the same photos, only the tags differ)."""
    assert jpeg[:2] == b"\xff\xd8"
    data = exif.tobytes()
    data = data if data.startswith(b"Exif\x00\x00") else b"Exif\x00\x00" + data
    out, k = [jpeg[:2], b"\xff\xe1" + (len(data) + 2).to_bytes(2, "big") + data], 2
    while jpeg[k] == 0xFF and jpeg[k + 1] not in (0xDA, 0xD9):  # header segments up to start of scan
        length = int.from_bytes(jpeg[k + 2:k + 4], "big")
        segment = jpeg[k:k + 2 + length]
        if not (segment[1] == 0xE1 and segment[4:10] == b"Exif\x00\x00"):
            out.append(segment)
        k += 2 + length
    return b"".join(out) + jpeg[k:]


def _fox(tmp_path: Path, frames: list[int], exif=None) -> Path:
    """The fox photos at positions ``frames`` of its sorted list of 50 (EXIF replaced where given)."""
    folder = tmp_path / "photos"
    folder.mkdir()
    photos = sorted((FOX / "images").iterdir())
    for k in frames:
        src = photos[k]
        if exif is None:
            os.symlink(src, folder / src.name)
        else:
            (folder / src.name).write_bytes(with_exif(src.read_bytes(), exif))
    return folder


@needs_fox
def test_with_exif_keeps_the_pixels(tmp_path):
    folder = _fox(tmp_path, [0], exif=_exif(77))
    with Image.open(folder / "0001.jpg") as a, Image.open(FOX / "images" / "0001.jpg") as b:
        assert np.array_equal(np.asarray(a), np.asarray(b))
        assert images.read_exif(a)[0] == 77.0


@needs_fox
@pytest.mark.parametrize("frames", [
    [0, 1, 2, 3],  # 0001-0004
    pytest.param([0, 24, 49], marks=pytest.mark.slow),  # spread over the capture
    pytest.param([0, 12, 24, 37, 49], marks=pytest.mark.slow)])
def test_fox_focals_within_10_percent(tmp_path, frames):
    folder = _fox(tmp_path, frames)
    meta, report = _run(folder, tmp_path / "out")
    assert len(meta["frames"]) == len(frames) and "fl_x" in meta  # one camera: top-level intrinsics
    assert all(abs(f / FOX_FOCAL - 1) < 0.10 for f in _focals(meta)), _focals(meta)
    assert [c["images"] for c in report["cameras"]] == [sorted(p.name for p in folder.iterdir())]


@needs_fox
@pytest.mark.parametrize("focal, where", [
    (2000, "exif"), pytest.param(2000, "ifd0", marks=pytest.mark.slow), (77, "exif"),
    pytest.param(65535, "exif", marks=pytest.mark.slow)])
def test_fox_wrong_exif_focals_do_not_spoil_the_focal(tmp_path, focal, where):
    meta, report = _run(_fox(tmp_path, [0, 1, 2, 3], exif=_exif(focal, where)), tmp_path / "out")
    assert len(meta["frames"]) == 4
    assert all(abs(f / FOX_FOCAL - 1) < 0.10 for f in _focals(meta)), _focals(meta)
    assert all(r["focal_prior"]["source"] == "default" for r in report["images"])
    if focal > 1000:  # refused by rayinit's reader, said so
        assert all("lies outside 10-1000 mm" in r["focal_prior"]["exif_ignored"] for r in report["images"])
        assert report["sfm"]["focal_prior"] == {"used": "default"}
    else:  # a plausible but wrong tag: SfM leaves images out with it, the retry without it poses them
        assert report["sfm"]["focal_prior"]["retried"] and report["sfm"]["focal_prior"]["used"] == "default"


@needs_fox
def test_fox_per_image_cameras_on_request(tmp_path):
    """--camera per-image: a camera per image in report.json and sparse/0, per-frame intrinsics."""
    meta, report = _run(_fox(tmp_path, [0, 1, 2, 3]), tmp_path / "out", "--camera", "per-image",
                        "--features", "sift")
    assert [c["camera"] for c in report["cameras"]] == [1, 2, 3, 4]
    assert report["options"]["camera"] == "per-image"
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert rec.num_cameras() == rec.num_reg_images() == len(meta["frames"])
    assert "fl_x" not in meta or len({c.params[0] for c in rec.cameras.values()}) == 1


@needs_fox
@pytest.mark.parametrize("features", ["xfeat-lighterglue", None])
def test_tiny_fox_photos_with_absurd_intrinsics_are_not_checked_sfm(tmp_path, features):
    """Four fox photos at 64 x 114 px: on XFeat + LighterGlue SfM poses two of them on a focal 3.3 x the
    prior with k1 of 27 and every geometric check passes; the intrinsics check fails them, so no image is
    written as SfM-checked with such a camera. With the default (the cascade, whose later pass holds the
    intrinsics where the first posed fewer than two images) no SfM-checked image has such a camera either."""
    folder = tmp_path / "small"
    folder.mkdir()
    for src in sorted((FOX / "images").iterdir())[:4]:
        with Image.open(src) as img:
            img.resize((64, 114), Image.Resampling.LANCZOS).save(folder / f"{src.stem}.png")
    meta, report = _run(folder, tmp_path / "out", "--unsupported", "keep",
                        *(["--features", features] if features else []))
    failed = 0
    for r in report["images"]:
        for strategy, record in (r.get("sfm") or {}).items():
            if isinstance(record, dict) and "checks" in record:
                stats = record["stats"]
                bad = stats["distortion"] > 1.0 or not 0.25 <= stats["focal_ratio"] <= 3.0
                assert record["checks"]["intrinsics"] == (not bad), (strategy, stats)
                failed += bad
        if r["source"] == "sfm":
            assert abs(r["distortion"][0]) <= 1.0 and 0.25 * 1.2 * 114 <= r["K"][0][0] <= 3.0 * 1.2 * 114
    assert failed or features is None  # the case happened: a mapper posed images on such a camera
