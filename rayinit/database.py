"""The matching database stage 2's features (``rayinit.stages.sfm.features``) write and every later
stage reads: the one module that opens it. Written: ``create_database`` (cameras with rayinit's priors,
``set_priors``), ``write_features`` / ``append_features`` (keypoints and raw matches),
``clear_two_view_geometries`` / ``delete_two_view_geometries`` (``rayinit.verification`` writes the
two-view geometries through pycolmap). Read (``read``): per image pair, its verified two-view inliers and,
where a pair has no usable verified geometry, its putative matches (before geometric verification), for
the checks, the guidance and the two-view start and bundle adjustment (it edits its own copy).

Pixels of the processing copies, top-left pixel centre at (0.5, 0.5) (COLMAP's and rayinit's
convention). Putative matches hold outliers: they are meant for a robust energy
(``rayinit.guidance``), at a lower weight than verified ones.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from rayinit.image_set import ImageSet

# two-view geometries whose inliers say nothing about the relative pose
UNINFORMATIVE = ("UNDEFINED", "DEGENERATE", "WATERMARK", "MULTIPLE")


@dataclass
class PairMatches:
    """Matches of image ``i`` and image ``j`` (indices into the ImageSet): points (M, 2) in each;
    ``config`` the name of the verified two-view geometry (``pycolmap.TwoViewGeometryConfiguration``),
    empty for putative matches."""

    i: int
    j: int
    points_i: np.ndarray
    points_j: np.ndarray
    verified: bool
    config: str = ""

    def __len__(self) -> int:
        return len(self.points_i)


def by_pair(pairs: list[PairMatches]) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """{(i, j): (points of i, points of j)}: the form ``rayinit.guidance`` takes."""
    return {(p.i, p.j): (p.points_i, p.points_j) for p in pairs}


def guidance_matches(database: str | os.PathLike, image_set: ImageSet, min_verified: int = 15,
                     min_putative: int = 8, max_per_pair: int = 400, seed: int = 0) -> list[PairMatches]:
    """Per pair of ``image_set`` images: its verified inliers where it has at least ``min_verified`` of a
    pose-bearing geometry, else its putative matches where it has at least ``min_putative``; at most
    ``max_per_pair`` per pair (a seeded random subset). Pairs with neither are left out."""
    contents = read(database, image_set, putative=True)
    rng = np.random.default_rng(seed)
    out = []
    for pair_id in sorted(set(contents.verified) | set(contents.putative)):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if a not in contents.index or b not in contents.index:
            continue
        inliers, config = contents.verified.get(pair_id, (np.zeros((0, 2), int), ""))
        is_verified = config not in UNINFORMATIVE and len(inliers) >= min_verified
        m = inliers if is_verified else contents.putative.get(pair_id, np.zeros((0, 2), int))
        if not is_verified and len(m) < min_putative:
            continue
        if len(m) > max_per_pair:
            m = m[np.sort(rng.choice(len(m), max_per_pair, replace=False))]
        i, j = contents.index[a], contents.index[b]
        pi, pj = contents.keypoints[a][m[:, 0]], contents.keypoints[b][m[:, 1]]
        if i > j:
            i, j, pi, pj = j, i, pj, pi
        out.append(PairMatches(i, j, pi, pj, is_verified, config if is_verified else ""))
    return sorted(out, key=lambda p: (p.i, p.j))


def verified_matches(database: str | os.PathLike, image_set: ImageSet, min_inliers: int = 30,
                     drop_configs: tuple[str, ...] = ("DEGENERATE", "UNDEFINED", "WATERMARK"),
                     ) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Inlier matches of the verified pairs with at least ``min_inliers`` of a geometry not in
    ``drop_configs``: (i, j, points of i (M, 2), points of j (M, 2)), indices into ``image_set``, pixels
    of the processing copies (top-left pixel centre (0.5, 0.5)), in the database's pair order."""
    contents = read(database, image_set)
    out = []
    for pair_id, (m, config) in contents.verified.items():
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        known = a in contents.index and b in contents.index
        if not known or len(m) < min_inliers or config in drop_configs:
            continue
        out.append((contents.index[a], contents.index[b], contents.keypoints[a][m[:, 0]],
                    contents.keypoints[b][m[:, 1]]))
    return out


@dataclass
class Contents:
    """What the database holds for the images of an ImageSet: database image id -> index in the set,
    id -> keypoints (K, 2) (processing pixels), pair id -> (verified inliers (M, 2) keypoint indices,
    the geometry's configuration name) and, where read, pair id -> putative matches (M, 2)."""

    index: dict[int, int]
    keypoints: dict[int, np.ndarray]
    verified: dict[int, tuple[np.ndarray, str]]
    putative: dict[int, np.ndarray]


def read(database: str | os.PathLike, image_set: ImageSet, putative: bool = False) -> Contents:
    """The one read of the matching database (``Contents``; putative matches only with ``putative``)."""
    db = pycolmap.Database.open(str(database))
    try:
        index = {im.image_id: image_set.index(im.name) for im in db.read_all_images()
                 if im.name in image_set.work_names}
        keypoints = {iid: db.read_keypoints(iid)[:, :2].astype(np.float64) for iid in index}
        verified = {int(pair_id): (np.asarray(g.inlier_matches).reshape(-1, 2),
                                   pycolmap.TwoViewGeometryConfiguration(g.config).name)
                    for pair_id, g in zip(*db.read_two_view_geometries(), strict=True)}
        matches = {int(pair_id): np.asarray(m).reshape(-1, 2)
                   for pair_id, m in zip(*db.read_all_matches(), strict=True)} if putative else {}
    finally:
        db.close()
    return Contents(index, keypoints, verified, matches)


def image_cameras(database: str | os.PathLike, image_set: ImageSet) -> dict[int, tuple[int, pycolmap.Camera]]:
    """Image id -> (its index in ``image_set``, its camera) for the database's images of ``image_set``, in
    image id order."""
    db = pycolmap.Database.open(str(database))
    try:
        return {im.image_id: (image_set.index(im.name), db.read_camera(im.camera_id))
                for im in sorted(db.read_all_images(), key=lambda im: im.image_id)
                if im.name in image_set.work_names}
    finally:
        db.close()


def two_view_geometries(database: str | os.PathLike) -> list[tuple[int, int, pycolmap.TwoViewGeometry]]:
    """(image id, image id, their two-view geometry) of every verified pair of ``database``, in its order."""
    db = pycolmap.Database.open(str(database))
    try:
        ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    return [(*pycolmap.pair_id_to_image_pair(pair_id), g) for pair_id, g in zip(ids, geometries, strict=True)]


def strong_inliers(database: str | os.PathLike) -> dict[int, int]:
    """Image id -> the verified inliers of all its pairs in ``database`` (pose-bearing or not)."""
    db = pycolmap.Database.open(str(database))
    try:
        ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    total: dict[int, int] = {}
    for pair_id, count in zip(ids, counts, strict=True):
        for iid in pycolmap.pair_id_to_image_pair(pair_id):
            total[iid] = total.get(iid, 0) + int(count)
    return total


# ----------------------------------------------------------------------------------------------------
# writing


def set_priors(database: str | os.PathLike, image_set: ImageSet, focals: np.ndarray | None = None) -> None:
    """Every database camera set to rayinit's prior of its images (``InputImage.prior_focal``: the EXIF
    focal, else 1.2 x the longer side; principal point at the centre, no distortion), with
    ``has_prior_focal_length`` where the focal comes from EXIF: what pycolmap read from a file's EXIF
    itself is replaced. ``focals`` (per image of ``image_set``, work pixels) replace the priors' focal
    (marked as a prior)."""
    db = pycolmap.Database.open(str(database))
    try:
        done = set()
        for im in db.read_all_images():
            if im.name not in image_set.work_names or im.camera_id in done:
                continue
            done.add(im.camera_id)
            k = image_set.index(im.name)
            image = image_set[k]
            camera = db.read_camera(im.camera_id)
            params = np.zeros(len(camera.params), dtype=np.float64)
            params[list(camera.focal_length_idxs())] = image.prior_focal if focals is None else focals[k]
            params[list(camera.principal_point_idxs())] = (camera.width / 2, camera.height / 2)
            camera.params = params
            camera.has_prior_focal_length = image.focal_prior == "exif" or focals is not None
            db.update_camera(camera)
    finally:
        db.close()


def create_database(conf: dict, image_set: ImageSet, database: str | os.PathLike) -> dict[str, int]:
    """A new database holding the processing copies of ``image_set`` with one camera per camera group
    (``InputImage.camera``; model ``conf["camera_model"]``; rayinit's priors, ``set_priors``) and no
    features. Returns {work name: image id}."""
    database = Path(database)
    database.unlink(missing_ok=True)
    pycolmap.Database.open(str(database)).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf["camera_model"]
    groups: dict[int, list[str]] = {}
    for im in image_set:
        groups.setdefault(im.camera, []).append(im.work_name)
    for names in groups.values():  # pycolmap's SINGLE mode: one camera for the images of one call
        pycolmap.import_images(str(database), str(image_set.work_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=names, options=reader)
    set_priors(database, image_set)
    db = pycolmap.Database.open(str(database))
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def write_features(database: str | os.PathLike, ids: dict[str, int], keypoints: dict[str, np.ndarray],
                   matches: dict[tuple[str, str], np.ndarray]) -> None:
    """Keypoints (work pixels, top-left pixel centre at (0.5, 0.5)) per image name and raw matches (M, 2)
    (rows of the first and the second image's keypoints) per pair of names into ``database`` (pycolmap
    stores a pair once and swaps the columns where needed)."""
    db = pycolmap.Database.open(str(database))
    try:
        for name, kp in keypoints.items():
            db.write_keypoints(ids[name], np.ascontiguousarray(kp, dtype=np.float32).reshape(-1, 2))
        for (a, b), m in matches.items():
            db.write_matches(ids[a], ids[b], np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2))
    finally:
        db.close()


def append_features(database: str | os.PathLike, image_set: ImageSet, keypoints: dict[int, np.ndarray],
                    matches: dict[tuple[int, int], np.ndarray]) -> None:
    """Keypoints (work pixels, top-left pixel centre at (0.5, 0.5)) per image index of ``image_set``
    appended to each image's in ``database``, and raw matches (M, 2) per pair of indices (rows of the
    given keypoints) appended to the pair's, their rows offset by the keypoints before."""
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        iid = {i: ids[image_set[i].work_name] for i in keypoints}
        offset = {}
        for i, kp in keypoints.items():
            old = db.read_keypoints(iid[i])[:, :2] if db.exists_keypoints(iid[i]) else np.zeros((0, 2))
            offset[i] = len(old)
            db.update_keypoints(iid[i], np.ascontiguousarray(np.concatenate([old, kp]), dtype=np.float32))
        for (i, j), m in matches.items():
            old = np.zeros((0, 2), np.uint32)
            if db.exists_matches(iid[i], iid[j]):
                old = np.asarray(db.read_matches(iid[i], iid[j])).reshape(-1, 2)
                db.delete_matches(iid[i], iid[j])
            m = np.asarray(m, np.int64).reshape(-1, 2) + [offset[i], offset[j]]
            db.write_matches(iid[i], iid[j], np.ascontiguousarray(np.concatenate([old, m]), dtype=np.uint32))
    finally:
        db.close()


def update_cameras(database: str | os.PathLike, cameras: list[pycolmap.Camera]) -> None:
    """Each camera of ``database`` with the id of one of ``cameras`` replaced by it."""
    db = pycolmap.Database.open(str(database))
    try:
        for camera in cameras:
            db.update_camera(camera)
    finally:
        db.close()


def clear_two_view_geometries(database: str | os.PathLike) -> None:
    """Every two-view geometry of ``database`` deleted (before a verification replaces them)."""
    db = pycolmap.Database.open(str(database))
    try:
        db.clear_two_view_geometries()
    finally:
        db.close()


def delete_two_view_geometries(database: str | os.PathLike, pairs: list[tuple[int, int]]) -> None:
    """The two-view geometries of ``pairs`` (database image ids) deleted; their raw matches stay."""
    if not pairs:
        return
    db = pycolmap.Database.open(str(database))
    try:
        for a, b in pairs:
            db.delete_two_view_geometry(a, b)
    finally:
        db.close()
