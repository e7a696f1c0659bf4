"""Pair selection (rayinit.pairs): every pair up to the exhaustive size, sequential neighbours for
numbered frames, retrieval of the images that share features, and the features stage matching only
the chosen pairs."""

from __future__ import annotations

import itertools

import pycolmap
import pytest
import torch

from rayinit import pairs
from rayinit.stages import images, sfm
from rayinit.stages.sfm import features

CONF = {"exhaustive_up_to": 4, "retrieval": 2, "sequential": 1, "keypoints": 64, "min_cossim": 0.8}


def grouped_descriptors(groups: int, per_group: int, seed: int = 0) -> tuple[list[torch.Tensor], list[int]]:
    """Images in ``groups`` groups; images of one group see the same 64 points (noisy descriptors), other
    groups other points. Returns the descriptors and each image's group, interleaved (0, 1, 2, 0, ...)."""
    gen = torch.Generator().manual_seed(seed)
    points = [torch.randn(64, 32, generator=gen) for _ in range(groups)]
    descriptors, group = [], []
    for _ in range(per_group):
        for g in range(groups):
            descriptors.append(points[g] + 0.1 * torch.randn(64, 32, generator=gen))
            group.append(g)
    return descriptors, group


def test_numbered_in_order():
    assert pairs.numbered_in_order([f"frame_{i:05d}.jpg" for i in (3, 10, 42, 97)])
    assert pairs.numbered_in_order(["IMG_0001.JPG", "IMG_0002.JPG", "IMG_0010.JPG"])
    assert not pairs.numbered_in_order(["frame_00010.jpg", "frame_00003.jpg", "frame_00042.jpg"])
    assert not pairs.numbered_in_order(["a1.jpg", "b2.jpg", "c3.jpg"])  # no common prefix
    assert not pairs.numbered_in_order(["cat.jpg", "dog.jpg", "eel.jpg"])
    assert not pairs.numbered_in_order(["1.jpg", "2.jpg"])  # too few to call a sequence


def test_every_pair_up_to_the_exhaustive_size():
    names = [f"{c}.jpg" for c in "abcd"]
    assert pairs.select(CONF, names) == list(itertools.combinations(range(4), 2))
    with pytest.raises(ValueError, match="descriptors"):
        pairs.select(CONF, names + ["e.jpg"])


def test_retrieval_finds_the_images_that_share_features():
    descriptors, group = grouped_descriptors(groups=3, per_group=4)
    names = [f"{c}.jpg" for c in "abcdefghijkl"]  # not numbered: no sequential pairs
    chosen = pairs.select(CONF, names, descriptors)
    assert all(group[i] == group[j] for i, j in chosen)
    partners = {i: {j for p in chosen for j in p if i in p and j != i} for i in range(len(names))}
    assert all(len(p) >= CONF["retrieval"] for p in partners.values())
    assert len(chosen) < len(names) * (len(names) - 1) // 2
    sim = pairs.similarity(descriptors, None, 64, 0.8)
    assert sim[0, 3] > 40 and sim[0, 1] == 0  # same group: most points mutual; others: none


def test_frames_get_their_neighbours_and_loop_candidates():
    descriptors, group = grouped_descriptors(groups=3, per_group=4)
    names = [f"frame_{10 * i:05d}.jpg" for i in range(12)]
    chosen = set(pairs.select(CONF, names, descriptors))
    assert {(i, i + 1) for i in range(11)} <= chosen  # the neighbours, whatever they look like
    loops = {(i, j) for i, j in chosen if j - i > 1}
    assert loops and all(group[i] == group[j] for i, j in loops)  # beyond them: what retrieval finds
    scores = [torch.arange(64.0).flip(0) for _ in descriptors]  # the first keypoints the strongest
    assert set(pairs.select({**CONF, "keypoints": 16}, names, descriptors, scores)) >= {(0, 1)}


def test_the_features_stage_matches_only_the_chosen_pairs(tmp_path, fox_subset, shared_data):
    folder = fox_subset(sorted(p.name for p in (shared_data / "fox" / "images").iterdir())[:6])
    image_set = images.main(images.confs["fast"], folder, tmp_path / "work")
    conf = {**sfm.confs["fast"], "features": "xfeat-lighterglue", "pairs": {**CONF, "retrieval": 1}}
    database = tmp_path / "db.db"
    features.extract(conf, image_set, database)
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        names = image_set.work_names
        matched = {(i, j) for i, j in itertools.combinations(range(6), 2)
                   if db.exists_matches(ids[names[i]], ids[names[j]])}
    finally:
        db.close()
    assert pairs.numbered_in_order(image_set.names)  # fox: 0001.jpg, 0002.jpg, ...
    assert {(i, i + 1) for i in range(5)} <= matched and len(matched) < 15
    assert features.extraction_key(conf) != features.extraction_key({**conf, "pairs": CONF})
