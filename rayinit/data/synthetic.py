"""Procedural multi-view renders with exact cameras: random object, texture, background, light and rig.

``synthesize(seed, n_views)`` is the entry point. Rendering casts one ray per pixel centre (j + 0.5, i + 0.5)
(``rayinit.data.raycast``: open3d's embree where it is installed, else torch), shades with Lambert +
hemispheric ambient + optional Blinn-Phong highlight and cast shadows, and fills the background from a
direction-dependent environment, so every view agrees with its camera (internal convention,
``rayinit.conventions``) to float32 precision. "Same seed, same bytes" holds for one backend.

Two scene styles: "floating" (the object alone in an environment at infinity, any orientation) and
"capture" (``rayinit.data.capture``: the object upright on a table or floor in a room, with props,
cast shadows on them, mostly seen from a hand-held arc). Both are ray-cast as one triangle scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from rayinit.conventions import intrinsics_matrix, world_to_camera_from_centers
from rayinit.data import STYLES
from rayinit.data.capture import Surroundings, furnish, upright
from rayinit.data.raycast import Raycaster, make_raycaster
from rayinit.data.shapes import ObjectMesh, random_object, sample_surface
from rayinit.data.textures import (
    Environment,
    FlatEnvironment,
    Material,
    ValueNoise,
    mat3,
    random_environment,
    random_material,
    sample_photos,
)
from rayinit.metrics import umeyama
from rayinit.scene import Cameras

RIGS = ("turntable", "hemisphere", "sphere", "handheld")
GivenObject = tuple[ObjectMesh, list[Material]]  # an object to render instead of the random one
FLOATING_RIGS = (("turntable", "hemisphere", "sphere"), (0.4, 0.35, 0.25))  # rig=None: (rigs, odds)
CAPTURE_RIGS = (("handheld", "turntable", "hemisphere"), (0.7, 0.15, 0.15))
HANDHELD_ARC_DEG = (30.0, 120.0)
CAPTURE_MIN_ELEVATION_DEG = 8.0  # capture: cameras at least this far above the object centre's horizon
CAPTURE_MIN_LIGHT_DEG = 25.0  # capture: the key light at least this high
SYMMETRIC_FRACTION = 0.12
FOV_RANGE_DEG = (30.0, 70.0)
WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class SyntheticViews:
    """N rendered views of one random object.

    ``images`` (N, H, W, 3) uint8, ``masks`` (N, H, W) bool, ``boxes`` (N, 4) float [x0, y0, x1, y1] in
    pixel-edge coordinates (mask columns 3..7 -> x0 = 3, x1 = 8; NaN for an empty mask), ``cameras``
    (internal convention), ``meta`` (JSON-serialisable: seed, rig, object, parts, symmetric, ...),
    ``depths`` (N, H, W) float32 camera z of the first surface hit (the object, or in the "capture" style
    also the ground and room; 0 where none), ``points`` (M, 3) world surface samples of the object with
    ``point_colors`` (M, 3) uint8 albedo.
    """

    images: np.ndarray
    masks: np.ndarray
    boxes: np.ndarray
    cameras: Cameras
    meta: dict
    depths: np.ndarray | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None


@dataclass
class Light:
    """A directional key light (unit ``direction`` towards it, optional cast shadows), a dimmer shadowless
    fill light, hemispheric ambient (brighter facing world +z) and an optional Blinn-Phong highlight."""

    direction: np.ndarray
    color: np.ndarray
    ambient: float
    diffuse: float
    fill_direction: np.ndarray
    fill: float
    specular: float = 0.0
    shininess: float = 32.0
    shadows: bool = True

    def describe(self) -> dict:
        return {"direction": np.round(self.direction, 4).tolist(), "ambient": round(self.ambient, 3),
                "fill": round(self.fill, 3), "specular": round(self.specular, 3), "shadows": self.shadows}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def random_light(rng: np.random.Generator) -> Light:
    """A key light mostly from above, a fill light roughly opposite, random ambient, sometimes a highlight."""
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.3 if rng.random() < 0.8 else d[2]
    d = _unit(d)
    color = 1.0 - 0.25 * rng.random(3) * (rng.random() < 0.4)
    ambient = rng.uniform(0.3, 0.5)
    fill_dir = _unit(-d + rng.normal(0, 0.5, 3))
    return Light(direction=d, color=color.astype(np.float32), ambient=ambient,
                 diffuse=rng.uniform(0.75, 1.0) * (1.15 - ambient), fill_direction=fill_dir,
                 fill=rng.uniform(0.1, 0.35), specular=rng.uniform(0.1, 0.5) * (rng.random() < 0.35),
                 shininess=rng.uniform(8, 64), shadows=bool(rng.random() < 0.8))


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """Vertices (H, 3) of the convex hull of ``vertices`` (V, 3)."""
    return vertices[ConvexHull(vertices).vertices]


@dataclass
class SynthScene:
    """A built scene: the object's mesh, one material per part, environment, light, optional
    ``surroundings`` (ground, room, props: the "capture" style) and the ray-casting scene of all their
    triangles, object faces first (reused across all views of the scene). Per-point work is
    channel-first (3, M), see ``rayinit.data.textures``."""

    mesh: ObjectMesh
    materials: list[Material]
    environment: Environment
    light: Light
    surroundings: Surroundings | None = None
    raycaster: Raycaster = field(init=False, repr=False)

    def __post_init__(self) -> None:
        meshes, self._materials, self._n_object = [self.mesh], list(self.materials), len(self.mesh.faces)
        if self.surroundings is not None:
            meshes.append(self.surroundings.mesh)
            self._materials += self.surroundings.materials
            self._occluders = self._n_object + self.surroundings.occluder_faces
        starts = np.cumsum([0, *(len(m.vertices) for m in meshes[:-1])])
        first_part = np.cumsum([0, *(len(m.parts) for m in meshes[:-1])])
        faces = np.concatenate([m.faces + s for m, s in zip(meshes, starts, strict=True)])
        self._faces = np.ascontiguousarray(faces.T.astype(np.int32))
        self._face_part = np.concatenate([m.face_part + p for m, p in zip(meshes, first_part, strict=True)])
        for name in ("normals", "tex", "tex_normals"):
            attr = np.concatenate([getattr(m, name) for m in meshes])
            setattr(self, f"_{name}", np.ascontiguousarray(attr.T.astype(np.float32)))
        self._vertices = np.concatenate([m.vertices for m in meshes])
        self._hull = np.ascontiguousarray(hull_points(self.mesh.vertices).T)
        self.raycaster = make_raycaster(self._vertices, faces)

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """All triangles of the scene: vertices (V, 3), faces (F, 3), the object's first."""
        return self._vertices, self._faces.T

    @property
    def hull_points(self) -> np.ndarray:
        """Vertices of the object's convex hull (H, 3): the same image bounding boxes as the mesh."""
        return self._hull.T

    def describe(self) -> dict:
        parts = [f"{name} ({mat.name})" for name, mat in zip(self.mesh.parts, self.materials, strict=True)]
        out = {"object": self.mesh.describe(), "parts": parts, "symmetric": self.mesh.symmetric,
               "symmetry_axis": None if self.mesh.axis is None else np.round(self.mesh.axis, 6).tolist(),
               "background": self.environment.name, "light": self.light.describe(),
               "n_faces": int(len(self.mesh.faces))}
        if self.surroundings is not None:
            out.update(background="room", **self.surroundings.description)
        return out

    def albedo(self, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Albedo (3, M) float32 at surface points: face indices (M,), barycentrics (3, M) float32."""
        fv = self._faces[:, faces]
        tex = _interp(self._tex, fv, bary)
        part = self._face_part[faces]
        out = np.empty((3, len(faces)), np.float32)
        for k, mat in enumerate(self._materials):
            sel = np.flatnonzero(part == k) if len(self._materials) > 1 else slice(None)
            tn = _interp(self._tex_normals, fv[:, sel], bary[:, sel]) if mat.needs_normal else None
            out[:, sel] = mat.albedo(tex[:, sel], tn)
        return out

    def render(self, cameras: Cameras) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render world-to-camera OpenCV ``cameras`` (all the same size) -> images (N, H, W, 3) uint8,
        masks (N, H, W) bool (the object), depths (N, H, W) float32 (camera z of the first hit, else 0).

        Without surroundings, rays go through the pixel centres inside each view's projected bounding box
        of the mesh, and the background is evaluated at the centres of 2 x 2 pixel blocks and upsampled
        (a soft backdrop); with them, through every pixel centre.
        """
        n = len(cameras)
        w, h = (int(v) for v in cameras.sizes[0])
        if not (cameras.sizes == cameras.sizes[0]).all():
            raise ValueError("all cameras of one render call must have the same image size")
        ids, origins, dirs = [], [], []
        for i in range(n):
            rows, cols = self._window(cameras, i, w, h)
            ids.append((i * h + rows[:, None]) * w + cols)
            # direction R^T K^-1 (j + 0.5, i + 0.5, 1): camera z = 1, so the hit distance is the depth
            A = (cameras.R[i].T @ np.linalg.inv(cameras.K[i])).astype(np.float32)
            u = (cols + 0.5).astype(np.float32)[None, :, None]
            v = (rows + 0.5).astype(np.float32)[:, None, None]
            dirs.append((u * A[:, 0] + v * A[:, 1] + A[:, 2]).reshape(-1, 3))
            origins.append(np.broadcast_to(cameras.centers[i].astype(np.float32), dirs[-1].shape))
        ids = np.concatenate([x.reshape(-1) for x in ids])
        rays = np.concatenate([np.concatenate(origins), np.concatenate(dirs)], axis=1)
        hits = self.raycaster.cast_rays(rays)
        t_hit = hits["t_hit"]
        hit = np.flatnonzero(np.isfinite(t_hit))
        images = self._background(cameras, w, h).reshape(-1, 3)
        masks = np.zeros(n * h * w, bool)
        depths = np.zeros(n * h * w, np.float32)
        if len(hit):
            r = rays[hit]
            o, d = np.ascontiguousarray(r[:, :3].T), np.ascontiguousarray(r[:, 3:].T)
            images[ids[hit]] = self._shade(hit, o, d, t_hit[hit], hits).T
            on_object = hit if self.surroundings is None else hit[hits["primitive_ids"][hit] < self._n_object]
            masks[ids[on_object]] = True
            depths[ids[hit]] = t_hit[hit]
        rgb = cv2.convertScaleAbs(images.reshape(n * h, w, 3), alpha=255.0)  # round and saturate to uint8
        return rgb.reshape(n, h, w, 3), masks.reshape(n, h, w), depths.reshape(n, h, w)

    def _background(self, cameras: Cameras, w: int, h: int) -> np.ndarray:
        """World-to-camera OpenCV cameras -> environment colours (N, H, W, 3) float32, evaluated at the
        centres of 2 x 2 pixel blocks and upsampled."""
        n, env = len(cameras), self.environment
        if isinstance(env, FlatEnvironment):
            return np.broadcast_to(env.color, (n, h, w, 3)).copy()
        hw, hh = (w + 1) // 2, (h + 1) // 2
        jj, ii = np.meshgrid(np.arange(hw) * 2.0 + 1.0, np.arange(hh) * 2.0 + 1.0)
        grid = np.stack([jj.reshape(-1), ii.reshape(-1), np.ones(hw * hh)])
        dirs = np.concatenate([_unit_rows(mat3(cameras.R[i].T @ np.linalg.inv(cameras.K[i]), grid))
                               for i in range(n)], axis=1).astype(np.float32)
        half = np.ascontiguousarray(env(dirs).reshape(3, n, hh, hw).transpose(1, 2, 3, 0))
        return np.stack([cv2.resize(half[i], (w, h), interpolation=cv2.INTER_LINEAR) for i in range(n)])

    def _window(self, cameras: Cameras, i: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
        """World-to-camera OpenCV cameras -> pixel rows and columns of the bounding box (+1 px) of the
        projected mesh in view i (from the vertices of its convex hull: the same box); the whole image
        when the scene has surroundings."""
        if self.surroundings is not None:
            return np.arange(h), np.arange(w)
        x = mat3(cameras.K[i] @ cameras.R[i], self._hull) + (cameras.K[i] @ cameras.t[i])[:, None]
        if (x[2] <= 1e-6).any():
            return np.arange(h), np.arange(w)
        u, v = x[0] / x[2], x[1] / x[2]
        c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, w)
        r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, h)
        return np.arange(r0, max(r1, r0)), np.arange(c0, max(c1, c0))

    def _shade(self, hit: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray, hits: dict) -> np.ndarray:
        """Colours (3, M) of ray hits: origins o (3, M), directions d (3, M), ray parameters t (M,)."""
        light = self.light
        faces = hits["primitive_ids"][hit].astype(np.int64)
        uv = np.ascontiguousarray(hits["primitive_uvs"][hit].T)
        bary = np.stack([1.0 - uv[0] - uv[1], uv[0], uv[1]])
        normal = _unit_rows(_interp(self._normals, self._faces[:, faces], bary))
        normal *= -np.sign((normal * d).sum(axis=0) + 1e-12)  # two-sided: face the camera
        ldir = light.direction.astype(np.float32)
        ndl = np.maximum(mat3(ldir, normal), 0.0)
        if light.shadows:
            lit = np.flatnonzero(ndl > 0)
            geo = hits["primitive_normals"][hit[lit]]
            geo *= np.sign(np.einsum("mj,j->m", geo, ldir) + 1e-12)[:, None]
            shadow_rays = np.empty((len(lit), 6), np.float32)
            shadow_rays[:, :3] = (o[:, lit] + d[:, lit] * t[lit]).T + 2e-3 * geo
            shadow_rays[:, 3:] = ldir
            ndl[lit[self._occluded(shadow_rays)]] = 0.0
        fill = np.maximum(mat3(light.fill_direction, normal), 0.0)
        shade = light.ambient * (0.75 + 0.25 * normal[2]) + light.diffuse * ndl + light.fill * fill
        color = self.albedo(faces, bary) * shade * light.color[:, None]
        if light.specular:
            half = _unit_rows(ldir[:, None] - _unit_rows(d))
            spec = light.specular * np.maximum((normal * half).sum(axis=0), 0.0) ** light.shininess
            if self.surroundings is not None:  # highlights on the object only
                spec *= faces < self._n_object
            color += (spec * (ndl > 0)) * light.color[:, None]
        return color

    def _occluded(self, rays: np.ndarray) -> np.ndarray:
        """Whether shadow rays (M, 6) hit a shadow caster: any face, or with surroundings the object, table
        and props (the first hit: the room encloses them all)."""
        if self.surroundings is None:
            return self.raycaster.test_occlusions(rays)
        hits = self.raycaster.cast_rays(rays)
        return np.isfinite(hits["t_hit"]) & (hits["primitive_ids"] < self._occluders)


def _interp(attr: np.ndarray, fv: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex attributes (3, V) at faces' vertices fv (3, M) -> (3, M)."""
    b0, b1, b2 = bary
    return np.stack([a.take(fv[0]) * b0 + a.take(fv[1]) * b1 + a.take(fv[2]) * b2 for a in attr])


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """Columns of (3, M) scaled to unit length."""
    return x / (np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]) + 1e-30)


def build_scene(seed: int, photo_dir=None, given: GivenObject | None = None) -> SynthScene:
    """Build the random scene (object, materials, background, light) of ``seed``; deterministic.
    ``given``: that object and its materials instead of the random ones (see ``_object_and_look``)."""
    mesh, materials, environment, light, _ = _object_and_look(seed, photo_dir, given)
    return SynthScene(mesh, materials, environment, light)


def _object_and_look(seed: int, photo_dir, given: GivenObject | None = None
                     ) -> tuple[ObjectMesh, list[Material], Environment, Light, list]:
    """The object, its materials, background and light of ``seed``, and the photos drawn for it. With
    ``given`` (a mesh and one material per part, e.g. ``rayinit.data.user_mesh``): that object, with the
    background, light and photos drawn from a stream of their own (the random objects' scenes unchanged)."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if given is not None:
        rng = np.random.default_rng([seed, 4])
        noise = ValueNoise(rng)
        photos = sample_photos(rng, photo_dir)
        return given[0], list(given[1]), random_environment(rng, noise, photos), random_light(rng), photos
    rng = np.random.default_rng([seed, 0])
    noise = ValueNoise(rng)
    photos = sample_photos(rng, photo_dir)
    symmetric = bool(rng.random() < SYMMETRIC_FRACTION)
    mesh = random_object(rng, noise, symmetric=symmetric)
    if not symmetric and rng.random() < 0.3:
        shared = random_material(rng, noise, photos)
        materials = [shared] * len(mesh.parts)
    else:
        materials = [random_material(rng, noise, photos, symmetric=symmetric) for _ in mesh.parts]
    environment = random_environment(rng, noise, photos)
    return mesh, materials, environment, random_light(rng), photos


def build_capture_scene(seed: int, n_views: int, size: int = 224, rig: str | None = None, photo_dir=None,
                        max_arc_deg: float | None = None, given: GivenObject | None = None
                        ) -> tuple[SynthScene, Cameras, dict]:
    """The "capture" scene of ``seed`` and its world-to-camera OpenCV cameras: the object of ``build_scene``
    (or ``given``) upright on its ground, cameras above that ground (``rig`` None: hand-held arc 70%,
    turntable or hemisphere), room and props around them (``rayinit.data.capture.furnish``), the key light
    from above with shadows. A ``given`` object's turn is in the description: "object_to_world" R, T with
    X_world = R X_given + T."""
    mesh, materials, _, light, photos = _object_and_look(seed, photo_dir, given)
    rng, rig_rng = np.random.default_rng([seed, 3]), np.random.default_rng([seed, 1])
    resting = upright(mesh, rng)
    kind = str(rig_rng.choice(CAPTURE_RIGS[0], p=CAPTURE_RIGS[1])) if rig is None else rig
    cameras, rig_info = sample_rig(rig_rng, hull_points(resting.vertices), n_views, size, kind,
                                   min_elevation_deg=CAPTURE_MIN_ELEVATION_DEG, max_arc_deg=max_arc_deg)
    if given is not None:  # a rigid turn and shift, recovered exactly from the vertices
        _, R, T = umeyama(mesh.vertices, resting.vertices, with_scale=False)
        rig_info["object_to_world"] = {"rotation": R.tolist(), "translation": T.tolist()}
    mesh = resting
    room = furnish(rng, mesh, cameras.centers, photos)
    d = light.direction
    elevation = max(np.arcsin(min(abs(d[2]), 1.0)), np.radians(CAPTURE_MIN_LIGHT_DEG))
    horizontal = d[:2] / max(np.linalg.norm(d[:2]), 1e-12)
    light = replace(light, direction=np.array([*(np.cos(elevation) * horizontal), np.sin(elevation)]),
                    shadows=True)
    grey = FlatEnvironment(np.full(3, 0.5, np.float32))  # never seen: the room is closed
    return SynthScene(mesh, materials, grey, light, room), cameras, rig_info


# ---------------------------------------------------------------- cameras


def look_at(direction: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera OpenCV rotation of a camera looking along ``direction``, world +z up, then rolled."""
    z = direction / np.linalg.norm(direction)
    up = WORLD_UP if abs(z @ WORLD_UP) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Rotation.from_rotvec([0, 0, roll]).as_matrix() @ np.stack([x, y, z])


def fit_distance(points: np.ndarray, R: np.ndarray, target: np.ndarray, K: np.ndarray, size: tuple[int, int],
                 fill: float) -> float:
    """Distance along the optical axis (world-to-camera R looking at ``target``) at which ``points`` (M, 3)
    project within ``fill`` times the room between the principal point and each image edge."""
    q = (points - target) @ R.T
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    room_x = np.where(q[:, 0] > 0, w - cx, cx) * fill
    room_y = np.where(q[:, 1] > 0, h - cy, cy) * fill
    need = np.maximum(fx * np.abs(q[:, 0]) / room_x, fy * np.abs(q[:, 1]) / room_y) - q[:, 2]
    return float(max(need.max(), (-q[:, 2]).max() + 0.3))


def _view_directions(rng: np.random.Generator, kind: str, n: int) -> np.ndarray:
    """Unit directions from the object to the cameras (n, 3) for a rig kind."""
    if kind == "handheld":  # a partial arc, in order, elevation drifting a little
        frac = np.clip((np.arange(n) + rng.uniform(-0.25, 0.25, n)) / max(n - 1, 1), 0.0, 1.0)
        arc = np.radians(rng.uniform(*HANDHELD_ARC_DEG)) * rng.choice([-1, 1])
        azimuth = rng.uniform(0, 2 * np.pi) + arc * frac
        elevation = np.radians(rng.uniform(10, 50) + rng.uniform(-10, 10) * frac + rng.normal(0, 2, n))
    elif kind == "turntable":
        elevation = np.radians(rng.uniform(-10, 50)) + np.radians(3) * rng.normal(size=n)
        step = 2 * np.pi / n
        azimuth = rng.uniform(0, 2 * np.pi) + step * (np.arange(n) + rng.uniform(-0.2, 0.2, n))
    elif kind == "hemisphere":
        elevation = np.arcsin(rng.uniform(0.0, np.sin(np.radians(75)), n))
        azimuth = rng.uniform(0, 2 * np.pi, n)
    elif kind == "sphere":
        elevation = np.arcsin(rng.uniform(-1, 1, n))
        azimuth = rng.uniform(0, 2 * np.pi, n)
    else:
        raise ValueError(f"unknown rig {kind!r}; expected one of {RIGS}")
    return _directions(elevation, azimuth)


def _directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                     np.sin(elevation)], axis=-1)


def limit_arc(dirs: np.ndarray, max_arc_deg: float) -> np.ndarray:
    """Unit directions (n, 3) pulled towards the first along great circles, all angles to it scaled by
    one factor, so that none is more than ``max_arc_deg`` from it (unchanged if none is)."""
    angle = np.arccos(np.clip(dirs @ dirs[0], -1.0, 1.0))
    if angle.max() <= np.radians(max_arc_deg):
        return dirs
    axis = np.cross(dirs[0], dirs)
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    side = np.cross(dirs[0], [1.0, 0, 0] if abs(dirs[0, 0]) < 0.9 else [0, 1.0, 0])  # for opposite ones
    axis = np.where(norm > 1e-9, axis / np.maximum(norm, 1e-12), side / np.linalg.norm(side))
    scaled = angle * (np.radians(max_arc_deg) / angle.max())
    return Rotation.from_rotvec(axis * scaled[:, None]).apply(dirs[0])


def sample_rig(rng: np.random.Generator, points: np.ndarray, n_views: int, size: int = 224,
               kind: str | None = None, min_elevation_deg: float | None = None,
               max_arc_deg: float | None = None) -> tuple[Cameras, dict]:
    """Random world-to-camera OpenCV cameras around an object (``points`` (M, 3) on it, centred at 0).

    Field of view 30-70 deg (shared by all views 60% of the time), principal point within 3% of the
    centre, look-at jitter, roll jitter and a per-view framing: the object spans 55-95% of the room to the
    image edges (up to 115%, mostly in view, for 10% of the views). "handheld": 30-120 deg of azimuth,
    no large rolls, more varied distances. ``min_elevation_deg``: view directions below that elevation are
    mirrored and raised to it; ``max_arc_deg``: see ``limit_arc``. Returns the cameras and a description.
    """
    kind = str(rng.choice(FLOATING_RIGS[0], p=FLOATING_RIGS[1])) if kind is None else kind
    dirs = _view_directions(rng, kind, n_views)
    if min_elevation_deg is not None:
        elevation = np.maximum(np.abs(np.arcsin(np.clip(dirs[:, 2], -1, 1))), np.radians(min_elevation_deg))
        dirs = _directions(elevation, np.arctan2(dirs[:, 1], dirs[:, 0]))
    if max_arc_deg is not None:
        dirs = limit_arc(dirs, max_arc_deg)
    shared = rng.random() < 0.6
    fov = np.radians(rng.uniform(*FOV_RANGE_DEG, 1 if shared else n_views))
    f = np.broadcast_to(size / 2 / np.tan(fov / 2), (n_views,))
    pp = rng.uniform(-0.03, 0.03, (1 if shared else n_views, 2)) * size + size / 2
    pp = np.broadcast_to(pp, (n_views, 2))
    K = intrinsics_matrix(f, f, pp[:, 0], pp[:, 1])
    handheld = kind == "handheld"
    big_roll = (rng.random(n_views) < (0.0 if handheld else 0.1)) * rng.uniform(-25, 25, n_views)
    rolls = np.radians(rng.normal(0, 4, n_views) + big_roll)
    fill = np.clip(rng.uniform(0.55, 0.95) + rng.normal(0, 0.1 if handheld else 0.05, n_views), 0.45, 0.98)
    fill = np.where(rng.random(n_views) < 0.1, rng.uniform(1.0, 1.15, n_views), fill)
    targets = rng.normal(0, 0.04, (n_views, 3))
    R, centers = np.empty((n_views, 3, 3)), np.empty((n_views, 3))
    for i in range(n_views):
        R[i] = look_at(-dirs[i], rolls[i])
        dist = fit_distance(points, R[i], targets[i], K[i], (size, size), fill[i])
        centers[i] = targets[i] - dist * R[i, 2]
    cams = Cameras(R, world_to_camera_from_centers(R, centers), K, np.full((n_views, 2), size))
    return cams, {"rig": kind, "shared_intrinsics": bool(shared)}


# ---------------------------------------------------------------- top level


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes (N, 4) [x0, y0, x1, y1] in pixel-edge coordinates of masks (N, H, W); NaN where empty."""
    boxes = np.full((len(masks), 4), np.nan)
    for i, m in enumerate(masks):
        cols, rows = np.flatnonzero(m.any(axis=0)), np.flatnonzero(m.any(axis=1))
        if len(cols):
            boxes[i] = [cols[0], rows[0], cols[-1] + 1, rows[-1] + 1]
    return boxes


def synthesize(seed: int, n_views: int, size: int = 224, rig: str | None = None, photo_dir=None,
               n_points: int = 2048, style: str = "floating",
               max_arc_deg: float | None = None, given: GivenObject | None = None) -> SyntheticViews:
    """Render ``n_views`` views (``size`` x ``size``) of the random scene of ``seed``: same seed, same bytes.

    ``rig``: one of RIGS or None (random per style); ``photo_dir``: optional folder / glob / list of photos
    for textures and backgrounds (never required); ``style``: one of STYLES (module docstring);
    ``max_arc_deg``: at most this angle between the first view's direction from the object and any
    other's (``limit_arc``). The object's shape and materials depend on the seed only, not on
    ``n_views``, ``size``, ``rig`` or ``style`` (which sets it upright). ``given``: a mesh and its materials
    to render instead of the random object (``_object_and_look``). Cameras are world-to-camera OpenCV
    (internal convention).
    """
    if n_views < 1 or size < 8:
        raise ValueError(f"need n_views >= 1 and size >= 8, got {n_views}, {size}")
    if style not in STYLES:
        raise ValueError(f"unknown scene style {style!r}; expected one of {STYLES}")
    if style == "capture":
        scene, cameras, rig_info = build_capture_scene(seed, n_views, size, rig, photo_dir, max_arc_deg,
                                                       given)
    else:
        scene = build_scene(seed, photo_dir, given)
        rng = np.random.default_rng([seed, 1])
        cameras, rig_info = sample_rig(rng, scene.hull_points, n_views, size, rig, max_arc_deg=max_arc_deg)
    images, masks, depths = scene.render(cameras)
    points, colors = surface_points(scene, np.random.default_rng([seed, 2]), n_points)
    meta = {"seed": int(seed), "style": style, **rig_info, **scene.describe()}
    return SyntheticViews(images, masks, mask_boxes(masks), cameras, meta, depths, points, colors)


def surface_points(scene: SynthScene, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random surface points (n, 3) of the scene's object and their albedo (n, 3) uint8."""
    points, faces, bary = sample_surface(scene.mesh, rng, n)
    albedo = scene.albedo(faces, np.ascontiguousarray(bary.T, np.float32))
    colors = np.clip(albedo.T * 255 + 0.5, 0, 255).astype(np.uint8)
    return points, colors
