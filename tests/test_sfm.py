"""SfM stage (rayinit.sfm) on real photos: fox registers fully and matches the known poses; a
wide-baseline turntable triple gives no trusted model."""

import time
from pathlib import Path

import numpy as np
import pytest

from rayinit import images, run, sfm
from rayinit.io import read_scene, read_transforms
from rayinit.metrics import evaluate_cameras

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FOX8 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg", "0025.jpg", "0026.jpg", "0027.jpg"]
HEAD3 = ["DSC_0010.jpg", "DSC_0030.jpg", "DSC_0050.jpg"]  # ~125 and ~60 degrees apart on a turntable


def subset(tmp_path: Path, scene: str, names: list[str]) -> Path:
    if not (SHARED / scene).is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    d = tmp_path / "in"
    d.mkdir()
    for name in names:
        (d / name).symlink_to(SHARED / scene / "images" / name)
    return d


def test_fox_auto_mode_registers_all_by_sfm(tmp_path):
    """8 neighbouring fox views, default settings: SfM registers every image, rotation@15 = 100% (and
    @5) against the known COLMAP poses, centres within 5% of the scene scale."""
    d = subset(tmp_path, "fox", FOX8)
    t0 = time.perf_counter()
    report = run.main(d, tmp_path / "out", mode="auto")
    seconds = time.perf_counter() - t0
    assert [r["source"] for r in report["images"]] == ["sfm"] * 8
    assert "predict" not in report["timings"] and "refine" not in report["timings"]
    out = read_transforms(tmp_path / "out" / "transforms.json")
    gt = read_scene(SHARED / "fox" / "transforms.json")
    gt = gt.subset([gt.names.index(n) for n in out.names])
    m = evaluate_cameras(out.cameras.R, out.cameras.t, gt.cameras.R, gt.cameras.t)
    print(f"fox auto: rot@15 {m['rot@15']:.2f}, rot@5 {m['rot@5']:.2f}, median rotation error "
          f"{np.median(m['rot_errors']):.2f} deg, cc@0.05 {m['cc@0.05']:.2f}, {seconds:.1f} s "
          f"(sfm {report['timings']['sfm']:.1f} s)")
    assert m["rot@15"] == 1.0 and m["rot@5"] == 1.0 and m["cc@0.05"] == 1.0
    assert all(r["observations"] > 200 and r["reprojection_error_px"] < 1.5 for r in report["images"])
    # SfM intrinsics are close to the known ones (focal within 5%)
    assert np.allclose(out.cameras.K[:, 0, 0], gt.cameras.K[:, 0, 0], rtol=0.05)


def test_turntable_triple_gives_no_trusted_model(tmp_path):
    """Three views 60-125 degrees apart on a turntable: the mapper may register them on the static
    background with a handful of points; the trust rule rejects that, and --mode sfm fails clearly."""
    d = subset(tmp_path, "ethiopian_head", HEAD3)
    image_set = images.main(images.confs["default"], d, tmp_path / "work")
    result = sfm.main(sfm.confs["default"], image_set, tmp_path / "sfm")
    assert result.reconstruction is None and result.n_registered == 0 and not result.complete
    assert result.database.is_file()
    with pytest.raises(run.RunError, match="SfM built no usable model"):
        run.main(d, tmp_path / "out", mode="sfm")
    assert not (tmp_path / "out").exists()
