"""Random objects: parametric primitives (box, cylinder, cone, sphere, capsule, torus, superquadric, lathe),
non-rigid deformations (taper, twist, bend, noise displacement) and unions of several placed parts.

Every part keeps per-vertex texture coordinates (its undeformed local coordinates, in object units) so
textures stretch and bend with the surface. Objects are centred (bounding-box centre at the origin) and
scaled to a bounding-sphere radius of 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from rayinit.data.textures import ValueNoise

PRIMITIVES = ("box", "cylinder", "cone", "sphere", "capsule", "torus", "superquadric", "lathe")
REVOLUTION = ("cylinder", "cone", "sphere", "capsule", "torus", "lathe")
N_THETA = 48


@dataclass
class Part:
    """One primitive in its local frame (axis z): vertices (V, 3), faces (F, 3), description."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str
    deformations: list[str] = field(default_factory=list)


@dataclass
class ObjectMesh:
    """A triangle mesh with per-vertex smooth ``normals``, texture coordinates ``tex`` and texture-space
    normals ``tex_normals`` (all (V, 3)), ``face_part`` (F,) part index per face, part descriptions,
    and the symmetry: ``symmetric`` with its ``axis`` (3,) in object coordinates, or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    tex: np.ndarray
    tex_normals: np.ndarray
    face_part: np.ndarray
    parts: list[str]
    symmetric: bool
    axis: np.ndarray | None = None

    def describe(self) -> str:
        return f"{len(self.parts)} part{'s' * (len(self.parts) > 1)}: " + ", ".join(self.parts)


# ---------------------------------------------------------------- primitives (local frame, z axis, |z| <~ 1)


def grid_faces(nu: int, nv: int, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Two triangles per cell of an (nu, nv) vertex grid (vertex index i * nv + j) -> (F, 3) int32."""
    iu = np.arange(nu if wrap_u else nu - 1)
    iv = np.arange(nv if wrap_v else nv - 1)
    i, j = np.meshgrid(iu, iv, indexing="ij")
    i1, j1 = (i + 1) % nu, (j + 1) % nv
    a, b, c, d = i * nv + j, i1 * nv + j, i1 * nv + j1, i * nv + j1
    tris = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    return np.concatenate(tris).astype(np.int32)


def lathe(r: np.ndarray, z: np.ndarray, n_theta: int = N_THETA) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution of the profile (r_k, z_k) about z; repeat a profile point for a sharp rim."""
    theta = np.arange(n_theta) * (2 * np.pi / n_theta)
    v = np.stack([r[:, None] * np.cos(theta), r[:, None] * np.sin(theta), np.broadcast_to(z[:, None],
                  (len(r), n_theta))], -1).reshape(-1, 3)
    return v, grid_faces(len(r), n_theta, False, True)


def _cap(radius: float, z: float, n: int = 6, outward: bool = True) -> tuple[np.ndarray, np.ndarray]:
    r = np.linspace(0.0, radius, n) if outward else np.linspace(radius, 0.0, n)
    return r, np.full(n, z)


def _profile(*segments: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([s[0] for s in segments]), np.concatenate([s[1] for s in segments])


def make_primitive(kind: str, rng: np.random.Generator) -> Part:
    """A random instance of primitive ``kind`` in its local frame, z the main axis, extent about [-1, 1]."""
    if kind == "cylinder":
        h, r = rng.uniform(0.4, 1.0), rng.uniform(0.25, 0.8)
        side = np.linspace(-h, h, 28)
        v, f = lathe(*_profile(_cap(r, -h), (np.full(28, r), side), _cap(r, h, outward=False)))
    elif kind == "cone":
        h, r, top = rng.uniform(0.5, 1.0), rng.uniform(0.3, 0.8), rng.uniform(0.0, 0.6)
        side = np.linspace(-h, h, 28)
        side_r = np.linspace(r, r * top, 28)
        v, f = lathe(*_profile(_cap(r, -h), (side_r, side), _cap(r * top, h, outward=False)))
    elif kind == "sphere":
        phi = np.linspace(0, np.pi, 33)
        v, f = lathe(np.sin(phi), -np.cos(phi))
        v = v * rng.uniform(0.5, 1.0, 3)
    elif kind == "capsule":
        r, h = rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.8)
        phi = np.linspace(0, np.pi / 2, 12)
        rr = np.concatenate([r * np.sin(phi), np.full(16, r), r * np.cos(phi)])
        zz = np.concatenate([-h - r * np.cos(phi), np.linspace(-h, h, 16), h + r * np.sin(phi)])
        v, f = lathe(rr, zz)
    elif kind == "torus":
        tube = rng.uniform(0.15, 0.45)
        u, w = np.arange(48) * (2 * np.pi / 48), np.arange(20) * (2 * np.pi / 20)
        u, w = np.meshgrid(u, w, indexing="ij")
        ring = 1.0 + tube * np.cos(w)
        v = np.stack([ring * np.cos(u), ring * np.sin(u), tube * np.sin(w)], -1).reshape(-1, 3) / (1 + tube)
        f = grid_faces(48, 20, True, True)
    elif kind == "superquadric":
        e1, e2 = rng.uniform(0.2, 1.6, 2)
        phi, theta = np.linspace(0, np.pi, 33), np.arange(N_THETA) * (2 * np.pi / N_THETA)
        phi, theta = np.meshgrid(phi, theta, indexing="ij")

        def spow(x: np.ndarray, e: float) -> np.ndarray:
            return np.sign(x) * np.abs(x) ** e

        s = spow(np.sin(phi), e1)
        v = np.stack([s * spow(np.cos(theta), e2), s * spow(np.sin(theta), e2), spow(-np.cos(phi), e1)], -1)
        v = v.reshape(-1, 3) * rng.uniform(0.4, 1.0, 3)
        f = grid_faces(33, N_THETA, False, True)
    elif kind == "lathe":
        h, n = rng.uniform(0.6, 1.0), 40
        z = np.linspace(-h, h, n)
        r = np.full(n, rng.uniform(0.3, 0.6))
        for k in range(1, 4):
            wave = k * np.pi * z / h * rng.uniform(0.5, 1.0) + rng.uniform(0, 6)
            r += rng.uniform(-0.25, 0.25) / k * np.sin(wave)
        r = np.clip(r, 0.08, 1.0)
        v, f = lathe(*_profile(_cap(r[0], -h), (r, z), _cap(r[-1], h, outward=False)))
    elif kind == "box":
        v, f = _box(rng.uniform(0.3, 1.0, 3))
    else:
        raise ValueError(f"unknown primitive {kind!r}; expected one of {PRIMITIVES}")
    return Part(np.asarray(v, np.float64), f, kind)


def _box(half: np.ndarray, n: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """A box of half-extents ``half`` with each face an n x n grid (sharp edges: faces share no vertices)."""
    s = np.linspace(-1.0, 1.0, n)
    a, b = np.meshgrid(s, s, indexing="ij")
    a, b, one = a.reshape(-1), b.reshape(-1), np.ones(n * n)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((n * n, 3))
            p[:, axis] = sign * one
            p[:, (axis + 1) % 3], p[:, (axis + 2) % 3] = a, b
            faces.append(grid_faces(n, n, False, False) + len(verts) * n * n)
            verts.append(p)
    return np.concatenate(verts) * half, np.concatenate(faces)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted smooth vertex normals (V, 3) float32 of a triangle mesh."""
    # by hand: renders need it where trimesh is absent (device_train); bit-equal to trimesh's (test_shapes)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.stack([np.bincount(f.reshape(-1), np.repeat(fn[:, k], 3), minlength=len(v)) for k in range(3)], -1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


# ---------------------------------------------------------------- deformations (local frame, about z)


def taper(v: np.ndarray, k: float) -> np.ndarray:
    """Scale x, y linearly along z (keeps rotational symmetry about z)."""
    zext = np.abs(v[:, 2]).max() + 1e-9
    s = np.maximum(1.0 + k * v[:, 2] / zext, 0.15)
    return np.stack([v[:, 0] * s, v[:, 1] * s, v[:, 2]], -1)


def twist(v: np.ndarray, angle: float) -> np.ndarray:
    """Rotate about z by ``angle`` * z / max|z|."""
    a = angle * v[:, 2] / (np.abs(v[:, 2]).max() + 1e-9)
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], -1)


def bend(v: np.ndarray, angle: float, azimuth: float) -> np.ndarray:
    """Bend the z axis into a circular arc of total ``angle`` in the plane at ``azimuth`` about z."""
    if abs(angle) < 1e-6:
        return v
    rot = Rotation.from_rotvec([0, 0, azimuth]).as_matrix()
    q = v @ rot
    zext = np.abs(q[:, 2]).max() + 1e-9
    rho = 2 * zext / angle
    theta = q[:, 2] / rho
    out = np.stack([rho - (rho - q[:, 0]) * np.cos(theta), q[:, 1], (rho - q[:, 0]) * np.sin(theta)], -1)
    return out @ rot.T


def displace(v: np.ndarray, noise: ValueNoise, amp: float, freq: float) -> np.ndarray:
    """Add a smooth random vector field (fBm per axis): lumps and dents; position-only, so crack-free."""
    p = (v.T * freq).astype(np.float32)
    d = np.stack([noise.fbm(p + 7.3 * k, 3) for k in range(3)], -1) - 0.5
    return v + 2 * amp * d


def random_deform(part: Part, rng: np.random.Generator, noise: ValueNoise, symmetric: bool) -> Part:
    """Apply random deformations (taper only for symmetric parts) in random order; returns a new Part."""
    v, names = part.vertices, []
    ops = ["taper"] if symmetric else ["taper", "twist", "bend", "noise"]
    probs = {"taper": 0.35, "twist": 0.3, "bend": 0.35, "noise": 0.3}
    for op in rng.permutation(ops):
        if rng.random() >= probs[op]:
            continue
        if op == "taper":
            v = taper(v, rng.uniform(-0.7, 0.6))
        elif op == "twist":
            v = twist(v, rng.uniform(0.6, 2.5) * rng.choice([-1, 1]))
        elif op == "bend":
            v = bend(v, rng.uniform(0.5, 2.2) * rng.choice([-1, 1]), rng.uniform(0, 2 * np.pi))
        else:
            v = displace(v, noise, rng.uniform(0.015, 0.06), rng.uniform(1.0, 3.5))
        names.append({"taper": "tapered", "twist": "twisted", "bend": "bent", "noise": "lumpy"}[op])
    return Part(v, part.faces, part.name, names)


# ---------------------------------------------------------------- objects


@dataclass
class _Builder:
    verts: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    tex: list = field(default_factory=list)
    tex_n: list = field(default_factory=list)
    part_of_face: list = field(default_factory=list)
    names: list = field(default_factory=list)
    count: int = 0

    def add(self, undeformed: Part, deformed: Part, scale: float, rotation: np.ndarray, position: np.ndarray):
        self.faces.append(deformed.faces + self.count)
        self.verts.append(deformed.vertices * scale @ rotation.T + position)
        self.tex.append(undeformed.vertices * scale)
        self.tex_n.append(vertex_normals(undeformed.vertices, undeformed.faces))
        self.part_of_face.append(np.full(len(deformed.faces), len(self.names), np.int32))
        self.names.append(" ".join([*deformed.deformations, deformed.name]))
        self.count += len(deformed.vertices)


def random_object(rng: np.random.Generator, noise: ValueNoise, symmetric: bool = False) -> ObjectMesh:
    """A random object: a union of 1-5 placed, deformed primitives; or, with ``symmetric``, a stack of
    1-3 coaxial surfaces of revolution (rotationally symmetric about its axis)."""
    b = _Builder()
    if symmetric:
        z = 0.0
        for _ in range(int(rng.choice([1, 2, 3], p=[0.35, 0.4, 0.25]))):
            part = make_primitive(str(rng.choice(REVOLUTION)), rng)
            if part.name == "sphere":  # keep it round about z
                part.vertices[:, 1] *= part.vertices[:, 0].max() / part.vertices[:, 1].max()
            deformed = random_deform(part, rng, noise, symmetric=True)
            scale = rng.uniform(0.5, 1.0)
            zmin, zmax = deformed.vertices[:, 2].min() * scale, deformed.vertices[:, 2].max() * scale
            position = np.array([0.0, 0.0, z - zmin * 0.85 if b.count else 0.0])
            b.add(part, deformed, scale, np.eye(3), position)
            z = position[2] + zmax
        axis = np.array([0.0, 0.0, 1.0])
    else:
        n_parts = int(rng.choice([1, 2, 3, 4, 5], p=[0.2, 0.3, 0.28, 0.14, 0.08]))
        for k in range(n_parts):
            part = make_primitive(str(rng.choice(PRIMITIVES)), rng)
            deformed = random_deform(part, rng, noise, symmetric=False)
            if k == 0:
                scale, position = 1.0, np.zeros(3)
                rotation = Rotation.random(random_state=rng).as_matrix()
            else:
                scale = rng.uniform(0.3, 0.75)
                allv = np.concatenate(b.verts)
                alln = vertex_normals(allv, np.concatenate(b.faces))
                i = int(rng.integers(len(allv)))
                normal = alln[i].astype(np.float64)
                if rng.random() < 0.6:  # a limb growing out along the surface normal
                    rotation = _frame_with_z(normal, rng.uniform(0, 2 * np.pi))
                    depth = -deformed.vertices[:, 2].min() * scale
                else:
                    rotation = Rotation.random(random_state=rng).as_matrix()
                    depth = np.abs(deformed.vertices).max() * scale
                position = allv[i] + normal * depth * rng.uniform(0.2, 0.8)
            b.add(part, deformed, scale, rotation, position)
        axis = None
    v = np.concatenate(b.verts)
    if not symmetric and rng.random() < 0.25:  # a global bend or twist of the whole union
        frame = Rotation.random(random_state=rng).as_matrix()
        q = v @ frame
        q = bend(q, rng.uniform(0.4, 1.5), 0.0) if rng.random() < 0.5 else twist(q, rng.uniform(0.4, 1.2))
        v = q @ frame.T
        b.names[0] = "globally warped " + b.names[0]
    if symmetric:
        tilt = Rotation.from_rotvec(rng.normal(size=3) * (0.15 if rng.random() < 0.6 else 3.0)).as_matrix()
    else:
        tilt = Rotation.random(random_state=rng).as_matrix()
    v = v @ tilt.T
    v -= (v.min(axis=0) + v.max(axis=0)) / 2
    scale = 1.0 / np.linalg.norm(v, axis=1).max()
    faces = np.concatenate(b.faces)
    v = v * scale
    return ObjectMesh(
        vertices=v, faces=faces, normals=vertex_normals(v, faces),
        tex=(np.concatenate(b.tex) * scale).astype(np.float32), tex_normals=np.concatenate(b.tex_n),
        face_part=np.concatenate(b.part_of_face), parts=b.names, symmetric=symmetric,
        axis=None if axis is None else tilt @ axis,
    )


def _frame_with_z(z: np.ndarray, spin: float) -> np.ndarray:
    """A rotation whose third column is the unit vector ``z``, spun by ``spin`` about it."""
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(spin), np.sin(spin)
    return np.stack([c * x + s * y, -s * x + c * y, z], axis=1)


def sample_surface(mesh: ObjectMesh, rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """``n`` random surface points (area-weighted) -> points (n, 3), faces (n,), barycentrics (n, 3)."""
    # not trimesh.sample (its own draws) nor trimesh at all (absent in device_train); see test_shapes
    v, f = mesh.vertices, mesh.faces
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    face = rng.choice(len(f), size=n, p=area / area.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    bary = np.stack([1 - a - b, a, b], axis=1)
    return np.einsum("mk,mkc->mc", bary, v[f[face]]), face, bary
