"""The "capture" scene style: the object resting upright on a textured ground (a table top or the floor)
inside a closed room a few object radii away, with a few props beside it, as in hand-held photos.

``upright`` sets the object down on a stable face; ``furnish`` builds the surroundings around the
cameras as one triangle mesh (per-vertex normals and texture coordinates, one material per part) that
``rayinit.data.synthetic`` ray-casts together with the object.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from rayinit.data.shapes import ObjectMesh, make_primitive, vertex_normals
from rayinit.data.textures import (
    Checker,
    Flat,
    Grime,
    Material,
    Noise,
    Photo,
    Stripes,
    ValueNoise,
    dead_leaves,
    mat3,
    ramp,
    random_material,
)

PROP_KINDS = ("box", "cylinder", "cone", "capsule", "lathe", "sphere")
PROP_COUNTS = ([0, 1, 2, 3], [0.3, 0.35, 0.25, 0.1])
TABLE_PROB = 0.6
WALL_VALUE = (0.35, 0.75)  # HSV value of painted walls: lit head-on, brighter ones would clip


@dataclass
class Surroundings:
    """Ground, room and props as one mesh (``mesh.face_part`` indexes ``materials``); its first
    ``occluder_faces`` faces (table, props) cast shadows, the room's do not. ``ground_z``: the height of
    the surface the object rests on."""

    mesh: ObjectMesh
    materials: list[Material]
    occluder_faces: int
    ground_z: float
    description: dict


# ---------------------------------------------------------------- the object at rest


def upright(mesh: ObjectMesh, rng: np.random.Generator) -> ObjectMesh:
    """``mesh`` turned to rest on a stable face of its convex hull (the one below the centre of mass) with
    world +z up, turned at random about z and re-centred (bounding-box centre at the origin).

    Stable faces are drawn with probability proportional to their solid angle from the centre of mass
    (that of the surface, area-weighted): where a randomly dropped object would come to rest.
    """
    v, f = mesh.vertices, mesh.faces
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    com = (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum()
    hull = ConvexHull(v)
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    _, plane = np.unique(np.round(hull.equations, 4), axis=0, return_inverse=True)
    plane = plane.reshape(-1)
    a, b, c = (v[hull.simplices[:, k]] - com for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    triple = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    dots = la * lb * lc + (a * b).sum(1) * lc + (a * c).sum(1) * lb + (b * c).sum(1) * la
    solid = 2 * np.arctan2(triple, dots)
    foot = -(normals @ com + offsets)[:, None] * normals  # centre of mass projected on each plane, - com
    inside = _in_triangles(foot, a, b, c)
    weight = np.bincount(plane, solid) * (np.bincount(plane[inside], minlength=plane.max() + 1) > 0)
    if weight.sum() <= 0:  # numerically no stable face: the plane nearest the centre of mass is one
        weight = np.zeros_like(weight)
        weight[plane[np.argmin(-(normals @ com + offsets))]] = 1.0
    chosen = int(rng.choice(len(weight), p=weight / weight.sum()))
    down = normals[np.flatnonzero(plane == chosen)[0]]
    R = Rotation.from_rotvec([0.0, 0.0, rng.uniform(0, 2 * np.pi)]).as_matrix() @ _rotation_to(
        down, np.array([0.0, 0.0, -1.0]))
    vr = v @ R.T
    vr -= (vr.min(axis=0) + vr.max(axis=0)) / 2
    return replace(mesh, vertices=vr, normals=vertex_normals(vr, f),
                   axis=None if mesh.axis is None else R @ mesh.axis)


def _in_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Whether points p (F, 3) lie in the triangles (a, b, c) (each (F, 3)) of their planes."""
    e0, e1, e2 = b - a, c - a, p - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (e2 * e0).sum(1), (e2 * e1).sum(1)
    den = d00 * d11 - d01 * d01
    s = (d11 * d20 - d01 * d21) / den
    t = (d00 * d21 - d01 * d20) / den
    return (s >= -1e-9) & (t >= -1e-9) & (s + t <= 1 + 1e-9)


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        other = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        axis, s = np.cross(a, other), 1.0
        return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.pi).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


# ---------------------------------------------------------------- materials


class Wood(Material):
    """Planks along horizontal ``direction`` (``planks`` per unit across it), each with its own shade, and
    wavy grain streaks along them (``grain`` streaks per unit) between two colours."""

    name = "wood"

    def __init__(self, noise: ValueNoise, colors: np.ndarray, direction: np.ndarray, planks: float,
                 grain: float) -> None:
        self.noise, self.colors, self.planks, self.grain = noise, colors, planks, grain
        self.along = direction.astype(np.float32)
        self.across = np.array([-direction[1], direction[0], 0.0], np.float32)

    def albedo(self, p, n):
        along, across = mat3(self.along, p), mat3(self.across, p) * self.planks
        plank = np.floor(across)
        shade = np.sin(plank * 12.9898) * 43758.5453  # a hash of the plank index in [0, 1)
        shade -= np.floor(shade)
        streaks = self.noise.fbm(np.stack([along * 0.3, across * self.grain, shade * 7.0]), 3)
        v = 0.5 + 0.5 * np.sin(6.0 * streaks + 6.0 * shade)
        return ramp(v.astype(np.float32), self.colors) * (0.8 + 0.3 * shade)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v), np.float32)


def _muted(rng: np.random.Generator, sat: tuple[float, float] = (0.03, 0.35),
           val: tuple[float, float] = (0.4, 0.85)) -> np.ndarray:
    return _hsv(rng.random(), rng.uniform(*sat), rng.uniform(*val))


def _muted_leaves(rng: np.random.Generator, keep: tuple[float, float]) -> np.ndarray:
    """A 'dead leaves' image with its colour saturation scaled by a factor drawn from ``keep``."""
    leaves = dead_leaves(rng)
    grey = leaves.mean(axis=2, keepdims=True)
    return grey + rng.uniform(*keep) * (leaves - grey)


def _spin(rng: np.random.Generator) -> np.ndarray:
    """A random rotation about z (textures on horizontal surfaces stay planar)."""
    return Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix().astype(np.float32)


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    kinds = list(weights)
    p = np.array([weights[k] for k in kinds])
    return str(rng.choice(kinds, p=p / p.sum()))


def ground_material(rng: np.random.Generator, noise: ValueNoise, photos: list[np.ndarray]) -> Material:
    """A table top or floor: wood, tiles, stone, cloth, a busy rug, plain or a photo."""
    weights = {"wood": 0.3, "tiles": 0.15, "stone": 0.15, "cloth": 0.12, "rug": 0.12, "plain": 0.06}
    if photos:
        weights["photo"] = 0.3
    kind = _pick(rng, weights)
    flat_dir = np.array([*Rotation.from_rotvec([0, 0, rng.uniform(0, np.pi)]).apply([1.0, 0, 0])[:2], 0.0],
                        np.float32)
    if kind == "wood":
        base = _hsv(rng.uniform(0.04, 0.11), rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.85))
        mat: Material = Wood(noise, np.stack([base, base * rng.uniform(0.55, 0.8)]), flat_dir,
                             rng.uniform(0.5, 1.5), rng.uniform(3.0, 8.0))
    elif kind == "tiles":
        light = _muted(rng, val=(0.55, 0.95))
        mat = Checker(np.stack([light, light * rng.uniform(0.55, 0.85)]), _spin(rng), rng.uniform(0.5, 1.4))
    elif kind == "stone":
        c = _muted(rng, sat=(0.0, 0.2), val=(0.35, 0.8))
        colors = np.stack([c * 0.7, c, np.minimum(c * 1.15, 1.0)]).astype(np.float32)
        mat = Noise(noise, colors, rng.uniform(4.0, 12.0), 4)
    elif kind == "cloth":
        colors = np.stack([_muted(rng, sat=(0.1, 0.7)) for _ in range(3)])
        mat = (Stripes(colors[: rng.integers(2, 4)], flat_dir, rng.uniform(1.0, 4.0)) if rng.random() < 0.5
               else Checker(colors[:2], _spin(rng), rng.uniform(1.0, 3.0)))
    elif kind == "rug":
        mat = Photo(_muted_leaves(rng, (0.15, 0.6)), rng.uniform(0.05, 0.15), _spin(rng),
                    rng.uniform(0, 2, 3))
    elif kind == "plain":
        mat = Flat(_muted(rng))
    else:
        mat = Photo(photos[int(rng.integers(len(photos)))], rng.uniform(0.08, 0.25), _spin(rng),
                    rng.uniform(0, 2, 3))
    if kind in ("tiles", "cloth", "plain"):  # the others have their own irregularity
        mat = Grime(mat, noise, rng.uniform(0.3, 2.0), rng.uniform(0.1, 0.35))
    mat.name = kind
    return mat


def wall_material(rng: np.random.Generator, noise: ValueNoise, photos: list[np.ndarray]) -> Material:
    """A wall: paint, plaster, wallpaper, a busy (shelves, posters) or photo wall."""
    weights = {"paint": 0.3, "plaster": 0.3, "wallpaper": 0.2, "busy": 0.1}
    if photos:
        weights["photo"] = 0.3
    kind = _pick(rng, weights)
    if kind == "paint":
        mat: Material = Grime(Flat(_muted(rng, val=WALL_VALUE)), noise, rng.uniform(0.2, 1.0),
                              rng.uniform(0.1, 0.3))
    elif kind == "plaster":
        c = _muted(rng, val=WALL_VALUE)
        mat = Noise(noise, np.stack([c * 0.88, c, np.minimum(c * 1.06, 1.0)]).astype(np.float32),
                    rng.uniform(1.0, 4.0), 4)
    elif kind == "wallpaper":
        c = _muted(rng, val=(0.6, 0.95))
        colors = np.stack([c, c * rng.uniform(0.7, 0.9), _muted(rng)])
        diagonal = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0], np.float32)  # across every wall
        mat = Stripes(colors[: rng.integers(2, 4)], diagonal, rng.uniform(1.0, 4.0))
    elif kind == "busy":
        mat = Photo(_muted_leaves(rng, (0.1, 0.4)), rng.uniform(0.04, 0.1), _spin(rng), rng.uniform(0, 2, 3))
    else:
        mat = Photo(photos[int(rng.integers(len(photos)))], rng.uniform(0.05, 0.15), _spin(rng),
                    rng.uniform(0, 2, 3))
    mat.name = kind
    return mat


# ---------------------------------------------------------------- geometry


class _Parts:
    """Accumulates named parts (vertices, faces, texture coordinates) with their materials."""

    def __init__(self) -> None:
        self.items: list[tuple[str, Material, np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, name: str, material: Material, vertices: np.ndarray, faces: np.ndarray,
            tex: np.ndarray | None = None) -> None:
        self.items.append((name, material, vertices, faces, vertices if tex is None else tex))

    def add_cuboid(self, name: str, material: Material, lo: np.ndarray, hi: np.ndarray) -> None:
        """An axis-aligned box from corner ``lo`` to ``hi`` (six quads with their own vertices)."""
        verts, faces = [], []
        for axis in range(3):
            u, w = (axis + 1) % 3, (axis + 2) % 3
            for side in (lo[axis], hi[axis]):
                quad = np.zeros((4, 3))
                quad[:, axis] = side
                quad[:, u] = [lo[u], hi[u], hi[u], lo[u]]
                quad[:, w] = [lo[w], lo[w], hi[w], hi[w]]
                faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + 4 * len(verts))
                verts.append(quad)
        self.add(name, material, np.concatenate(verts), np.concatenate(faces))

    def faces(self) -> int:
        return sum(len(item[3]) for item in self.items)

    def build(self) -> tuple[ObjectMesh, list[Material]]:
        names, mats, verts, faces, tex = zip(*self.items, strict=True)
        starts = np.cumsum([0, *(len(v) for v in verts[:-1])])
        v = np.concatenate(verts)
        f = np.concatenate([fa + s for fa, s in zip(faces, starts, strict=True)]).astype(np.int32)
        normals = np.concatenate([vertex_normals(vv, ff) for vv, ff in zip(verts, faces, strict=True)])
        tex_normals = np.concatenate([vertex_normals(t, ff) for t, ff in zip(tex, faces, strict=True)])
        part = np.concatenate([np.full(len(fa), k, np.int32) for k, fa in enumerate(faces)])
        mesh = ObjectMesh(vertices=v, faces=f, normals=normals, tex=np.concatenate(tex).astype(np.float32),
                          tex_normals=tex_normals, face_part=part, parts=list(names), symmetric=False)
        return mesh, list(mats)


def furnish(rng: np.random.Generator, obj: ObjectMesh, centers: np.ndarray,
            photos: list[np.ndarray]) -> Surroundings:
    """Surroundings of the upright object ``obj`` (centred, resting at its lowest z) seen from camera
    ``centers`` (N, 3), all above that height: a table (with legs) or the floor under it, props on the
    same surface where the cameras leave room (at least 90 deg in azimuth from every camera, behind
    the object: they never hide it), and a room enclosing everything a few radii beyond the cameras."""
    noise = ValueNoise(rng)
    ground_z = float(obj.vertices[:, 2].min())
    reach = float(np.linalg.norm(obj.vertices[:, :2], axis=1).max())  # horizontal radius of the object
    parts = _Parts()
    ground = ground_material(rng, noise, photos)
    table = rng.random() < TABLE_PROB
    if table:
        half = rng.uniform(2.5, 6.0, 2)
        middle = rng.uniform(-0.5, 0.5, 2) * np.maximum(half - reach - 0.5, 0.0)
        lo_xy, hi_xy = middle - half, middle + half
        thick, height = rng.uniform(0.08, 0.25), rng.uniform(3.0, 7.0)
        parts.add_cuboid("table top", ground, np.array([*lo_xy, ground_z - thick]),
                         np.array([*hi_xy, ground_z]))
        leg_mat = Flat(_muted(rng, val=(0.1, 0.6)))
        leg, inset = rng.uniform(0.12, 0.3), rng.uniform(0.1, 0.6)
        for sx in (0, 1):
            for sy in (0, 1):
                x = lo_xy[0] + inset if sx == 0 else hi_xy[0] - inset - leg
                y = lo_xy[1] + inset if sy == 0 else hi_xy[1] - inset - leg
                parts.add_cuboid("table leg", leg_mat, np.array([x, y, ground_z - height]),
                                 np.array([x + leg, y + leg, ground_z - thick]))
        floor_z = ground_z - height
    else:
        lo_xy, hi_xy, floor_z = np.full(2, -np.inf), np.full(2, np.inf), ground_z
    props = _add_props(rng, parts, noise, photos, centers, reach, ground_z, lo_xy, hi_xy)
    occluders = parts.faces()
    extent = np.concatenate([centers[:, :2], obj.vertices[:, :2], *(item[2][:, :2] for item in parts.items)])
    lo = np.array([*(extent.min(axis=0) - rng.uniform(0.5, 4.0, 2)), floor_z])
    hi = np.array([*(extent.max(axis=0) + rng.uniform(0.5, 4.0, 2)),
                   max(centers[:, 2].max(), ground_z + 3.0) + rng.uniform(1.0, 4.0)])
    floor = ground_material(rng, noise, photos) if table else ground
    walls = wall_material(rng, noise, photos)
    ceiling = Flat(_muted(rng, sat=(0.0, 0.1), val=(0.75, 0.95)))
    _add_room(parts, lo, hi, floor, walls, ceiling)
    mesh, materials = parts.build()
    description = {"ground": ("table: " if table else "floor: ") + ground.name, "walls": walls.name,
                   "props": props, "room": np.round(hi - lo, 2).tolist()}
    return Surroundings(mesh, materials, occluders, ground_z, description)


def _quad(lo: np.ndarray, hi: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[lo[0], lo[1], z], [hi[0], lo[1], z], [hi[0], hi[1], z], [lo[0], hi[1], z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _add_room(parts: _Parts, lo: np.ndarray, hi: np.ndarray, floor: Material, walls: Material,
              ceiling: Material) -> None:
    """The room's floor, walls and ceiling: the quads of the box lo..hi."""
    parts.add("floor", floor, *_quad(lo, hi, lo[2]))
    parts.add("ceiling", ceiling, *_quad(lo, hi, hi[2]))
    for axis in range(2):
        other = 1 - axis
        for side in (lo[axis], hi[axis]):
            v = np.zeros((4, 3))
            v[:, axis] = side
            v[:, other] = [lo[other], hi[other], hi[other], lo[other]]
            v[:, 2] = [lo[2], lo[2], hi[2], hi[2]]
            parts.add("wall", walls, v, np.array([[0, 1, 2], [0, 2, 3]]))


def _free_azimuths(centers: np.ndarray, margin: float) -> tuple[float, float] | None:
    """The widest azimuth interval (start, length) at least ``margin`` rad from every camera's azimuth."""
    az = np.sort(np.arctan2(centers[:, 1], centers[:, 0]))
    gaps = np.diff(np.concatenate([az, [az[0] + 2 * np.pi]]))
    k = int(np.argmax(gaps))
    length = gaps[k] - 2 * margin
    return (az[k] + margin, length) if length > 0 else None


def _add_props(rng: np.random.Generator, parts: _Parts, noise: ValueNoise, photos: list[np.ndarray],
               centers: np.ndarray, reach: float, ground_z: float, lo_xy: np.ndarray,
               hi_xy: np.ndarray) -> list[str]:
    """0-3 upright primitives standing on the ground behind the object (see ``furnish``)."""
    free = _free_azimuths(centers, np.pi / 2)
    count = int(rng.choice(PROP_COUNTS[0], p=PROP_COUNTS[1]))
    if free is None or count == 0:
        return []
    placed: list[tuple[np.ndarray, float]] = []
    names = []
    for _ in range(count):
        part = make_primitive(str(rng.choice(PROP_KINDS)), rng)
        size = rng.uniform(0.3, 0.9)
        local = part.vertices * (size / np.linalg.norm(part.vertices, axis=1).max())
        radius = float(np.linalg.norm(local[:, :2], axis=1).max())
        for _ in range(20):
            az = free[0] + rng.uniform(0, free[1])
            dist = reach + radius + rng.uniform(0.3, 1.8)
            xy = dist * np.array([np.cos(az), np.sin(az)])
            on_ground = (xy - radius > lo_xy).all() and (xy + radius < hi_xy).all()
            apart = all(np.linalg.norm(xy - q) > radius + r + 0.1 for q, r in placed)
            if on_ground and apart:
                break
        else:
            continue
        placed.append((xy, radius))
        spin = Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
        world = local @ spin.T + [*xy, ground_z - local[:, 2].min()]
        material = random_material(rng, noise, photos)
        parts.add(f"prop {part.name}", material, world, part.faces, tex=local)
        names.append(f"{part.name} ({material.name})")
    return names
