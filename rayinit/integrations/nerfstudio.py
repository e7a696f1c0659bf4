"""nerfstudio dataparser ``rayinit-data``: ``ns-train splatfacto rayinit-data --data PHOTOS_DIR`` poses the
photos with ``rayinit run`` (once; cached, see ``rayinit.integrations.cached_run``) and trains on them.

``--data`` is a folder of photos or a rayinit output folder (loaded as it is, nothing runs). Images whose
pose is an unsupported learned guess or unanchored are left out (count printed) unless
``--keep-unsupported True``; where no pose is supported, loading raises ``cached_run.NoSupportedPose``
(nothing but guesses to train on).
The rayinit options (``--mode``, ``--masks``, ``--bboxes``, ``--model``, ...) are those of ``rayinit
run``; masks also go to nerfstudio (black pixels are not trained on).

Poses: rayinit's world-to-camera OpenCV cameras become nerfstudio's camera-to-world OpenGL (+x right,
+y up, +z back) 3x4 ``camera_to_worlds``, then are oriented, centred and scaled as nerfstudio's own
``nerfstudio-data`` parser does (same options and defaults); ``dataparser_transform`` /
``dataparser_scale`` map rayinit's world to nerfstudio's. Intrinsics and OpenCV distortion per image,
in pixels of the images in the output folder; the SfM points become ``points3D_xyz`` / ``points3D_rgb``
(splatfacto's initial Gaussians) in the same transformed world. Train / eval splits as nerfstudio's
parsers (``--eval-mode fraction|filename|interval|all``).

Registered in rayinit's pyproject under the entry-point group ``nerfstudio.dataparser_configs``; needs
``pip install rayinit[nerfstudio]``.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

try:
    from nerfstudio.cameras import camera_utils
    from nerfstudio.cameras.cameras import Cameras, CameraType
    from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.data.utils import dataparsers_utils as splits
    from nerfstudio.plugins.registry_dataparser import DataParserSpecification
    from nerfstudio.utils.rich_utils import CONSOLE
except ImportError as err:  # pragma: no cover - depends on the environment
    raise ImportError(f"rayinit's nerfstudio plugin needs nerfstudio ({err}): pip install rayinit[nerfstudio]"
                      ) from None

import numpy as np
import torch

from rayinit.conventions import to_opengl_c2w
from rayinit.integrations import cached_run
from rayinit.run import summary_table


@dataclass
class RayinitDataParserConfig(DataParserConfig):
    """rayinit-data: photos posed by rayinit (SfM first, learned fallback), or a rayinit output folder."""

    _target: type = field(default_factory=lambda: RayinitDataParser)
    data: Path = Path()
    """A folder of photos (rayinit runs once, cached in CACHE_DIR/KEY) or a rayinit output folder."""
    keep_unsupported: bool = False
    """Also train on images whose pose is an unsupported learned guess or unanchored (left out by default;
    never where no pose is supported)."""
    cache_dir: Path | None = None
    """Folder for the cached runs (default: $XDG_CACHE_HOME/rayinit/runs, else ~/.cache/rayinit/runs)."""
    mode: Literal["auto", "rays", "sfm"] = "auto"
    """rayinit run --mode: auto (SfM, learned fallback), rays (learned only), sfm (SfM only)."""
    sfm: Literal["auto", "incremental", "incremental_fewview", "global", "global_fewview"] = "auto"
    """rayinit run --sfm: the SfM mapping strategy (auto: the checked choice among them)."""
    features: Literal["sift", "xfeat-lighterglue", "xfeat-mnn", "aliked-lightglue",
                      "disk-lightglue", "aliked-lightglue-640", "cascade", "cascade-sift"] | None = None
    """rayinit run --features: local features and matcher of every image pair (None: rayinit's default)."""
    refine: bool = True
    """rayinit run --refine: bundle-adjust predicted poses on the matches."""
    bboxes: Path | None = None
    """rayinit run --bboxes: JSON list of object boxes, one per image in sorted name order."""
    masks: Path | None = None
    """rayinit run --masks: object masks (same stem as the images); nerfstudio trains only inside them."""
    model: str = "default"
    """rayinit run --model: learned model name or path."""
    method: Literal["diffusion", "regression"] = "diffusion"
    """rayinit run --method."""
    samples: int = 1
    """rayinit run --samples."""
    guidance: Literal["final", "sampler", "off"] = "final"
    """rayinit run --guidance: match guidance of the learned prediction."""
    steps: int | None = None
    """rayinit run --steps: DDIM steps of the diffusion model (None: 10; 0: the full DDPM)."""
    device: str = "cpu"
    """rayinit run --device (for the learned model)."""
    seed: int = 0
    """rayinit run --seed."""
    fast: bool = False
    """rayinit run --fast: smaller processing copies, SIFT with fewer features (unless --features)."""
    scale_factor: float = 1.0
    """How much to scale the camera origins by (as nerfstudio-data)."""
    scene_scale: float = 1.0
    """How much to scale the region of interest by (as nerfstudio-data)."""
    orientation_method: Literal["pca", "up", "vertical", "none"] = "up"
    """The method to use for orientation (as nerfstudio-data)."""
    center_method: Literal["poses", "focus", "none"] = "poses"
    """The method to use to center the poses (as nerfstudio-data)."""
    auto_scale_poses: bool = True
    """Scale the poses to fit in a +/- 1 box (as nerfstudio-data)."""
    eval_mode: Literal["fraction", "filename", "interval", "all"] = "fraction"
    """Train / eval split (as nerfstudio-data): fraction, filename (train/eval in names), interval, all."""
    train_split_fraction: float = 0.9
    """Share of images for training with eval-mode fraction."""
    eval_interval: int = 8
    """Every n-th image is for eval with eval-mode interval."""
    load_3D_points: bool = True
    """Hand the SfM points to the model (splatfacto initialises Gaussians on them)."""


class RayinitDataParser(DataParser):
    """Poses from rayinit (module docstring); the run / load happens once per parser, for all splits."""

    config: RayinitDataParserConfig

    def __init__(self, config: RayinitDataParserConfig):
        super().__init__(config)
        self._loaded: cached_run.Loaded | None = None
        self._masks: list[Path] | None = None
        self.resolved: cached_run.Resolved | None = None

    def _load(self) -> cached_run.Loaded:
        if self._loaded is not None:
            return self._loaded
        config = self.config
        t0 = time.perf_counter()
        options = cached_run.RunOptions.from_config(config)
        resolved = cached_run.resolve(config.data, options, config.cache_dir)
        seconds = time.perf_counter() - t0
        said = {"output": f"loading the rayinit output folder {resolved.out_dir} (nothing runs)",
                "cached": f"using the cached rayinit run {resolved.out_dir} (same images and options)",
                "ran": f"rayinit run {config.data} -> {resolved.out_dir} in {seconds:.1f} s"}
        CONSOLE.print(f"[bold green]rayinit:[/bold green] {said[resolved.how]}")
        loaded = cached_run.load(resolved.out_dir, config.keep_unsupported)
        CONSOLE.print(summary_table(loaded.report), markup=False, highlight=False)
        if loaded.left_out:
            CONSOLE.print(f"[bold yellow]rayinit: left out {len(loaded.left_out)} image(s) whose pose is an "
                          f"unsupported learned guess or unanchored: {', '.join(loaded.left_out)} (keep "
                          "them with rayinit-data --keep-unsupported True)")
        sources = Counter(r["source"] for r in loaded.records)
        points = 0 if loaded.scene.points is None else len(loaded.scene.points)
        CONSOLE.print(f"rayinit: {len(loaded.scene)} images for nerfstudio ("
                      + ", ".join(f"{c} {s}" for s, c in sources.items()) + f"), {points} SfM points")
        masks = config.masks
        if masks is not None:
            self._masks = cached_run.mask_paths(masks, loaded, resolved.out_dir / "masks_upright")
        elif loaded.scene.masks is not None and all(m is not None for m in loaded.scene.masks):
            self._masks = list(loaded.scene.masks)
        self._loaded, self.resolved = loaded, resolved
        return loaded

    def _split(self, names: list[Path], split: str) -> np.ndarray:
        mode = self.config.eval_mode
        if mode == "fraction":
            i_train, i_eval = splits.get_train_eval_split_fraction(names, self.config.train_split_fraction)
        elif mode == "filename":
            i_train, i_eval = splits.get_train_eval_split_filename(names)
        elif mode == "interval":
            i_train, i_eval = splits.get_train_eval_split_interval(names, self.config.eval_interval)
        else:
            i_train, i_eval = splits.get_train_eval_split_all(names)
        if split == "train":
            return i_train
        if split in ("val", "test"):
            return i_eval
        raise ValueError(f"unknown dataparser split {split!r}")

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        loaded = self._load()
        scene, cams = loaded.scene, loaded.scene.cameras
        poses = torch.from_numpy(to_opengl_c2w(cams.R, cams.t).astype(np.float32))
        poses, transform = camera_utils.auto_orient_and_center_poses(
            poses, method=self.config.orientation_method, center_method=self.config.center_method)
        scale = 1.0 / float(torch.max(torch.abs(poses[:, :3, 3]))) if self.config.auto_scale_poses else 1.0
        scale *= self.config.scale_factor
        poses[:, :3, 3] *= scale
        idx = torch.as_tensor(self._split(list(scene.images), split), dtype=torch.long)
        K = torch.from_numpy(cams.K.astype(np.float32))
        zeros = np.zeros((len(cams), 2))
        dist = np.concatenate([cams.dist[:, :2], zeros, cams.dist[:, 2:]], axis=1)  # k1 k2 k3 k4 p1 p2
        cameras = Cameras(
            camera_to_worlds=poses[idx, :3, :4], fx=K[idx, 0, 0:1], fy=K[idx, 1, 1:2], cx=K[idx, 0, 2:3],
            cy=K[idx, 1, 2:3], width=torch.from_numpy(cams.sizes[:, :1]).int()[idx],
            height=torch.from_numpy(cams.sizes[:, 1:]).int()[idx],
            distortion_params=torch.from_numpy(dist.astype(np.float32))[idx],
            camera_type=CameraType.PERSPECTIVE)
        metadata = {}
        if self.config.load_3D_points and scene.points is not None and len(scene.points):
            xyz = torch.from_numpy(scene.points.astype(np.float32))
            xyz = (torch.cat([xyz, torch.ones_like(xyz[:, :1])], dim=1) @ transform.T) * scale
            rgb = scene.colors if scene.colors is not None else np.full((len(xyz), 3), 128, np.uint8)
            metadata = {"points3D_xyz": xyz, "points3D_rgb": torch.from_numpy(rgb.astype(np.uint8))}
        aabb = self.config.scene_scale
        return DataparserOutputs(
            image_filenames=[scene.images[i] for i in idx.tolist()],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-aabb] * 3, [aabb] * 3], dtype=torch.float32)),
            mask_filenames=[self._masks[i] for i in idx.tolist()] if self._masks is not None else None,
            dataparser_transform=transform,
            dataparser_scale=scale,
            metadata=metadata,
        )


rayinit_data = DataParserSpecification(
    config=RayinitDataParserConfig(),
    description="photos posed by rayinit (SfM first, learned fallback; cached), or a rayinit output folder")
