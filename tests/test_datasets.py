"""Crops, samples, datasets and batching (rayinit.data.{crops, scene_dataset, synthetic_dataset, collate})."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from rayinit.data.collate import NViewBatchSampler, pad_collate, worker_init
from rayinit.data.crops import (
    CropConfig,
    bbox_from_mask,
    center_square,
    choose_box,
    crop_image,
    full_to_crop,
    normalize_image,
    square_box,
)
from rayinit.data.scene_dataset import SceneFolderDataset, make_sample
from rayinit.data.synthetic import synthesize
from rayinit.data.synthetic_dataset import SyntheticDataset
from rayinit.geometry import SceneSimilarity, cameras_to_rays, normalize_scene
from rayinit.io import write_transforms
from rayinit.scene import Scene

SMALL = CropConfig(size=64)
GRID = 8


def _blob(h: int, w: int, p: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    return 255.0 * np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * sigma**2))


def _centroid(image: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[0:image.shape[0], 0:image.shape[1]] + 0.5
    return np.array([(image * xx).sum(), (image * yy).sum()]) / image.sum()


def _similarity(s: dict) -> SceneSimilarity:
    return SceneSimilarity(*(s[k].double() for k in ("norm_scale", "norm_rotation", "norm_translation")))


def _check_normalised(s: dict) -> None:
    """The paper's scene normalisation: camera 0 has R = I and |t| = 1; the origin is nearest (LS) to all
    optical axes."""
    R, t = s["R"].double(), s["t"].double()
    assert torch.allclose(R[0], torch.eye(3, dtype=R.dtype), atol=1e-5)
    assert abs(t[0].norm().item() - 1) < 1e-5
    c = -torch.einsum("nji,nj->ni", R, t)
    P = torch.eye(3, dtype=R.dtype) - R[:, 2, :, None] * R[:, 2, None, :]
    A, b = P.sum(0), torch.einsum("nij,nj->i", P, c)
    ev = torch.linalg.eigvalsh(A)
    if ev[0] > 1e-3 * ev[-1]:  # well-determined origin
        assert torch.linalg.solve(A, b).norm() < 1e-4


# ---------------------------------------------------------------- crops


def test_bbox_from_mask_and_box_choice():
    mask = np.zeros((40, 60), bool)
    mask[10:20, 5:45] = True
    np.testing.assert_array_equal(bbox_from_mask(mask), [5, 10, 45, 20])
    np.testing.assert_array_equal(bbox_from_mask(mask.astype(np.uint8) * 255), [5, 10, 45, 20])
    assert bbox_from_mask(np.zeros((4, 4), np.uint8)) is None
    assert bbox_from_mask(np.full((4, 4), 90, np.uint8)) is None  # 90/255 < 0.4
    cfg = CropConfig(scale=1.15)
    np.testing.assert_allclose(choose_box((60, 40), mask=mask, config=cfg), square_box([5, 10, 45, 20], 1.15))
    np.testing.assert_allclose(square_box([5, 10, 45, 20], 1.15), [2, -8, 48, 38])
    np.testing.assert_allclose(choose_box((60, 40), bbox=np.array([0, 0, 10, 10]), mask=mask, config=cfg),
                               [-0.75, -0.75, 10.75, 10.75])  # an explicit box wins over the mask
    np.testing.assert_allclose(choose_box((60, 40), config=cfg), center_square((60, 40)))
    np.testing.assert_allclose(center_square((60, 40)), [10, 0, 50, 40])
    np.testing.assert_allclose(choose_box((60, 40), mask=np.zeros((40, 60)), config=cfg), [10, 0, 50, 40])


def test_crop_point_lands_where_predicted():
    """A blob at full-image point p is found, in the crop, at (p - x0) S / (x1 - x0): for up- and
    down-sampling crops and boxes partly outside the image."""
    rng = np.random.default_rng(0)
    h, w = 120, 160
    for k in range(8):
        p = np.array([rng.uniform(40, 120), rng.uniform(30, 90)])
        side = [30, 60, 150, 400][k % 4] * rng.uniform(0.9, 1.1)
        centre = p + rng.uniform(-0.3, 0.3, 2) * side
        box = np.concatenate([centre - side / 2, centre + side / 2])
        size = 64 if k % 2 else 48
        crop = crop_image(np.repeat(_blob(h, w, p)[..., None], 3, axis=2), box, size)
        assert crop.shape == (size, size, 3) and crop.dtype == np.float32
        err = np.linalg.norm(_centroid(crop[..., 0]) - full_to_crop(p, box, size))
        assert err < 0.05 * max(1.0, side / size), (k, err)
    # outside the image: zeros (black); inside a constant image: the constant
    crop = crop_image(np.full((20, 10, 3), 200, np.uint8), np.array([-10.0, 0, 10, 20]), 20)
    assert np.all(crop[:, :9] == 0) and np.allclose(crop[:, 11:], 200)
    assert normalize_image(np.array([0, 255, 127.5])).tolist() == [-1.0, 1.0, 0.0]


def test_crop_jitter_is_seeded_and_bounded():
    cfg = CropConfig()
    bbox = np.array([50.0, 40.0, 150.0, 100.0])  # tight square side 100, centre (100, 70)
    rngs = [np.random.default_rng(i) for i in range(50)]
    boxes = np.stack([choose_box((200, 200), bbox, config=cfg, rng=r) for r in rngs])
    side = boxes[:, 2] - boxes[:, 0]
    assert np.allclose(side, boxes[:, 3] - boxes[:, 1]) and 110 <= side.min() and side.max() <= 120
    shift = (boxes[:, :2] + boxes[:, 2:]) / 2 - [100, 70]
    assert np.abs(shift).max() <= 7.0 + 1e-9 and np.abs(shift).max() > 3
    again = choose_box((200, 200), bbox, config=cfg, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(again, boxes[3])


# ---------------------------------------------------------------- samples


def test_cell_rays_pass_through_crop_cells():
    """Each cell's ray (normalised world) holds 3D points that project, with the exact original
    cameras, onto that cell's centre in the crop; the crops are crop_image of the renders."""
    views = synthesize(7, 4, size=96)
    s = make_sample(list(views.images), views.cameras, "t", bboxes=list(views.boxes), crop=SMALL, grid=GRID,
                    rng=np.random.default_rng(1))
    _check_normalised(s)
    sim, cams = _similarity(s), views.cameras
    rays = s["rays"].double()
    depth = torch.as_tensor(np.random.default_rng(2).uniform(0.5, 3.0, (4, GRID * GRID, 1)))
    c = -torch.einsum("nji,nj->ni", s["R"].double(), s["t"].double())
    assert torch.allclose(torch.linalg.cross(c[:, None].expand_as(rays[..., :3]), rays[..., :3], dim=-1),
                          rays[..., 3:], atol=1e-5)
    X = sim.invert(c[:, None] + depth * rays[..., :3]).numpy()  # original world
    cols, rows = np.meshgrid(np.arange(GRID), np.arange(GRID))  # cells row-major, rows are y
    ij = (np.stack([cols, rows], -1).reshape(-1, 2) + 0.5) * SMALL.size / GRID
    for v in range(4):
        x = (cams.K[v] @ (cams.R[v] @ X[v].T + cams.t[v][:, None])).T
        q = full_to_crop(x[:, :2] / x[:, 2:], s["crop_boxes"][v].double().numpy(), SMALL.size)
        np.testing.assert_allclose(q, ij, atol=1e-3)
        crop = normalize_image(crop_image(views.images[v], s["crop_boxes"][v].double().numpy(), SMALL.size))
        np.testing.assert_allclose(s["images"][v].permute(1, 2, 0).numpy(), crop, atol=1e-4)
    assert s["ndc"].shape == (4, GRID * GRID, 2) and s["images"].shape == (4, 3, 64, 64)
    assert s["images"].min() >= -1 and s["images"].max() <= 1


def test_synthetic_dataset_determinism():
    kw = dict(length=100, n_views=(2, 5), render_size=64, crop=SMALL, grid=GRID)
    a, b = SyntheticDataset(seed=5, **kw), SyntheticDataset(seed=5, **kw)
    s1, s2 = a[3], b[3]
    for key in ("images", "rays", "R", "t", "K", "crop_boxes", "ndc"):
        assert torch.equal(s1[key], s2[key]), key
    assert s1["scene"] == s2["scene"] and len(s1["valid"]) == a.num_views(3)
    assert {a.scene_seed(i) for i in range(100)}.__len__() == 100
    assert SyntheticDataset(seed=6, **kw).scene_seed(3) != a.scene_seed(3)
    a.set_epoch(1)
    assert a.scene_seed(3) != b.scene_seed(3)
    _check_normalised(s1)
    counts = np.bincount([b.num_views(i) for i in range(100)], minlength=6)
    assert counts[:2].sum() == 0 and (counts[2:] > 5).all()


def test_dataloader_workers_pad_collate():
    """num_workers=2 gives the same batches as num_workers=0, run after run; no scene twice."""
    ds = SyntheticDataset(length=8, n_views=(2, 4), seed=1, render_size=48, crop=CropConfig(size=32), grid=4)

    def run(workers: int) -> list[dict]:
        loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=workers, collate_fn=pad_collate,
                                             worker_init_fn=worker_init)
        return list(loader)

    first, second, serial = run(2), run(2), run(0)
    scenes = [sc for batch in first for sc in batch["scene"]]
    assert len(scenes) == 8 == len(set(scenes))
    for b1, b2, b0 in zip(first, second, serial, strict=True):
        for key, value in b1.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, b2[key]) and torch.equal(value, b0[key]), key
            else:
                assert value == b2[key] == b0[key]
    index = 0
    for batch in first:
        n_max = batch["valid"].shape[1]
        assert batch["images"].shape[:2] == batch["rays"].shape[:2] == (len(batch["scene"]), n_max)
        for row in range(len(batch["scene"])):
            n = ds.num_views(index)
            assert batch["valid"][row].tolist() == [True] * n + [False] * (n_max - n)
            assert not batch["images"][row, n:].any()
            assert torch.equal(batch["R"][row, n:], batch["R"][row, :1].expand(n_max - n, 3, 3))
            index += 1


def test_bucket_sampler():
    ds = SyntheticDataset(length=60, n_views=(2, 8), seed=2)
    sampler = NViewBatchSampler(ds, batch_size=4, shuffle=True, seed=0)
    batches = list(sampler)
    assert len(batches) == len(sampler)
    assert sorted(i for b in batches for i in b) == list(range(60))
    assert all(len({ds.num_views(i) for i in b}) == 1 for b in batches)
    assert batches == list(NViewBatchSampler(ds, batch_size=4, shuffle=True, seed=0))
    full = list(NViewBatchSampler(ds, batch_size=4, drop_last=True))
    assert all(len(b) == 4 for b in full)
    sampler.set_epoch(1)
    assert ds.epoch == 1 and list(sampler) != batches


def test_pad_collate_mixed_sizes():
    views = synthesize(3, 4, size=48)
    cfg = CropConfig(size=32)
    a = make_sample(list(views.images[:2]), views.cameras.subset([0, 1]), "a", bboxes=list(views.boxes[:2]),
                    crop=cfg, grid=4)
    b = make_sample(list(views.images), views.cameras, "b", bboxes=list(views.boxes), crop=cfg, grid=4)
    batch = pad_collate([a, b])
    assert batch["images"].shape == (2, 4, 3, 32, 32) and batch["rays"].shape == (2, 4, 16, 6)
    assert batch["valid"].tolist() == [[True, True, False, False], [True] * 4]
    assert batch["scene"] == ["a", "b"] and batch["norm_scale"].shape == (2,)
    assert torch.equal(batch["crop_boxes"][0, 2], a["crop_boxes"][0])


# ---------------------------------------------------------------- scene folders


def _write_synth_folder(folder, seed: int, n: int = 5, size: int = 64):
    """A transforms.json scene folder with images/, masks/ and bboxes.json (list, sorted names)."""
    views = synthesize(seed, n, size=size)
    (folder / "images").mkdir(parents=True)
    (folder / "masks").mkdir()
    images, masks = [], []
    for i in range(n):
        images.append(folder / "images" / f"{i:03d}.png")
        masks.append(folder / "masks" / f"{i:03d}.png")
        Image.fromarray(views.images[i]).save(images[-1])
        Image.fromarray(views.masks[i].astype(np.uint8) * 255).save(masks[-1])
    (folder / "bboxes.json").write_text(json.dumps(views.boxes.tolist()))
    write_transforms(Scene(views.cameras, images, masks), folder / "transforms.json")
    return views


def test_scene_folder_dataset_synthetic(tmp_path):
    truth = {f"s{k}": _write_synth_folder(tmp_path / f"s{k}", seed=20 + k) for k in range(2)}
    ds = SceneFolderDataset(tmp_path, n_views=(2, 4), repeats=3, seed=0, crop=SMALL, grid=GRID)
    assert len(ds) == 6 and [f.name for f in ds.folders] == ["s0", "s1"]
    drawn = set()
    for index in range(len(ds)):
        s = ds[index]
        views = truth[s["scene"]]
        ids = s["view_ids"].numpy()
        drawn.add((s["scene"], tuple(ids)))
        ref = views.cameras.subset(ids)
        R_n, t_n, _ = normalize_scene(torch.as_tensor(ref.R), torch.as_tensor(ref.t))
        rays = cameras_to_rays(R_n, t_n, torch.as_tensor(ref.K), s["crop_boxes"].double(), GRID)
        assert (s["rays"].double() - rays).abs().max() < 1e-5
        boxes = np.stack([square_box(views.boxes[i], SMALL.scale) for i in ids])
        np.testing.assert_allclose(s["crop_boxes"].numpy(), boxes, atol=1e-4)
        _check_normalised(s)
    assert len(drawn) == 6
    again = SceneFolderDataset(tmp_path, n_views=(2, 4), repeats=3, seed=0, crop=SMALL, grid=GRID)
    assert torch.equal(again[4]["images"], ds[4]["images"])


def test_synth_cli_folders_read_back(tmp_path):
    from rayinit import cli

    args = ["synth", "-o", str(tmp_path / "out"), "--scenes", "2", "--views", "4", "--seed", "0"]
    assert cli.main(args) == 0
    ds = SceneFolderDataset(tmp_path / "out", n_views=3, crop=SMALL, grid=GRID)
    assert len(ds) == 2
    s = ds[1]
    assert s["images"].shape == (3, 3, 64, 64)
    _check_normalised(s)
    boxes = ds.bboxes[1]
    assert boxes is not None  # bboxes.json is read, and its boxes set the crops
    expected = np.stack([square_box(boxes[i], SMALL.scale) for i in s["view_ids"].tolist()])
    np.testing.assert_allclose(s["crop_boxes"].numpy(), expected, atol=1e-4)


def test_scene_folder_fox(shared_data):
    ds = SceneFolderDataset(shared_data / "fox", n_views=3, seed=0, crop=SMALL, grid=GRID)
    s = ds[0]
    assert s["scene"] == "fox" and s["images"].shape == (3, 3, 64, 64)
    w, h = s["image_sizes"][0].tolist()
    np.testing.assert_allclose(s["crop_boxes"][0].numpy(), center_square((w, h)), atol=1e-4)  # no masks
    _check_normalised(s)
    assert torch.equal(ds[0]["rays"], s["rays"])


def test_scene_folder_train_real(shared_data):
    folder = shared_data / "train_real" / "dtu_scan24"
    if not folder.is_dir():
        pytest.skip("train_real/dtu_scan24 not present")
    ds = SceneFolderDataset(folder, n_views=4, seed=0, crop=SMALL, grid=GRID)
    s = ds[0]
    assert s["scene"] == "dtu_scan24" and len(s["valid"]) == 4
    scene = ds.scenes[0]
    i = int(s["view_ids"][0])
    mask = np.asarray(Image.open(scene.masks[i]).convert("L"))
    np.testing.assert_allclose(s["crop_boxes"][0].numpy(), square_box(bbox_from_mask(mask), 1.15), atol=1e-4)
    _check_normalised(s)
    ref = scene.cameras.subset(s["view_ids"].numpy())
    R_n, t_n, _ = normalize_scene(torch.as_tensor(ref.R), torch.as_tensor(ref.t))
    rays = cameras_to_rays(R_n, t_n, torch.as_tensor(ref.K), s["crop_boxes"].double(), GRID)
    assert (s["rays"].double() - rays).abs().max() < 1e-5
