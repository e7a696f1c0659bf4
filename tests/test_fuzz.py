"""Generated hostile inputs for every reader and command. Whatever the input, a reader returns a valid
scene or raises ValueError / FileNotFoundError with one line naming the file; a command exits 0 or 2
(one line on stderr, no traceback) and changes nothing in its input or an existing output, leaving
nothing in the temp folder or beside its output. COLMAP files are read in a subprocess under a memory
limit. The property-based part runs in the default suite (bounded examples, fixed seed); the end-to-end
runs and the signal sweep are marked slow."""

import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from rayinit import cli, image_set
from rayinit.io import read_cameras_json, read_llff, read_transforms
from rayinit.io.bboxes import read_bboxes
from rayinit.models import load_model
from rayinit.stages import images
from rayinit.stages.export.confidence import NO_SUPPORT

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
MEMORY_LIMIT = 3 << 30  # bytes of address space for subprocess readers

json_scalars = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
                | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda kids: st.lists(kids, max_size=5)
                           | st.dictionaries(st.text(max_size=6), kids, max_size=5), max_leaves=20)


def check_error(err: BaseException, path: Path) -> None:
    """A reader's refusal: ValueError / FileNotFoundError, one line, naming the file."""
    assert isinstance(err, (ValueError, FileNotFoundError)), repr(err)
    message = str(err)
    assert "\n" not in message and str(path) in message, message


def mutate(doc, path: list, value):
    """``doc`` with the entry at ``path`` (keys / indices, as far as they exist) replaced by ``value``."""
    if not path or not isinstance(doc, (dict, list)) or not doc:
        return value
    doc = json.loads(json.dumps(doc))
    key = path[0]
    if isinstance(doc, dict):
        key = sorted(doc)[key % len(doc)] if isinstance(key, int) else key
    else:
        key = key % len(doc) if isinstance(key, int) else 0
    doc[key] = mutate(doc[key], path[1:], value) if key in range(len(doc)) or key in doc else value
    return doc


paths = st.lists(st.integers(0, 30) | st.sampled_from(["fl_x", "w", "h", "cx", "K", "R", "t", "frames"]),
                 max_size=4)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scene")
    for i in range(2):
        Image.fromarray(np.full((48, 64, 3), 40 * i, np.uint8)).save(d / f"{i}.png")
    return d


TRANSFORMS = {"camera_model": "OPENCV", "fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48,
              "k1": 0.0, "frames": [{"file_path": f"{i}.png", "transform_matrix": np.eye(4).tolist()}
                                    for i in range(2)]}
CAMERAS = {"convention": "opencv_w2c", "frames": [
    {"file": f"{i}.png", "width": 64, "height": 48, "K": [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]],
     "R": np.eye(3).tolist(), "t": [float(i), 0.0, 0.0]} for i in range(2)]}


def check_scene(scene) -> None:
    cams = scene.cameras
    assert np.isfinite(cams.K).all() and np.isfinite(cams.R).all() and np.isfinite(cams.t).all()
    assert (cams.K[:, 0, 0] > 0).all() and (cams.K[:, 1, 1] > 0).all() and (cams.sizes > 0).all()
    assert np.allclose(cams.R @ np.transpose(cams.R, (0, 2, 1)), np.eye(3), atol=1e-6)


@pytest.mark.parametrize("name, doc, reader", [("transforms.json", TRANSFORMS, read_transforms),
                                               ("cameras.json", CAMERAS, read_cameras_json)])
@FUZZ
@given(path=paths, value=json_values)
def test_scene_json_readers(scene_dir, name, doc, reader, path, value):
    """A valid transforms.json / cameras.json with one entry replaced by any JSON value."""
    target = scene_dir / name
    target.write_text(json.dumps(mutate(doc, path, value)))
    try:
        check_scene(reader(target))
    except (ValueError, FileNotFoundError) as err:
        check_error(err, target)


@FUZZ
@given(content=json_values | st.lists(st.lists(json_scalars, max_size=5), max_size=3))
def test_bbox_reader(scene_dir, content):
    target = scene_dir / "bboxes.json"
    target.write_text(json.dumps(content))
    files = [scene_dir / "0.png", scene_dir / "1.png"]
    try:
        boxes = read_bboxes(target, files)
    except ValueError as err:
        check_error(err, target)
        return
    assert len(boxes) == 2 and all(np.isfinite(b).all() and b[2] > b[0] and b[3] > b[1] for b in boxes)


@FUZZ
@given(raw=st.binary(max_size=64), cut=st.integers(0, 200))
def test_json_bytes(scene_dir, raw, cut):
    """Arbitrary bytes, or a valid file cut short, for each JSON reader."""
    target = scene_dir / "transforms.json"
    text = json.dumps(TRANSFORMS).encode()
    target.write_bytes(raw if raw else text[:cut])
    for reader in (read_transforms, read_cameras_json, lambda p: read_bboxes(p, [p, p])):
        try:
            reader(target)
        except (ValueError, FileNotFoundError) as err:
            check_error(err, target)


def llff_rows():
    finite = st.floats(-1e6, 1e6)
    special = st.sampled_from([0.0, -1.0, np.nan, np.inf, 1e308, 1e-300])
    return hnp.arrays(np.float64, st.sampled_from([(2, 17), (17,), (2, 15), (3, 17), (2, 17, 1), (0, 17)]),
                      elements=finite | special)


@FUZZ
@given(rows=llff_rows(), base=st.booleans())
def test_llff_reader(scene_dir, tmp_path_factory, rows, base):
    folder = scene_dir.parent / "llff"
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for i in range(2):
        if not (folder / "images" / f"{i}.png").exists():
            Image.fromarray(np.full((48, 64, 3), 40 * i, np.uint8)).save(folder / "images" / f"{i}.png")
    if base and rows.shape == (2, 17):  # a valid file with some entries replaced
        rotation = np.eye(3)[:, [1, 0, 2]] * [1, 1, -1]
        good = np.concatenate([rotation, [[0], [0], [0]], [[48], [64], [50]]], 1)
        valid = np.tile(np.concatenate([good.ravel(), [1.0, 5.0]]), (2, 1))
        seed = int.from_bytes(hashlib.sha1(rows.tobytes()).digest()[:4], "little")
        keep = np.random.default_rng(seed).random(rows.shape) < 0.8
        rows = np.where(keep, valid, rows)
    np.save(folder / "poses_bounds.npy", rows)
    try:
        check_scene(read_llff(folder))
    except (ValueError, FileNotFoundError) as err:
        check_error(err, folder / "poses_bounds.npy")


@pytest.fixture(scope="module")
def model_copy(tiny_model, tmp_path_factory) -> tuple[Path, bytes]:
    d = tmp_path_factory.mktemp("models")
    (d / "m.json").write_bytes(tiny_model.with_suffix(".json").read_bytes())
    return d / "m.safetensors", tiny_model.read_bytes()


@FUZZ
@given(cut=st.integers(0, 100_000), flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)),
                                                    max_size=4))
def test_model_loader(model_copy, cut, flips):
    """The header and start of a .safetensors file cut short or with bytes replaced."""
    path, data = model_copy
    data = bytearray(data[: max(cut, 0)] if cut < len(data) else data)
    for at, byte in flips:
        if at < len(data):
            data[at] = byte
    path.write_bytes(bytes(data))
    try:
        load_model(path)
    except (ValueError, FileNotFoundError) as err:
        check_error(err, path)


# ----------------------------------------------------------------------------------------------------
# COLMAP binary models, read in a subprocess under a memory limit


def colmap_model(folder: Path) -> Path:
    rng = np.random.default_rng(1)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=64, height=48,
                                                    params=[50, 50, 32, 24, 0.01, 0, 0, 0], camera_id=1))
    for i in (1, 2, 3):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{i}.png", keypoints=rng.uniform(0, 48, (40, 2)), camera_id=1, image_id=i),
            pycolmap.Rigid3d(pycolmap.Rotation3d(), [i, 0, 0]))
    for k in range(40):
        track = pycolmap.Track([pycolmap.TrackElement(i, k) for i in (1, 2, 3)])
        rec.add_point3D(rng.normal(size=3) + [0, 0, 5], track, [1, 2, 3])
    folder.mkdir(parents=True)
    rec.write(str(folder))
    return folder


def damaged_models(base: Path, out: Path, count: int, seed: int) -> list[Path]:
    """Copies of the model with one file cut short, grown, or with a few 8-byte words overwritten by
    extreme values (counts and lengths of 0, 1, 2**31, 2**63, -1)."""
    rng = np.random.default_rng(seed)
    files = sorted(p.name for p in base.iterdir())
    words = [0, 1, 2**31, 2**63, 2**64 - 1, 2**32 + 5]
    folders = []
    for k in range(count):
        folder = out / f"case{k:03d}"
        folder.mkdir(parents=True)
        for name in files:
            (folder / name).write_bytes((base / name).read_bytes())
        name = files[int(rng.integers(len(files)))]
        data = bytearray((folder / name).read_bytes())
        kind = int(rng.integers(3))
        if kind == 0:
            data = data[: int(rng.integers(len(data)))]
        elif kind == 1:
            data += bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
        else:
            for _ in range(int(rng.integers(1, 4))):
                at = int(rng.integers(0, max(len(data) - 8, 1)))
                data[at:at + 8] = struct.pack("<Q", words[int(rng.integers(len(words)))])
        (folder / name).write_bytes(bytes(data))
        folders.append(folder)
    return folders


READ_ALL = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
from rayinit.io import read_colmap
for folder in sys.argv[1:]:
    try:
        scene = read_colmap(folder)
        print(json.dumps(["ok", folder, len(scene)]), flush=True)
    except (ValueError, FileNotFoundError) as err:
        print(json.dumps(["refused", folder, str(err)]), flush=True)
"""


def read_models_bounded(folders: list[Path]) -> list[list]:
    script = READ_ALL.format(limit=MEMORY_LIMIT)
    out = subprocess.run([sys.executable, "-c", script, *map(str, folders)], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    return [json.loads(line) for line in out.stdout.splitlines()]


def test_damaged_colmap_models_are_refused_within_bounded_memory(tmp_path):
    base = colmap_model(tmp_path / "base")
    results = read_models_bounded(damaged_models(base, tmp_path / "cases", 60, seed=0))
    assert len(results) == 60
    for status, folder, detail in results:
        if status == "refused":
            assert "\n" not in detail and folder in detail, detail
    assert sum(r[0] == "refused" for r in results) >= 30  # most damage is detected


@pytest.mark.slow
def test_damaged_colmap_models_many(tmp_path):
    base = colmap_model(tmp_path / "base")
    results = read_models_bounded(damaged_models(base, tmp_path / "cases", 600, seed=1))
    assert len(results) == 600 and all(r[0] in ("ok", "refused") for r in results)


# ----------------------------------------------------------------------------------------------------
# the image stage


def hostile_file(kind: str, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    if kind == "random":
        return bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
    size = {"tiny": (3, 3), "thin": (400, 1), "uniform": (64, 48), "normal": (64, 48)}.get(kind, (64, 48))
    array = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    if kind == "uniform":
        array[:] = 17
    import io

    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    data = buffer.getvalue()
    if kind == "truncated":
        return data[: int(rng.integers(8, len(data) - 1))]
    if kind == "bomb":  # a PNG header claiming 100000 x 100000 pixels
        return data[:16] + struct.pack(">II", 100_000, 100_000) + data[24:]
    return data


@FUZZ
@given(kinds=st.lists(st.sampled_from(["random", "tiny", "thin", "uniform", "truncated", "bomb", "normal"]),
                      min_size=1, max_size=4), seed=st.integers(0, 1000))
def test_image_stage(tmp_path_factory, kinds, seed):
    d = tmp_path_factory.mktemp("imgs")
    for i in range(2):
        Image.fromarray(np.random.default_rng(100 + i).integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(
            d / f"good{i}.png")
    for i, kind in enumerate(kinds):
        (d / f"x{i}_{kind}.png").write_bytes(hostile_file(kind, seed + i))
    try:
        s = images.main(images.confs["fast"], d, tmp_path_factory.mktemp("work"))
    except ValueError as err:
        raise AssertionError(f"two good images remain, yet: {err}") from None
    bad = {f"x{i}_{k}.png" for i, k in enumerate(kinds) if k != "normal"}
    assert {x["name"] for x in s.skipped} >= bad
    assert {"good0.png", "good1.png"} <= set(s.names)


def textured_image(seed: int, size=(64, 48)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)


def good_pair(d: Path) -> None:
    for i in range(2):
        Image.fromarray(textured_image(100 + i)).save(d / f"good{i}.png")


name_bytes = st.binary(min_size=1, max_size=40).map(lambda b: b.replace(b"/", b"_").replace(b"\0", b"_"))


@FUZZ
@given(names=st.lists(name_bytes, min_size=1, max_size=3, unique=True),
       suffix=st.sampled_from([b".png", b".JPG", b".webp"]))
def test_image_stage_file_names_as_bytes(tmp_path_factory, names, suffix):
    """Any bytes as a file name (not UTF-8, control characters, spaces, very long): each image is loaded
    or skipped with a reason, nothing raises, and the good images stay."""
    d = tmp_path_factory.mktemp("names")
    good_pair(d)
    made = []
    for k, raw in enumerate(names):
        name = raw[: 255 - len(suffix)] + suffix
        if name.startswith(b".") or name in (b"good0.png", b"good1.png"):
            continue
        fmt = {b".png": "PNG", b".JPG": "JPEG", b".webp": "WEBP"}[suffix]
        Image.fromarray(textured_image(k)).save(os.fsdecode(os.path.join(os.fsencode(d), name)), format=fmt)
        made.append(os.fsdecode(name))
    s = images.main(images.confs["fast"], d, tmp_path_factory.mktemp("work"))
    assert {"good0.png", "good1.png"} <= set(s.names)
    shown = {images.shown_name(n) for n in made}
    assert set(s.names) | {x["name"] for x in s.skipped} == shown | {"good0.png", "good1.png"}
    for name in s.names:
        name.encode("utf-8")  # what is loaded can be written to transforms.json and COLMAP
    assert len(set(s.work_names)) == len(s) and all(len(w) < 32 for w in s.work_names)


PIXEL_MODES = ["1", "L", "P", "PA", "RGB", "RGBA", "CMYK", "YCbCr", "LA", "I;16", "I", "F", "RGBX"]
FORMATS = {"PNG": ".png", "JPEG": ".jpg", "TIFF": ".tif", "WEBP": ".webp", "BMP": ".bmp"}


@FUZZ
@given(mode=st.sampled_from(PIXEL_MODES), fmt=st.sampled_from(sorted(FORMATS)), seed=st.integers(0, 100))
def test_pixel_modes(tmp_path_factory, mode, fmt, seed):
    """An image in any mode a format stores: processing copies are 8-bit RGB (or links to 8-bit RGB / L
    originals), and the copy written to images/ is 8-bit 1 / 3 / 4 channels as nerfstudio and gsplat
    read it."""
    import cv2

    from rayinit.stages.export import copy_images

    d = tmp_path_factory.mktemp("modes")
    good_pair(d)
    rgb = textured_image(seed, (80, 60))
    img = Image.fromarray(rgb[:, :, 0].astype(np.int32) * 200).convert(mode) if mode in ("I", "I;16", "F") \
        else Image.fromarray(rgb).convert(mode)
    target = d / f"odd{FORMATS[fmt]}"
    try:
        img.save(target, format=fmt)
    except (OSError, ValueError, KeyError):  # this format cannot hold this mode
        return
    s = images.main(images.confs["fast"], d, tmp_path_factory.mktemp("work"))
    if target.name not in s.names:  # e.g. a mode-1 image that came out of one colour
        assert [x["name"] for x in s.skipped] == [target.name]
        return
    for image in s:
        with Image.open(image.work) as work:  # 8-bit RGB, or a link to an 8-bit RGB / grey original
            assert work.mode in ("RGB", "L") and image_set.plain_8bit(image.work), (mode, fmt, work.mode)
    dest = tmp_path_factory.mktemp("copies")
    for copy in copy_images(s, np.arange(len(s)), dest):
        stored = cv2.imread(str(copy), cv2.IMREAD_UNCHANGED)
        assert stored is not None and stored.dtype == np.uint8, (mode, fmt, copy)
        assert stored.ndim == 2 or stored.shape[2] in (3, 4), (mode, fmt, stored.shape)


# ----------------------------------------------------------------------------------------------------
# the commands


@FUZZ
@given(scenes=st.integers(-1, 2), views=st.integers(-1, 3), seed=st.integers(-2, 3), size=st.integers(-4, 40),
       photo=st.sampled_from([None, "missing", "*.nothing"]))
def test_synth_options(tmp_path_factory, capsys, scenes, views, seed, size, photo):
    out = tmp_path_factory.mktemp("synth") / "out"
    argv = ["synth", "-o", str(out), "--scenes", str(scenes), "--views", str(views), "--seed", str(seed),
            "--size", str(size)] + (["--photo-dir", photo] if photo else [])
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert not out.exists()
    else:
        assert len(list(out.iterdir())) == scenes


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(q.relative_to(folder)): q.read_bytes() for q in sorted(folder.rglob("*")) if q.is_file()}


@pytest.fixture(scope="module")
def convert_ws(tmp_path_factory) -> Path:
    from test_hostile import workspace

    return workspace(tmp_path_factory.mktemp("convert") / "ws", points=300)


PARTS = ["ws", "images", "0.png", "sparse", "0", "transforms.json", "points3D.ply", "new", "new.json", ".."]
SOURCES = ["ws", "ws/transforms.json", "ws/sparse/0", "ws/sparse/0/cameras.bin"]


@FUZZ
@given(src=st.sampled_from(SOURCES), parts=st.lists(st.sampled_from(PARTS), min_size=1, max_size=4),
       text=st.booleans())
def test_convert_source_and_destination_overlaps(convert_ws, capsys, monkeypatch, src, parts, text):
    """Any DST built from the names of a workspace, with --overwrite: exit 0 or 2 (one line), and every
    file the source had is still there, byte for byte, and reads as before."""
    from rayinit.io import read_scene

    root = convert_ws.parent
    monkeypatch.chdir(root)
    before, scene = files_of(convert_ws), read_scene(root / src)
    dst = os.path.join(*parts)
    rc = cli.main(["convert", src, dst, "--overwrite", *(["--text"] if text else [])])
    err = capsys.readouterr().err
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    after = files_of(convert_ws)
    assert {k: after.get(k) for k in before} == before, (src, dst)
    assert np.allclose(read_scene(root / src).cameras.R, scene.cameras.R)
    for name in set(os.listdir(root)) - {"ws"}:  # what a successful convert wrote beside the workspace
        if (root / name).is_dir():
            shutil.rmtree(root / name)
        else:
            (root / name).unlink()
    for name in set(after) - set(before):  # ... or inside it, where that is allowed
        (convert_ws / name).unlink()


@settings(FUZZ, max_examples=25)
@given(pages=st.integers(1, 40), points=st.integers(0, 3000), kind=st.sampled_from(["model", "t.json"]),
       text=st.booleans())
def test_convert_onto_a_full_filesystem(tmp_path_factory, small_disk, capsys, pages, points, kind, text):
    """convert onto a disk of 1-40 pages: exit 0 and an output that reads back, or exit 1 with one line
    naming the full disk and nothing left on it."""
    from test_hostile import workspace

    from rayinit.io import read_scene

    ws = workspace(tmp_path_factory.mktemp("full") / "ws", points=points)
    disk = small_disk(pages * 4096)
    rc = cli.main(["convert", str(ws), str(disk / kind), *(["--text"] if text else [])])
    err = capsys.readouterr().err
    if rc == 1:
        assert len(err.strip().splitlines()) == 1 and "no space left" in err and str(disk) in err, err
        assert list(disk.iterdir()) == []
    else:
        assert rc == 0, err
        back = read_scene(disk / kind)
        assert len(back) == 4 and (back.points is None if points == 0 else len(back.points) == points)


def digest(folder: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(folder.rglob("*")):
        h.update(str(p.relative_to(folder)).encode())
        if p.is_file() and not p.is_symlink():
            h.update(p.read_bytes())
    return h.hexdigest()


def run_cli(args: list[str], tmp: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "TMPDIR": str(tmp), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "rayinit.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def check_command(out: subprocess.CompletedProcess, tmp: Path, beside: Path) -> None:
    assert out.returncode in (0, 2, NO_SUPPORT), out.stderr[-3000:]  # 3: done, every pose a guess
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    if out.returncode == 2:
        assert len([x for x in out.stderr.splitlines() if "error:" in x]) == 1, out.stderr
    assert list(tmp.iterdir()) == [], list(tmp.iterdir())
    assert not [p.name for p in beside.iterdir() if p.name.startswith(".") and ".tmp" in p.name]


HOSTILE_FOLDERS = {
    "corrupt files": lambda d: [(d / "c.jpg").write_bytes(b"\xff\xd8junk"), (d / "e.png").write_bytes(b"")],
    "symlink loop": lambda d: os.symlink(d / "loop.png", d / "loop.png"),
    "tiny and uniform": lambda d: [Image.new("RGB", (8, 8)).save(d / "black.png"),
                                   Image.new("RGB", (64, 48), (9, 9, 9)).save(d / "grey.png")],
    "duplicate": lambda d: (d / "dup.png").write_bytes((d / "a0.png").read_bytes()),
    "non-latin and spaced names": lambda d: [(d / "a1.png").rename(d / "写真 1.png")],
    "hidden and folders": lambda d: [(d / ".hidden.png").write_bytes(b"x"), (d / "sub.png").mkdir()],
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(HOSTILE_FOLDERS))
def test_run_on_hostile_folders(tmp_path, tiny_model, case):
    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        Image.fromarray(np.random.default_rng(i).integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(
            d / f"a{i}.png")
    HOSTILE_FOLDERS[case](d)
    before = digest(d)
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    for extra in ([], ["--overwrite", "--text"]):
        result = run_cli(["run", str(d), "-o", str(out), "--fast", "--model", str(tiny_model), *extra],
                         tmp_path / "tmp")
        check_command(result, tmp_path / "tmp", tmp_path)
        assert digest(d) == before
        if result.returncode == 2:
            assert (out / "mine.txt").read_text() == "keep"


STAGES = ["[images]", "[sfm]", "[rays]", "[refine]", "[export]"]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
@pytest.mark.parametrize("stage", STAGES)
def test_signals_at_each_stage(tmp_path, tiny_model, sig, stage):
    from test_hostile import interrupt_at, start_run

    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    mode = "rays" if stage in ("[rays]", "[refine]") else "auto"
    finished = (0, NO_SUPPORT)  # done (3: every pose a tiny-model guess, outputs written)
    rc, err = interrupt_at(start_run(tmp_path, tiny_model, out, mode), stage, sig)
    assert [p.name for p in out.iterdir()] == ["old.txt"] or rc in finished, err
    leftovers = [*(tmp_path / "tmp").iterdir(), *(p for p in tmp_path.iterdir() if p.name.startswith(".out"))]
    if sig == signal.SIGKILL:
        proc = start_run(tmp_path, tiny_model, out)
        err = proc.communicate(timeout=600)[1]
        assert proc.returncode in finished, err
        assert all(str(p) in err or p.name in err for p in leftovers), (leftovers, err)
    elif rc not in finished:  # the signal came before the run ended
        assert rc == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig], err
        assert "Traceback" not in err and len(err.strip().splitlines()[-1].split(": ")) == 2
    assert list((tmp_path / "tmp").iterdir()) == []
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")]


@pytest.mark.slow
def test_convert_on_damaged_inputs(tmp_path):
    base = colmap_model(tmp_path / "base")
    (tmp_path / "tmp").mkdir()
    for k, folder in enumerate(damaged_models(base, tmp_path / "cases", 20, seed=2)):
        before = digest(folder)
        result = run_cli(["convert", str(folder), str(tmp_path / f"out{k}.json")], tmp_path / "tmp")
        check_command(result, tmp_path / "tmp", tmp_path)
        assert digest(folder) == before
