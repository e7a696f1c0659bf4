"""Loading and validating image folders (rayinit.stages.images): every bad-input rule, on generated files."""

import json

import numpy as np
import pytest
from PIL import Image, ImageOps

from rayinit.stages import images

CONF = images.confs["default"]


def textured(w: int, h: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def save(path, array, **kwargs):
    Image.fromarray(array).save(path, **kwargs)
    return path


def folder(tmp_path, n=3, w=64, h=48):
    d = tmp_path / "in"
    d.mkdir()
    for i in range(n):
        save(d / f"im{i}.png", textured(w, h, i))
    return d


def test_loads_sorted_and_links_unchanged_files(tmp_path):
    d = folder(tmp_path)
    (d / "notes.txt").write_text("not an image")
    (d / ".hidden.png").write_bytes(b"")
    (d / "sub").mkdir()
    s = images.main(CONF, d, tmp_path / "work")
    assert s.names == ["im0.png", "im1.png", "im2.png"]
    assert all(im.work.is_symlink() and im.size == (64, 48) == im.work_size for im in s)
    assert np.allclose(s[0].scale, 1) and s.boxes is None and not s.skipped


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"), ("empty", "no images"), ("one", "one image"), ("file", "not a folder"),
])
def test_folder_errors(tmp_path, case, message):
    d = tmp_path / "in"
    if case != "missing":
        d.mkdir()
    if case == "one":
        save(d / "a.jpg", textured(32, 32))
    if case == "file":
        d = save(tmp_path / "x.png", textured(8, 8))
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        images.main(CONF, d, tmp_path / "work")


def test_corrupt_and_duplicates_are_skipped_with_a_reason(tmp_path):
    d = folder(tmp_path)
    good = (d / "im1.png").read_bytes()
    (d / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    (d / "truncated.png").write_bytes(good[: len(good) // 2])
    (d / "zz_copy.png").write_bytes(good)
    s = images.main(CONF, d, tmp_path / "work")
    assert s.names == ["im0.png", "im1.png", "im2.png"]
    reasons = {x["name"]: x["reason"] for x in s.skipped}
    assert set(reasons) == {"broken.jpg", "truncated.png", "zz_copy.png"}
    assert "unreadable" in reasons["broken.jpg"] and "unreadable" in reasons["truncated.png"]
    assert reasons["zz_copy.png"] == "identical to im1.png"
    assert len(s.warnings) == 3


def test_too_few_good_images(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    save(d / "a.png", textured(16, 16))
    (d / "b.png").write_bytes((d / "a.png").read_bytes())
    (d / "c.jpg").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"only 1 usable image\(s\) of 3"):
        images.main(CONF, d, tmp_path / "work")


def test_grayscale_rgba_16bit_and_palette(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    save(d / "a_gray.png", textured(40, 30)[..., 0])
    rgba = np.concatenate([textured(40, 30, 1), np.full((30, 40, 1), 0, np.uint8)], axis=2)
    save(d / "b_rgba.png", rgba)
    Image.fromarray(textured(40, 30, 2)[..., 0].astype(np.uint16) * 257).save(d / "c_16bit.png")
    Image.fromarray(textured(40, 30, 3)).convert("P").save(d / "d_palette.png")
    s = images.main(CONF, d, tmp_path / "work")
    assert len(s) == 4
    for im in s:
        with Image.open(im.work) as w:
            assert w.mode in ("RGB", "L") and w.size == (40, 30)
    with Image.open(s[1].work) as w:  # fully transparent -> composited on white
        assert np.asarray(w).min() == 255


def test_large_images_are_downscaled_and_mixed_sizes_kept(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    save(d / "big.jpg", textured(3000, 2000), quality=80)
    save(d / "small.png", textured(640, 480))
    s = images.main({**CONF, "max_size": 1600}, d, tmp_path / "work")
    big, small = s
    assert big.size == (3000, 2000) and big.work_size == (1600, 1067)
    assert np.allclose(big.scale, [3000 / 1600, 2000 / 1067])
    with Image.open(big.work) as w:
        assert w.size == (1600, 1067)
    assert small.work_size == small.size == (640, 480)


def exif_jpeg(path, array, orientation):
    img = Image.fromarray(array)
    exif = img.getexif()
    exif[images.EXIF_ORIENTATION] = orientation
    img.save(path, exif=exif.tobytes(), quality=95)
    return path


@pytest.mark.parametrize("orientation", [1, 2, 3, 4, 5, 6, 7, 8])
def test_exif_orientation_points_match_pil(tmp_path, orientation):
    """orient_points maps stored pixels where ImageOps.exif_transpose moves them (pixel edges exact)."""
    W, H = 50, 30
    stored = np.zeros((H, W), np.uint8)
    stored[4, 7] = 255  # pixel centre (7.5, 4.5) in stored coordinates
    img = Image.fromarray(stored)
    exif = img.getexif()
    exif[images.EXIF_ORIENTATION] = orientation
    img.info["exif"] = exif.tobytes()
    up = np.asarray(ImageOps.exif_transpose(img))
    r, c = np.argwhere(up == 255)[0]
    assert np.allclose(images.orient_points([[7.5, 4.5]], orientation, (W, H)), [[c + 0.5, r + 0.5]])
    box = images.orient_box(np.array([0.0, 0.0, W, H]), orientation, (W, H))
    assert np.allclose(box, [0, 0, up.shape[1], up.shape[0]])


def test_exif_rotated_photo_is_upright_and_boxes_follow(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    a = textured(60, 40)
    exif_jpeg(d / "a.jpg", a, 6)  # stored 60 x 40, shown 40 x 60
    save(d / "b.jpg", textured(60, 40, 1))
    (tmp_path / "boxes.json").write_text(json.dumps([[10, 5, 30, 25], [0, 0, 60, 40]]))
    s = images.main(CONF, d, tmp_path / "work", bboxes=tmp_path / "boxes.json")
    rot, plain = s
    assert rot.orientation == 6 and rot.size == (40, 60) and rot.work.suffix == ".png"
    with Image.open(rot.work) as w:
        assert w.size == (40, 60)
        assert np.abs(np.asarray(w, np.float64) - np.asarray(ImageOps.exif_transpose(Image.open(rot.source)),
                                                               np.float64)).max() < 1
    # stored box x 10..30, y 5..25 -> upright: x' = H - y in 15..35, y' = x in 10..30
    assert np.allclose(rot.box, [15, 10, 35, 30])
    assert np.allclose(plain.box, [0, 0, 60, 40]) and plain.orientation == 1


def test_bbox_file_errors(tmp_path):
    d = folder(tmp_path)
    bad = tmp_path / "b.json"
    bad.write_text(json.dumps([[0, 0, 10, 10]] * 2))
    with pytest.raises(ValueError, match="has 2 boxes but the folder has 3 images"):
        images.main(CONF, d, tmp_path / "work", bboxes=bad)
    bad.write_text(json.dumps([[0, 0, 10, 10], [5, 5, 1, 1], [0, 0, 3, 3]]))
    with pytest.raises(ValueError, match=r"box 1 \(im1.png\)"):
        images.main(CONF, d, tmp_path / "work2", bboxes=bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON"):
        images.main(CONF, d, tmp_path / "work3", bboxes=bad)
    with pytest.raises(FileNotFoundError):
        images.main(CONF, d, tmp_path / "work4", bboxes=tmp_path / "missing.json")
    bad.write_text(json.dumps({"im0.png": [0, 0, 10, 10], "im1.png": [1, 1, 9, 9], "im2.png": [2, 2, 8, 8]}))
    s = images.main(CONF, d, tmp_path / "work5", bboxes=bad)
    assert np.allclose(s[1].box, [1, 1, 9, 9])


def test_boxes_skip_with_corrupt_files_and_scale_with_downscaling(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    save(d / "a.png", textured(400, 200))
    (d / "b.png").write_bytes(b"junk")
    save(d / "c.png", textured(400, 200, 2))
    boxes = tmp_path / "b.json"
    boxes.write_text(json.dumps([[100, 50, 300, 150], [0, 0, 1, 1], [0, 0, 200, 100]]))
    s = images.main({**CONF, "max_size": 200}, d, tmp_path / "work", bboxes=boxes)
    assert s.names == ["a.png", "c.png"]
    assert np.allclose(s[0].box, [50, 25, 150, 75]) and np.allclose(s[1].box, [0, 0, 100, 50])


def test_masks_give_boxes_in_either_frame(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    m = tmp_path / "masks"
    m.mkdir()
    exif_jpeg(d / "a.jpg", textured(60, 40), 6)
    save(d / "b.png", textured(60, 40, 1))
    save(d / "c.png", textured(60, 40, 2))
    stored = np.zeros((40, 60), np.uint8)
    stored[5:25, 10:30] = 255
    save(m / "a.png", stored)  # stored frame, as the image file
    save(m / "b.png", stored)
    s = images.main(CONF, d, tmp_path / "work", masks=m)
    assert np.allclose(s[0].box, [15, 10, 35, 30]) and np.allclose(s[1].box, [10, 5, 30, 25])
    assert s[2].box is None and any("no mask for c.png" in w for w in s.warnings)
    save(m / "c.png", np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="mask .* is 10 x 10"):
        images.main(CONF, d, tmp_path / "work2", masks=m)
    with pytest.raises(ValueError, match="not both"):
        images.main(CONF, d, tmp_path / "work3", masks=m, bboxes=tmp_path / "x.json")
