"""rayinit against the real nerfstudio: the rayinit-data plugin, and nerfstudio's parsers on rayinit's output.

Run by ``scripts/check_nerfstudio.sh`` with the python of a venv that has nerfstudio and rayinit. On 8
neighbouring fox photos: the plugin runs rayinit once (then loads the cache, then the output folder, never
running again); nerfstudio-data (``NerfstudioDataParser``) and ``ColmapDataParser`` load the output folder.
Each parser's cameras are compared with report.json (world-to-camera OpenCV): relative rotations (world
frame free, as every parser re-orients the world) and intrinsics, plus the centres mapped back through
``dataparser_transform`` / ``dataparser_scale``. Exit code 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from nerfstudio.data.dataparsers.colmap_dataparser import ColmapDataParserConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.data.utils.dataparsers_utils import get_train_eval_split_fraction
from PIL import Image

from rayinit import run
from rayinit.integrations import cached_run
from rayinit.integrations.nerfstudio import RayinitDataParserConfig
from rayinit.io import read_ply
from rayinit.metrics import relative_rotation_errors

FOX8 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg", "0025.jpg", "0026.jpg", "0027.jpg"]
MAX_ROTATION_DEG = 1e-4
MAX_INTRINSICS_PX = 1e-3
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

failures: list[str] = []


def check(ok: bool, what: str) -> None:
    print(("  ok    " if ok else "  FAIL  ") + what)
    if not ok:
        failures.append(what)


def compare(label: str, outputs, report: dict, checks: bool = True) -> dict:
    """Cameras of nerfstudio DataparserOutputs against report.json: max differences (checked unless not
    ``checks``)."""
    records = {r["name"]: r for r in report["images"]}
    names = [Path(p).name for p in outputs.image_filenames]
    ref = [records[n] for n in names]
    cams = outputs.cameras
    c2w = cams.camera_to_worlds.double().numpy()
    R = np.swapaxes(c2w[:, :, :3] @ OPENGL_TO_OPENCV, 1, 2)  # world-to-camera OpenCV, nerfstudio's world
    R_ref = np.array([r["R"] for r in ref])
    K = np.array([r["K"] for r in ref])
    got = torch.cat([cams.fx, cams.fy, cams.cx, cams.cy], dim=1).double().numpy()
    want = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], axis=1)
    dist = np.array([r["distortion"] for r in ref])  # k1 k2 p1 p2
    want_dist = np.concatenate([dist[:, :2], np.zeros((len(dist), 2)), dist[:, 2:]], axis=1)
    back = outputs.transform_poses_to_original_space(cams.camera_to_worlds, camera_convention="opengl")
    centres = back[:, :3, 3].double().numpy()
    centres_ref = np.array([r["center"] for r in ref])
    scale = float(np.max(np.linalg.norm(centres_ref - centres_ref.mean(axis=0), axis=1)))
    sizes = torch.cat([cams.width, cams.height], dim=1).numpy()
    result = {
        "images": len(names),
        "max_relative_rotation_deg": float(relative_rotation_errors(R, R_ref).max()),
        "max_intrinsics_px": float(np.abs(got - want).max()),
        "max_distortion": float(np.abs(cams.distortion_params.double().numpy() - want_dist).max()),
        "max_centre_error_rel": float(np.linalg.norm(centres - centres_ref, axis=1).max() / scale),
        "sizes_equal": bool((sizes == np.array([[r["width"], r["height"]] for r in ref])).all()),
    }
    print(f"{label}: {result['images']} images, "
          f"relative rotations {result['max_relative_rotation_deg']:.2e} deg, "
          f"intrinsics {result['max_intrinsics_px']:.2e} px, distortion {result['max_distortion']:.1e}, "
          f"centres {result['max_centre_error_rel']:.1e} of the rig size")
    if not checks:
        return result
    check(result["max_relative_rotation_deg"] < MAX_ROTATION_DEG, f"{label}: relative rotations < 1e-4 deg")
    check(result["max_intrinsics_px"] < MAX_INTRINSICS_PX, f"{label}: intrinsics < 1e-3 px")
    check(result["max_distortion"] < 1e-6 and result["sizes_equal"], f"{label}: distortion and sizes")
    check(result["max_centre_error_rel"] < 1e-5, f"{label}: centres through dataparser_transform")
    return result


def points_check(label: str, outputs, out_dir: Path) -> None:
    """points3D_xyz are the PLY's points in the parser's world (dataparser_transform, dataparser_scale)."""
    xyz, rgb = read_ply(out_dir / "points3D.ply")
    T = outputs.dataparser_transform.double().numpy()
    expected = (xyz @ T[:, :3].T + T[:, 3]) * outputs.dataparser_scale
    got = outputs.metadata["points3D_xyz"].double().numpy()
    same_rgb = np.array_equal(outputs.metadata["points3D_rgb"].numpy(), rgb)
    err = float(np.abs(got - expected).max()) if got.shape == expected.shape else float("inf")
    check(err < 1e-5 and same_rgb, f"{label}: {len(got)} points3D_xyz / _rgb = the PLY's (max {err:.1e})")


def plugin(data: Path, **options):
    parser = RayinitDataParserConfig(data=data, **options).setup()
    t0 = time.perf_counter()
    outputs = parser.get_dataparser_outputs("train")
    return parser, outputs, time.perf_counter() - t0


def main(fox: Path, work: Path) -> dict:
    os.environ["XDG_CACHE_HOME"] = str(work / "cache")  # the plugin's default cache, inside the check's temp
    photos = work / "photos"
    photos.mkdir()
    for name in FOX8:
        shutil.copyfile(fox / "images" / name, photos / name)
    numbers: dict = {}

    print("rayinit-data on a photo folder (runs rayinit once):")
    parser, first, seconds = plugin(photos, eval_mode="all")
    out = parser.resolved.out_dir
    check(parser.resolved.how == "ran" and out.parent == cached_run.default_cache_dir(), f"ran into {out}")
    report = json.loads((out / "report.json").read_text())
    numbers["plugin_first_call_s"] = seconds
    numbers["rayinit-data"] = compare("rayinit-data", first, report)
    points_check("rayinit-data", first, out)
    parser.get_dataparser_outputs("val")
    check(parser.resolved.out_dir == out, "a second split of the same parser reuses its load")

    def no_run(*args, **kwargs):
        raise AssertionError("rayinit.run.main was called")

    run.main, real_main = no_run, run.main
    try:
        print("rayinit-data again (cache), and on the output folder:")
        parser, cached, seconds = plugin(photos, eval_mode="all")
        numbers["plugin_cached_s"] = seconds
        same = torch.equal(cached.cameras.camera_to_worlds, first.cameras.camera_to_worlds)
        check(parser.resolved.how == "cached" and same, f"cache hit, identical cameras ({seconds:.1f} s)")
        parser, given, seconds = plugin(out, eval_mode="all")
        same = torch.equal(given.cameras.camera_to_worlds, first.cameras.camera_to_worlds)
        check(parser.resolved.how == "output" and same,
              f"output folder loaded without running ({seconds:.1f} s)")
        parser = RayinitDataParserConfig(data=out).setup()
        train, val = parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("val")
        i_train, i_eval = get_train_eval_split_fraction(list(first.image_filenames), 0.9)
        check([first.image_filenames[i] for i in i_train] == train.image_filenames
              and [first.image_filenames[i] for i in i_eval] == val.image_filenames,
              f"default split as nerfstudio's fraction split: {len(train.image_filenames)} train, "
              f"{len(val.image_filenames)} val")
        guessed = work / "guessed"
        shutil.copytree(out, guessed)
        edited = json.loads((guessed / "report.json").read_text())
        edited["images"][2]["source"] = "rays"
        (guessed / "report.json").write_text(json.dumps(edited))
        _, dropped, _ = plugin(guessed, eval_mode="all")
        _, kept, _ = plugin(guessed, eval_mode="all", keep_unsupported=True)
        check([Path(p).name for p in dropped.image_filenames] == [n for n in FOX8 if n != FOX8[2]]
              and len(kept.image_filenames) == 8,
              "an unsupported guess is left out, kept with keep_unsupported")
    finally:
        run.main = real_main

    print("rayinit-data with masks (a new run: masks are in the key), read by nerfstudio's InputDataset:")
    masks = work / "masks"
    masks.mkdir()
    mask = np.zeros((report["images"][0]["height"], report["images"][0]["width"]), np.uint8)
    mask[100:-100, 50:-50] = 255
    for name in FOX8:
        Image.fromarray(mask).save(masks / f"{Path(name).stem}.png")
    parser, masked, _ = plugin(photos, eval_mode="all", masks=masks)
    item = InputDataset(masked)[0]
    check(parser.resolved.how == "ran" and parser.resolved.out_dir != out
          and masked.mask_filenames == [masks / f"{Path(n).stem}.png" for n in FOX8]
          and np.array_equal(item["mask"][..., 0].numpy(), mask > 0), "masks reach nerfstudio's dataset")

    print("nerfstudio's own parsers on the output folder:")
    ns = NerfstudioDataParserConfig(data=out, eval_mode="all", load_3D_points=True).setup()
    outputs = ns.get_dataparser_outputs("train")
    numbers["nerfstudio-data"] = compare("nerfstudio-data (transforms.json)", outputs, report)
    points_check("nerfstudio-data", outputs, out)
    diff = float((outputs.cameras.camera_to_worlds - first.cameras.camera_to_worlds).abs().max())
    numbers["plugin_vs_nerfstudio_data_c2w"] = diff
    check(diff < 1e-5, f"rayinit-data and nerfstudio-data give the same camera_to_worlds (max {diff:.1e})")
    colmap = ColmapDataParserConfig(data=out, colmap_path=Path("sparse/0"), eval_mode="all",
                                    downscale_factor=1)
    outputs = colmap.setup().get_dataparser_outputs("train")
    numbers["colmap"] = compare("colmap (colmap_path=sparse/0)", outputs, report)
    try:
        ColmapDataParserConfig(data=out, eval_mode="all", downscale_factor=1).setup().get_dataparser_outputs()
        default_colmap = "loaded"
    except (AssertionError, ValueError, FileNotFoundError) as err:
        default_colmap = f"fails: {type(err).__name__}: {str(err).splitlines()[0]}"
    numbers["colmap_default_path"] = default_colmap
    print(f"colmap with its default colmap_path=colmap/sparse/0: {default_colmap}")
    numbers["layout_probe"] = layout_probe(out, work, report)
    return numbers


def layout_probe(out: Path, work: Path, report: dict) -> dict:
    """Would a copy of the model in colmap/sparse/0 (the colmap parser's default path) be a free win? It is
    not: nerfstudio-data then assumes ns-process-data's world transform and its dataparser_transform goes
    wrong, unless transforms.json also says "applied_transform" (identity, as rayinit now writes it: the
    probe removes it first, then puts it back)."""
    print("layout probe: the output folder plus a copy of sparse/0 in colmap/sparse/0:")
    probe = work / "probe"
    shutil.copytree(out, probe)
    shutil.copytree(out / "sparse" / "0", probe / "colmap" / "sparse" / "0")
    meta = json.loads((probe / "transforms.json").read_text())
    check(meta.pop("applied_transform", None) == np.eye(4)[:3].tolist(),
          "  rayinit's transforms.json carries an identity applied_transform")
    (probe / "transforms.json").write_text(json.dumps(meta))  # the probe: first without it
    colmap = ColmapDataParserConfig(data=probe, eval_mode="all", downscale_factor=1).setup()
    result = {"colmap_default": compare("  colmap, default colmap_path", colmap.get_dataparser_outputs(),
                                        report)}
    ns = NerfstudioDataParserConfig(data=probe, eval_mode="all").setup().get_dataparser_outputs()
    without = compare("  nerfstudio-data, no applied_transform", ns, report, checks=False)
    result["nerfstudio_data_without_applied_transform"] = without
    wrong = without["max_centre_error_rel"]
    check(wrong > 1e-3, f"  then nerfstudio-data's dataparser_transform is wrong (centres {wrong:.2f} off)")
    meta = json.loads((probe / "transforms.json").read_text())
    meta["applied_transform"] = np.eye(4)[:3].tolist()
    (probe / "transforms.json").write_text(json.dumps(meta))
    ns = NerfstudioDataParserConfig(data=probe, eval_mode="all").setup().get_dataparser_outputs()
    result["nerfstudio_data_with_applied_transform"] = compare(
        "  nerfstudio-data, identity applied_transform", ns, report)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fox", type=Path, required=True, help="the fox scene folder (images/ inside)")
    ap.add_argument("--json", type=Path, help="also write the measured numbers here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rayinit-ns-check-") as tmp:
        measured = main(args.fox, Path(tmp))
    if args.json:
        args.json.write_text(json.dumps(measured, indent=1) + "\n")
    print(json.dumps(measured, indent=1))
    print(f"{len(failures)} check(s) failed" if failures else "all nerfstudio checks passed")
    sys.exit(1 if failures else 0)
