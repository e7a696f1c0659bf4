"""CO3DDataset on a tiny fixture in CO3D's own format (tests/co3d_fixture.py), v2 and v1 intrinsics."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
import torch
from co3d_fixture import axes_point, project, write_co3d_fixture

from rayinit.data.co3d import (
    SEEN_CATEGORIES,
    UNSEEN_CATEGORIES,
    CO3DDataset,
    read_category,
    resolve_categories,
    to_isotropic_ndc,
)
from rayinit.data.crops import CropConfig, full_to_crop
from rayinit.geometry import SceneSimilarity, cameras_to_rays, normalize_scene

CROP = CropConfig(size=112)


@pytest.fixture(scope="module", params=[2, 1], ids=["v2-ndc_isotropic", "v1-ndc_norm_image_bounds"])
def co3d(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"co3d_v{request.param}")
    return root, write_co3d_fixture(root, version=request.param), request.param


def test_category_lists():
    assert len(SEEN_CATEGORIES) == 41 and len(UNSEEN_CATEGORIES) == 10
    assert not set(SEEN_CATEGORIES) & set(UNSEEN_CATEGORIES)
    assert len(resolve_categories("all")) == 51
    assert resolve_categories(["seen", "ball"]) == sorted((*SEEN_CATEGORIES, "ball"))
    assert "hydrant" in SEEN_CATEGORIES and "skateboard" in UNSEEN_CATEGORIES


def test_ndc_formats():
    # a 200 x 100 image: isotropic rescale 50 px on both axes; norm-image-bounds 100 px (x), 50 px (y)
    f, p = to_isotropic_ndc([[2.0, 4.0]], [[0.5, -0.5]], [[200, 100]], "ndc_norm_image_bounds")
    np.testing.assert_allclose(f, [[4.0, 4.0]])
    np.testing.assert_allclose(p, [[1.0, -0.5]])
    f, p = to_isotropic_ndc([[2.0, 4.0]], [[0.5, -0.5]], [[200, 100]], "ndc_isotropic")
    np.testing.assert_allclose(f, [[2.0, 4.0]])
    with pytest.raises(ValueError, match="intrinsics_format"):
        to_isotropic_ndc([[1.0, 1.0]], [[0.0, 0.0]], [[10, 10]], "screen")


def test_fixture_is_co3d_format(co3d):
    root, _, version = co3d
    with gzip.open(root / "apple" / "frame_annotations.jgz", "rt") as f:
        frames = json.load(f)
    fr = frames[0]
    assert {"sequence_name", "frame_number", "image", "mask", "viewpoint"} <= set(fr)
    assert set(fr["viewpoint"]) == {"R", "T", "focal_length", "principal_point", "intrinsics_format"}
    assert (root / fr["image"]["path"]).is_file() and (root / fr["mask"]["path"]).is_file()
    lists = "set_lists/set_lists_fewview_dev.json" if version == 2 else "set_lists.json"
    assert (root / "apple" / lists).is_file()


def test_cameras_round_trip(co3d):
    root, truth, _ = co3d
    for category in ("apple", "ball"):
        seqs = read_category(root, category, split="train")
        assert len(seqs) == 1  # the low-quality train sequence is dropped
        seq = seqs[0]
        exact = truth[f"{category}/{seq.name}"]
        np.testing.assert_array_equal(seq.frame_numbers, exact["frame_numbers"])
        cams, ref = seq.cameras, exact["cameras"]
        np.testing.assert_array_equal(cams.sizes, ref.sizes)
        np.testing.assert_allclose(cams.R, ref.R, atol=1e-12)
        np.testing.assert_allclose(cams.t, ref.t, atol=1e-12)
        np.testing.assert_allclose(cams.K, ref.K, atol=1e-9)
        assert cams.sizes[0, 0] != cams.sizes[0, 1]
    test = read_category(root, "apple", split="test")
    assert [truth[f"apple/{s.name}"]["split"] for s in test] == ["test"]
    assert len(read_category(root, "apple", split="train", min_quality=None)) == 2


def test_sample_rays_match_exact_cameras(co3d):
    root, truth, _ = co3d
    ds = CO3DDataset(root, categories=["apple", "ball"], split="train", n_views=(2, 5), crop=CROP, grid=8)
    assert len(ds) == 2 and ds.augment
    for index in range(len(ds)):
        s = ds[index]
        n = len(s["valid"])
        assert 2 <= n <= 5 == ds.n_views[1] and n == ds.num_views(index)
        assert 0 not in s["view_ids"].tolist()  # frame 0 has an empty mask: never drawn while others remain
        ref = truth[s["scene"]]["cameras"].subset(s["view_ids"].numpy())
        R_n, t_n, _ = normalize_scene(torch.as_tensor(ref.R), torch.as_tensor(ref.t))
        rays = cameras_to_rays(R_n, t_n, torch.as_tensor(ref.K), s["crop_boxes"].double(), 8)
        assert (s["rays"].double() - rays).abs().max() < 1e-5
        np.testing.assert_allclose(s["K"].numpy(), ref.K, rtol=1e-6)
        assert s["images"].shape == (n, 3, 112, 112) and s["category"] == s["scene"].split("/")[0]


def test_marker_reprojection(co3d):
    """The known 3D point, projected by the loaded cameras, lands on the painted marker: in the full
    JPEG and in the normalised sample's crop."""
    root, truth, _ = co3d
    seq = read_category(root, "ball", split="test")[0]
    exact = truth[f"ball/{seq.name}"]
    X = exact["marker"]
    np.testing.assert_allclose(X, axes_point(seq.cameras), atol=1e-9)
    from rayinit.data.scene_dataset import load_rgb

    for i, p in enumerate(project(seq.cameras, X)):
        image = load_rgb(root / seq.images[i]).mean(-1)
        assert np.linalg.norm(_centroid(image, p, 2.5) - p) < 0.1
    ds = CO3DDataset(root, categories="ball", split="test", n_views=4, crop=CROP, grid=8, augment=False)
    s = ds[0]
    sim = SceneSimilarity(*(s[k].double() for k in ("norm_scale", "norm_rotation", "norm_translation")))
    X_n = sim.apply(torch.as_tensor(X)).numpy()
    cams_n = type(seq.cameras)(s["R"].double().numpy(), s["t"].double().numpy(), s["K"].double().numpy(),
                               s["image_sizes"].numpy())
    scale = CROP.size / (s["crop_boxes"][:, 2] - s["crop_boxes"][:, 0]).numpy()
    for j, p in enumerate(project(cams_n, X_n)):
        q = full_to_crop(p, s["crop_boxes"][j].numpy(), CROP.size)
        crop = (s["images"][j].mean(0).numpy() + 1) * 127.5
        err = np.linalg.norm(_centroid(crop, q, 2.5 * scale[j]) - q)
        assert err < 0.1 * scale[j], (j, err, scale[j])


def _centroid(image: np.ndarray, p: np.ndarray, radius: float) -> np.ndarray:
    """Intensity centroid (pixel-centre coordinates) in a disc of ``radius`` around p, re-centred twice."""
    yy, xx = np.mgrid[0:image.shape[0], 0:image.shape[1]] + 0.5
    c = np.asarray(p, np.float64)
    for _ in range(3):
        w = image * (((xx - c[0]) ** 2 + (yy - c[1]) ** 2) <= radius**2)
        c = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
    return c


def test_determinism_and_eval_crops(co3d):
    root, _, _ = co3d
    a = CO3DDataset(root, categories="ball", split="train", n_views=(2, 5), seed=3, crop=CROP, grid=8)
    b = CO3DDataset(root, categories="ball", split="train", n_views=(2, 5), seed=3, crop=CROP, grid=8)
    for key in ("images", "rays", "crop_boxes", "view_ids"):
        assert torch.equal(a[0][key], b[0][key])
    e = CO3DDataset(root, categories="ball", split="train", n_views=3, crop=CROP, grid=8, augment=False)
    s = e[0]
    box = s["crop_boxes"][0]
    assert torch.isclose(box[2] - box[0], box[3] - box[1])  # square
    with pytest.raises(ValueError, match="no CO3D sequence"):
        CO3DDataset(root, categories="ball", split="train", n_views=(9, 9))
