"""Chance matches and the same view are not support (rayinit.verification.screen_pairs and the guided
level's test): the a-contrario number, the verdicts, and whole runs on noise, unrelated photos and
re-encodings of one photo."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rayinit import cli, verification
from rayinit.stages.export import confidence
from rayinit.stages.sfm import features

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
RULE = verification.SCREENING


def test_log10_nfa_is_the_orsa_number():
    n, k, p, s = 40, 20, 0.05, 7
    expected = math.log10((n - s) * math.comb(n, k) * math.comb(k, s) * p ** (k - s))
    assert verification.log10_nfa(n, k, p, s) == pytest.approx(expected, abs=1e-9)
    assert verification.log10_nfa(40, 7, 0.05, 7) == math.inf  # no inlier beyond the sample


def _uniform_pair(rng, n: int, size=(640, 480)) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(0, 1, (n, 2)) * size, rng.uniform(0, 1, (n, 2)) * size


def test_random_matches_never_pass_and_real_geometry_does():
    """Matches thrown at random over 640 x 480: three times the share that falls in a 4 px band by chance
    is no support; 100 matches spread over the image with 90 on their lines are; the same counts
    bunched in a 16 x 16 px corner are not (the band covers most of so small a region)."""
    size = np.array([640.0, 480.0])
    band = 2 * 4 * math.hypot(*size) / size.prod()  # the share of a random match inside a 4 px band
    for n in (30, 300, 3000):
        k = int(round(3 * band * n)) + 8  # three times what chance gives, and the sample
        assert verification.pair_verdict(RULE, n, k, "UNCALIBRATED", size, size, size, size, 0.1) == "chance"
    spread = size * 0.8
    assert verification.pair_verdict(RULE, 100, 90, "UNCALIBRATED", size, size, spread, spread, 0.1) is None
    corner = np.array([16.0, 16.0])
    verdict = verification.pair_verdict(RULE, 100, 90, "UNCALIBRATED", size, size, corner, corner, 0.1)
    assert verdict == "chance"


def test_matches_that_do_not_move_are_the_same_view():
    size = np.array([640.0, 480.0])
    assert verification.pair_verdict(RULE, 500, 500, "PLANAR_OR_PANORAMIC", size, size, size, size,
                                 0.0004) == "same view"
    assert verification.pair_verdict(RULE, 500, 500, "PLANAR_OR_PANORAMIC", size, size, size, size,
                                     0.05) is None


def _run(folder: Path, out: Path, capsys, *extra: str) -> tuple[int, dict]:
    code = cli.main(["run", str(folder), "-o", str(out), "-q", *extra])
    capsys.readouterr()
    return code, json.loads((out / "report.json").read_text())


def _levels(report: dict) -> list[str]:
    return [r["confidence"]["level"] for r in report["images"]]


def test_noise_images_are_never_support(tmp_path, capsys):
    """Three images of random noise (640 x 480): the learned matcher proposes a few dozen matches bunched
    at the borders, most of which some fundamental matrix explains; with the default set-up they are no
    pair's support, no pose is sfm, refined or guided, and the run exits 3."""
    folder = tmp_path / "noise"
    folder.mkdir()
    for i in range(3):
        noise = np.random.default_rng(i).integers(0, 255, (480, 640, 3), dtype=np.uint8)
        Image.fromarray(noise).save(folder / f"n{i}.jpg", quality=90)
    code, report = _run(folder, tmp_path / "out", capsys)
    assert report["options"]["features"] == features.DEFAULT == "cascade-sift"
    assert report["sfm"]["first"]["kept"] is False  # SIFT poses none: the learned cascade ran
    assert code == confidence.NO_SUPPORT and set(_levels(report)) == {"unsupported"}, _levels(report)


def test_photos_of_different_objects_are_never_support(tmp_path, capsys):
    if not SHARED.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    folder = tmp_path / "mixed"
    folder.mkdir()
    for name, src in (("a.jpg", "fox/images/0001.jpg"), ("b.jpg", "ethiopian_head/images/DSC_0007.jpg"),
                      ("c.jpg", "inthewild/robot/images/robot_00.jpg")):
        (folder / name).symlink_to(SHARED / src)
    for features_name in ("xfeat-lighterglue", "sift"):
        code, report = _run(folder, tmp_path / features_name, capsys, "--features", features_name)
        assert code == confidence.NO_SUPPORT and set(_levels(report)) == {"unsupported"}, features_name


def test_re_encodings_of_one_photo_are_named_the_same_view(tmp_path, capsys):
    """Four encodings of one photo (JPEG at two qualities, PNG, a smaller JPEG): every pair is the same
    view, named in one warning (report.json too); no pose is sfm or refined; exit 3."""
    if not SHARED.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    folder = tmp_path / "copies"
    folder.mkdir()
    with Image.open(SHARED / "fox" / "images" / "0030.jpg") as im:
        im.save(folder / "a.jpg", quality=92)
        im.save(folder / "b.jpg", quality=70)
        im.save(folder / "c.png")
        im.resize((405, 720)).save(folder / "d.jpg", quality=85)
    code, report = _run(folder, tmp_path / "out", capsys)
    assert code == confidence.NO_SUPPORT and set(_levels(report)) == {"unsupported"}
    same = report["sfm"]["pairs_not_support"]["same_view"]
    assert len(same) == 6, same
    assert any(w.startswith("6 pair(s) of images show the same view") for w in report["warnings"])
