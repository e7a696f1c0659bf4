"""Real data: the cameras each reader returns agree with the images (SIFT epipolar distances), also after a
round trip through a COLMAP model and transforms.json, and a deliberately wrong convention does not.

Pairs: for 3 views spread over the sequence, the view whose optical axis is closest to 10 deg away.
Matches: SIFT (2000 features) + ratio 0.75 + mutual check, then RANSAC fundamental (1 px) to drop
mismatches; the median symmetric epipolar distance of the *cameras'* F over the inliers is measured.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from rayinit import conventions as C
from rayinit.epipolar import epipolar_errors, opencv_sift_matches
from rayinit.io import read_colmap, read_scene, read_transforms, write_colmap, write_transforms
from rayinit.io.colmap import default_image_root
from rayinit.scene import Cameras, Scene

MAX_FEATURES = 2000
GOOD_PX = 2.0
FLIPPED_PX = 5.0


def neighbour_pairs(scene: Scene, k: int = 3, target_deg: float = 10.0) -> list[tuple[int, int]]:
    """k pairs (i, j): i spread over the sequence, j the view whose axis is closest to target_deg from i's."""
    axes = scene.cameras.R[:, 2, :]  # optical axes (world), world-to-camera OpenCV
    pairs = []
    for i in np.linspace(0, len(scene) - 1, k + 2)[1:-1].astype(int):
        angle = np.degrees(np.arccos(np.clip(axes @ axes[i], -1.0, 1.0)))
        angle[i] = np.inf
        pairs.append((int(i), int(np.argmin(np.abs(angle - target_deg)))))
    return pairs


def with_poses(scene: Scene, R: np.ndarray, t: np.ndarray) -> Scene:
    c = scene.cameras
    return Scene(Cameras(R, t, c.K, c.sizes, c.dist, c.models), scene.images)


def medians(scene: Scene, pairs, matches) -> list[float]:
    return [float(np.median(epipolar_errors(scene, i, j, matches=m))) for (i, j), m in zip(pairs, matches,
                                                                                           strict=True)]


def pooled(scene: Scene, pairs, matches) -> float:
    return float(np.median(np.concatenate([epipolar_errors(scene, i, j, matches=m)
                                           for (i, j), m in zip(pairs, matches, strict=True)])))


def through_colmap_and_back(scene: Scene, tmp: Path) -> Scene:
    """Scene -> COLMAP binary model (checked with pycolmap itself) -> Scene -> transforms.json -> Scene."""
    root = default_image_root(scene)
    write_colmap(scene, tmp / "model", image_root=root)
    rec = pycolmap.Reconstruction(str(tmp / "model"))
    assert rec.num_images() == len(scene)
    im = rec.find_image_with_name(Path(scene.images[0]).relative_to(root).as_posix())
    w2c = C.to_homogeneous(scene.cameras.R[0], scene.cameras.t[0])[0, :3]
    assert np.abs(im.cam_from_world().matrix() - w2c).max() < 1e-9
    from_colmap = read_colmap(tmp / "model", image_root=root)
    write_transforms(from_colmap, tmp / "transforms.json")
    back = read_transforms(tmp / "transforms.json")
    for name in ("R", "t", "dist"):
        assert np.abs(getattr(back.cameras, name) - getattr(scene.cameras, name)).max() < 1e-9, name
    assert np.abs(back.cameras.K - scene.cameras.K).max() < 1e-3  # skew below 1e-3 px is dropped
    assert [p.resolve() for p in back.images] == [Path(p).resolve() for p in scene.images]
    return back


def check(scene: Scene, flipped: Scene, tmp: Path, label: str) -> None:
    pairs = neighbour_pairs(scene)
    matches = [opencv_sift_matches(scene.images[i], scene.images[j], max_features=MAX_FEATURES)
               for i, j in pairs]
    assert all(len(m[0]) >= 30 for m in matches), [len(m[0]) for m in matches]
    good = medians(scene, pairs, matches)
    back = medians(through_colmap_and_back(scene, tmp), pairs, matches)
    bad, bad_pooled = medians(flipped, pairs, matches), pooled(flipped, pairs, matches)
    print(f"{label}: pairs {pairs}; median px correct {np.round(good, 3)}, after COLMAP round trip "
          f"{np.round(back, 3)}, flipped {np.round(bad, 2)} (pooled {bad_pooled:.2f})")
    assert max(good) < GOOD_PX and max(back) < GOOD_PX
    assert np.allclose(good, back, atol=1e-3)  # identical up to the dropped (tiny) skew of dtu_scan24
    assert bad_pooled > FLIPPED_PX and min(bad) > 2 * max(good)


def test_fox_transforms_opencv_distortion(shared_data, tmp_path):
    """instant-ngp transforms.json with OPENCV distortion; flip: its OpenGL c2w read as OpenCV c2w."""
    scene = read_scene(shared_data / "fox")
    assert scene.cameras.models[0] == "OPENCV" and np.any(scene.cameras.dist != 0)
    c2w = C.to_opengl_c2w(scene.cameras.R, scene.cameras.t)
    R_wrong = np.transpose(c2w[:, :3, :3], (0, 2, 1))  # deliberately skips the OpenGL -> OpenCV axis flip
    flipped = with_poses(scene, R_wrong, C.world_to_camera_from_centers(R_wrong, c2w[:, :3, 3]))
    check(scene, flipped, tmp_path, "fox")


def test_fox_distortion_helps(shared_data):
    """The k1 k2 p1 p2 as read (OpenCV model, normalised coordinates) lower the epipolar error."""
    scene = read_scene(shared_data / "fox")
    pairs = neighbour_pairs(scene)
    matches = [opencv_sift_matches(scene.images[i], scene.images[j], max_features=MAX_FEATURES)
               for i, j in pairs]
    c = scene.cameras
    no_dist = Scene(Cameras(c.R, c.t, c.K, c.sizes, np.zeros_like(c.dist)), scene.images)
    neg_dist = Scene(Cameras(c.R, c.t, c.K, c.sizes, -c.dist), scene.images)
    errors = [pooled(s, pairs, matches) for s in (scene, no_dist, neg_dist)]
    print(f"fox pooled median px: distortion {errors[0]:.3f}, none {errors[1]:.3f}, negated {errors[2]:.3f}")
    assert errors[0] < errors[1] < errors[2]


def test_ethiopian_head_llff(shared_data, tmp_path):
    """LLFF poses_bounds.npy (500x500); flip: LLFF columns swapped (down/right exchanged, back negated)."""
    folder = shared_data / "ethiopian_head"
    scene = read_scene(folder)
    assert tuple(scene.cameras.sizes[0]) == (500, 500) and scene.masks is not None
    rows = np.load(folder / "poses_bounds.npy")
    mats = rows[:, :15].reshape(-1, 3, 5).copy()
    mats[:, :, [0, 1]] = mats[:, :, [1, 0]]
    mats[:, :, 2] *= -1  # keeps a proper rotation: reads the LLFF block as if it were OpenCV c2w columns
    R, t, *_ = C.from_llff(np.concatenate([mats.reshape(-1, 15), rows[:, 15:]], axis=1), scene.cameras.sizes)
    check(scene, with_poses(scene, R, t), tmp_path, "ethiopian_head")


def test_train_real_dtu_scan24(shared_data, tmp_path):
    """cameras.json (OpenCV world-to-camera); flip: R transposed (camera-to-world rotation read as w2c)."""
    path = shared_data / "train_real" / "dtu_scan24"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    scene = read_scene(path)
    flipped = with_poses(scene, np.transpose(scene.cameras.R, (0, 2, 1)), scene.cameras.t)
    check(scene, flipped, tmp_path, "dtu_scan24")
