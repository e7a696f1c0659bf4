"""Ray casting against one triangle mesh: open3d's ``RaycastingScene`` (embree) or a torch implementation.

Both backends answer in open3d's conventions, with numpy arrays. Rays are (M, 6) float32 [origin,
direction]; directions need not be unit (t is in their units) and hits count from t = 0 on.

- ``cast_rays(rays)`` -> ``t_hit`` (M,) float32, inf on a miss; ``primitive_ids`` (M,) uint32, the face
  index, ``INVALID_ID`` on a miss; ``primitive_uvs`` (M, 2) float32 (u, v) with the hit at
  (1 - u - v) v0 + u v1 + v v2, 0 on a miss; ``primitive_normals`` (M, 3) float32, the unit geometric
  normal (v1 - v0) x (v2 - v0) / |...|, 0 on a miss.
- ``test_occlusions(rays)`` -> (M,) bool, whether the ray hits anything.

``make_raycaster`` picks the backend: ``$RAYINIT_RAYCASTER`` (``open3d`` | ``torch``) if set, else
open3d where it is importable, else torch. The torch backend runs on ``$RAYINIT_RAYCAST_DEVICE`` if
set, else CUDA when available outside DataLoader workers (a forked worker cannot use CUDA), else CPU.
"""

from __future__ import annotations

import functools
import os
from typing import Protocol

import numpy as np
import torch

INVALID_ID = np.uint32(4294967295)  # open3d's RaycastingScene.INVALID_ID
BACKENDS = ("open3d", "torch")
BACKEND_ENV = "RAYINIT_RAYCASTER"
DEVICE_ENV = "RAYINIT_RAYCAST_DEVICE"
EDGE_EPS = 2e-6  # barycentric slack: float32 rounding must not open cracks along shared edges


class Raycaster(Protocol):
    """What ``rayinit.data.synthetic`` needs of a ray caster (conventions: the module docstring)."""

    def cast_rays(self, rays: np.ndarray) -> dict[str, np.ndarray]: ...

    def test_occlusions(self, rays: np.ndarray) -> np.ndarray: ...


def backend_name() -> str:
    """The backend ``make_raycaster`` uses here (see the module docstring)."""
    name = os.environ.get(BACKEND_ENV, "").strip().lower()
    if name and name not in BACKENDS:
        raise ValueError(f"${BACKEND_ENV} must be one of {BACKENDS}, got {name!r}")
    return name or ("open3d" if _open3d_importable() else "torch")


@functools.cache
def _open3d_importable() -> bool:
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def make_raycaster(vertices: np.ndarray, faces: np.ndarray) -> Raycaster:
    """A ray caster for the mesh ``vertices`` (V, 3), ``faces`` (F, 3) with ``backend_name()``'s backend."""
    if backend_name() == "open3d":
        return Open3dRaycaster(vertices, faces)
    return TorchRaycaster(vertices, faces)


class Open3dRaycaster:
    """open3d's ``RaycastingScene`` with numpy in and out."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))

    def cast_rays(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        hits = self.scene.cast_rays(self._o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)))
        return {k: hits[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")}

    def test_occlusions(self, rays: np.ndarray) -> np.ndarray:
        rays = self._o3d.core.Tensor(np.ascontiguousarray(rays, np.float32))
        return self.scene.test_occlusions(rays).numpy().astype(bool)


def default_device() -> torch.device:
    """``$RAYINIT_RAYCAST_DEVICE``, else CUDA if available outside DataLoader workers, else CPU."""
    if os.environ.get(DEVICE_ENV):
        return torch.device(os.environ[DEVICE_ENV])
    in_worker = torch.utils.data.get_worker_info() is not None
    return torch.device("cuda" if torch.cuda.is_available() and not in_worker else "cpu")


def leaf_slots(centroids: np.ndarray, leaf: int) -> np.ndarray:
    """Faces of a complete binary tree of depth h (the least with 2**h * leaf >= F): recursive median
    splits of the centroids (F, 3) along each part's widest axis -> (2**h, leaf) face indices, -1 in
    empty slots; each leaf's faces are spatially compact and so are the leaves under any node."""
    n = len(centroids)
    depth = int(np.ceil(np.log2(max(1, -(-n // leaf)))))
    order, part = np.arange(n), np.zeros(n, np.int64)  # faces in tree order and the part of each
    for level in range(depth):
        parts = 1 << level
        start = np.searchsorted(part, np.arange(parts))
        size = np.bincount(part, minlength=parts)
        c, full = centroids[order], size > 0
        axis = np.zeros(parts, np.int64)
        first = start[full]
        axis[full] = (np.maximum.reduceat(c, first) - np.minimum.reduceat(c, first)).argmax(axis=1)
        order = order[np.lexsort((c[np.arange(n), axis[part]], part))]  # part stays sorted
        rank = np.arange(n) - start[part]
        part = 2 * part + (rank >= (size[part] + 1) // 2)
    slots = np.full((1 << depth, leaf), -1, np.int64)
    slots[part, np.arange(n) - np.searchsorted(part, part)] = order
    return slots


class TorchRaycaster:
    """Moeller-Trumbore in torch over a bounding-box tree, on any torch device.

    Faces sit in the leaves (``leaf`` slots each) of a complete binary tree (``leaf_slots``); the boxes
    of every third level form an 8-way tree. Rays walk it breadth-first: (ray, node) pairs whose slab
    test passes are expanded to the node's 8 children, and the pairs that reach a leaf test its faces;
    the nearest hit per ray wins. Empty nodes and slots are NaN and never hit. Rays go in chunks of
    ``ray_chunk`` and leaf pairs in chunks of ``pair_chunk`` to bound the memory.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, device: str | torch.device | None = None,
                 leaf: int = 4, ray_chunk: int | None = None, pair_chunk: int | None = None) -> None:
        self.device = torch.device(device) if device is not None else default_device()
        cpu = self.device.type == "cpu"
        self.leaf = leaf
        self.ray_chunk = ray_chunk or (1 << 14 if cpu else 1 << 18)
        self.pair_chunk = pair_chunk or (1 << 17 if cpu else 1 << 21)
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must be (F, 3) with F >= 1, got shape {faces.shape}")
        tri = vertices[faces]  # (F, 3 vertices, 3)
        slots = leaf_slots(tri.mean(axis=1), leaf)
        tri = np.where(slots[..., None, None] >= 0, tri[slots.clip(min=0)], np.nan)  # (n_leaves, leaf, 3, 3)
        e1, e2 = tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]
        normal = np.cross(e1, e2)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-300

        def put(x: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(x)).to(self.device, dtype)

        # (n_leaves, 9, leaf): v0 xyz, e1 xyz, e2 xyz per slot
        self.tri = put(np.concatenate([tri[..., 0, :], e1, e2], axis=-1).transpose(0, 2, 1))
        self.normals = put(normal.reshape(-1, 3))
        self.slots = put(slots.reshape(-1), torch.int64)
        corners = tri.reshape(len(tri), -1, 3)
        lo, hi = np.fmin.reduce(corners, axis=1), np.fmax.reduce(corners, axis=1)  # NaN for empty leaves
        depth = int(np.log2(len(slots)))
        boxes = {depth: (lo, hi)}
        for level in range(depth - 1, -1, -1):
            lo, hi = np.fmin(lo[0::2], lo[1::2]), np.fmax(hi[0::2], hi[1::2])
            boxes[level] = (lo, hi)
        self.levels = list(range(depth % 3, depth + 1, 3))  # the 8-way tree's levels, top first
        self.boxes = [put(np.concatenate(boxes[k], axis=1)) for k in self.levels]  # (nodes, 6) lo, hi

    def cast_rays(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        rays = self._rays(rays)
        chunks = [self._first_hits(rays[s:s + self.ray_chunk])
                  for s in range(0, max(len(rays), 1), self.ray_chunk)]  # 0 rays: one empty chunk
        t, face, uv, normal = (torch.cat(x).cpu().numpy() for x in zip(*chunks, strict=True))
        return {"t_hit": t, "primitive_ids": np.where(face < 0, INVALID_ID, face).astype(np.uint32),
                "primitive_uvs": uv, "primitive_normals": normal}

    def test_occlusions(self, rays: np.ndarray) -> np.ndarray:
        return np.isfinite(self.cast_rays(rays)["t_hit"])

    def _rays(self, rays: np.ndarray) -> torch.Tensor:
        rays = np.asarray(rays, np.float32)
        if rays.ndim != 2 or rays.shape[1] != 6:
            raise ValueError(f"rays must be (M, 6) [origin, direction], got shape {rays.shape}")
        return torch.from_numpy(np.ascontiguousarray(rays)).to(self.device)

    def _first_hits(self, rays: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Nearest hits of a chunk of rays (C, 6): t (C,) inf on a miss, face ids (C,) -1 on a miss,
        uvs (C, 2) and normals (C, 3), 0 on a miss."""
        c = len(rays)
        o, d = rays[:, :3], rays[:, 3:]
        inv = 1.0 / torch.where(d.abs() < 1e-30, torch.where(d < 0, -1e-30, 1e-30), d)
        top = len(self.boxes[0])
        ray = torch.arange(c, device=self.device).repeat_interleave(top)
        node = torch.arange(top, device=self.device).repeat(c)
        for k, boxes in enumerate(self.boxes):
            if k:
                ray = ray.repeat_interleave(8)
                node = (node[:, None] * 8 + torch.arange(8, device=self.device)).reshape(-1)
            box, oo, ii = boxes.index_select(0, node), o.index_select(0, ray), inv.index_select(0, ray)
            t0, t1 = (box[:, :3] - oo) * ii, (box[:, 3:] - oo) * ii
            near, far = torch.minimum(t0, t1).amax(dim=1), torch.maximum(t0, t1).amin(dim=1)
            keep = torch.nonzero((near <= far) & (far >= 0), as_tuple=True)[0]
            ray, node = ray[keep], node[keep]
        best_t = torch.full((c,), torch.inf, device=self.device)
        best_slot = torch.full((c,), -1, dtype=torch.int64, device=self.device)
        best_uv = torch.zeros((c, 2), device=self.device)
        for s in range(0, len(ray), self.pair_chunk):
            r, n = ray[s:s + self.pair_chunk], node[s:s + self.pair_chunk]
            t, j, uv = self._triangles(o.index_select(0, r), d.index_select(0, r), n)
            best_t.scatter_reduce_(0, r, t, "amin")
            win = torch.nonzero(torch.isfinite(t) & (t == best_t[r]), as_tuple=True)[0]  # ties: any one
            best_slot[r[win]] = n[win] * self.leaf + j[win]
            best_uv[r[win]] = uv[win]
        hit = best_slot >= 0
        slot = best_slot.clamp(min=0)
        return best_t, torch.where(hit, self.slots[slot], -1), best_uv, self.normals[slot] * hit[:, None]

    def _triangles(self, o: torch.Tensor, d: torch.Tensor, leaves: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Moeller-Trumbore of rays o, d (P, 3) against the faces of their ``leaves`` (P,) -> the nearest
        t (P,) (inf if none), its slot in the leaf (P,) and its (u, v) (P, 2)."""
        ox, oy, oz, dx, dy, dz = (x[:, None] for x in (*o.T, *d.T))
        ax, ay, az, bx, by, bz, cx, cy, cz = self.tri.index_select(0, leaves).unbind(1)  # (P, leaf) each
        px, py, pz = dy * cz - dz * cy, dz * cx - dx * cz, dx * cy - dy * cx  # d x e2
        inv_det = 1.0 / (bx * px + by * py + bz * pz)
        sx, sy, sz = ox - ax, oy - ay, oz - az
        u = (sx * px + sy * py + sz * pz) * inv_det
        qx, qy, qz = sy * bz - sz * by, sz * bx - sx * bz, sx * by - sy * bx  # s x e1
        v = (dx * qx + dy * qy + dz * qz) * inv_det
        t = (cx * qx + cy * qy + cz * qz) * inv_det
        eps = EDGE_EPS
        ok = (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t >= 0) & torch.isfinite(inv_det)
        t, j = torch.where(ok, t, torch.inf).min(dim=1)
        return t, j, torch.stack([u.gather(1, j[:, None])[:, 0], v.gather(1, j[:, None])[:, 0]], dim=1)
