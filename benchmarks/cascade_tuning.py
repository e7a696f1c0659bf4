"""Which stronger matcher a cascade should run where the first pass leaves images out, measured on sparse
draws of the *training* scenes (the validation scenes are kept for ``rayinit benchmark``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/cascade_tuning.py --out runs/cascade_tuning.jsonl \\
        [--first xfeat-lighterglue] [--then aliked-lightglue disk-lightglue aliked-lightglue-640]
    .venv/bin/python benchmarks/cascade_tuning.py --out runs/cascade_tuning.jsonl --summary

Per draw (N = 3, 5, 8, one draw per scene and N; scenes in a fixed shuffled order, so a partial run covers
every kind): the SfM stage (``--sfm auto`` with its checks) on the first pass's matches; where it leaves
images out, each ``--then`` conf as the cascade's later pass on a copy of that database
(``rayinit.stages.sfm.features.stronger_pass`` on ``cascade_pairs``, screening, mapping and the checks again).
One JSON line per draw and pass: the images posed (and passing the checks), each one's median
relative-rotation error to the other posed images against the known cameras, and the pass's seconds.
``--summary`` prints, per later pass, over the draws where the first pass left images out: images posed
before and after, how many of them are right (<= 15 deg) and wrong, draws with every image posed, and
seconds per draw.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from rayinit import benchmark, verification
from rayinit.data.splits import load_split
from rayinit.io import read_scene
from rayinit.metrics import per_image_rotation_errors
from rayinit.stages import images, sfm
from rayinit.stages.sfm import checks as sfm_checks
from rayinit.stages.sfm import features


def _smaller(name: str) -> dict:
    """The conf ``name`` at 640 px with 1024 keypoints."""
    c = features.confs[name]
    return {**c, "max_size": 640, "extractor": {**c["extractor"], "max_keypoints": 1024}}


# candidate later passes that are not confs of the stage (aliked-lightglue-640 is one)
EXTRA = {f"{name}-640": _smaller(name) for name in ("disk-lightglue",)}


def errors_of(result: sfm.SfMResult, image_set, gt_R: np.ndarray) -> dict[int, float]:
    """Median relative-rotation error (deg) of each posed image (passing the checks) to the other posed
    images."""
    if result.reconstruction is None or result.n_registered < 2:
        return {}
    rot = sfm_checks.rotations(result.reconstruction, image_set)
    ids = [int(i) for i in np.flatnonzero(result.solution.posed) if int(i) in rot]
    if len(ids) < 2:
        return {}
    errors = per_image_rotation_errors(np.array([rot[i] for i in ids]), gt_R[ids])
    return dict(zip(ids, errors.tolist(), strict=True))


def one_draw(scene, ids, first: str, then: list[str], work: Path) -> list[dict]:
    images_dir, _ = benchmark.stage_views(scene, ids, work / "input")
    image_set = images.main(images.confs["default"], images_dir, work / "work")
    order = np.argsort([scene.images[i].name for i in ids], kind="stable")
    gt_R = scene.cameras.subset(ids).R[order]
    conf = {**sfm.confs["default"], "num_threads": 1, "features": first}
    t0 = time.perf_counter()
    result = sfm.main(conf, image_set, work / "sfm")
    seconds = time.perf_counter() - t0
    rows = [{"pass": first, "errors": errors_of(result, image_set, gt_R), "seconds": seconds}]
    left = [int(i) for i in np.flatnonzero(~result.solution.posed)]
    if not left:
        return rows
    rule = features.screening_rule(first)
    for name in then:
        folder = work / f"then_{name}"
        folder.mkdir()
        database = folder / "database.db"
        shutil.copyfile(result.database, database)
        t0 = time.perf_counter()
        chosen = features.cascade_pairs(conf, database, image_set, left)
        features.stronger_pass(name, conf, image_set, database, chosen)
        verification.screen_pairs(database, image_set, rule, quiet=True)
        after = sfm.map_database(conf, image_set, database, folder)
        rows.append({"pass": name, "errors": errors_of(after, image_set, gt_R), "pairs": len(chosen),
                     "seconds": time.perf_counter() - t0})
    return rows


def collect(out: Path, n_views: list[int], seed: int, first: str, then: list[str]) -> None:
    done = set()
    if out.is_file():
        done = {(r["scene"], r["n"]) for r in map(json.loads, out.read_text().splitlines())}
    scenes = load_split("train_real").train
    with open(out, "a") as log:
        for k in np.random.default_rng(0).permutation(len(scenes)).tolist():
            folder = scenes[k]
            scene = read_scene(folder)
            for n in n_views:
                if (folder.name, n) in done or len(scene) < n:
                    continue
                ids = benchmark.draw_views(len(scene), n, seed, k, 0)
                with tempfile.TemporaryDirectory(prefix="rayinit-cascade-") as tmp:
                    rows = one_draw(scene, ids, first, then, Path(tmp))
                for row in rows:
                    row["errors"] = {str(i): round(float(e), 3) for i, e in row["errors"].items()}
                    log.write(json.dumps({"scene": folder.name, "n": n, **row}) + "\n")
                log.flush()
                print(folder.name, n, {r["pass"]: (len(r["errors"]), round(r["seconds"], 1)) for r in rows},
                      flush=True)


def summary(path: Path) -> None:
    rows = list(map(json.loads, path.read_text().splitlines()))
    draws: dict[tuple, dict] = {}
    for r in rows:
        draws.setdefault((r["scene"], r["n"]), {})[r["pass"]] = r
    first = next(iter(draws.values()))
    first_name = next(iter(first))
    triggered = {key: d for key, d in draws.items() if len(d) > 1}
    print(f"{len(draws)} draws, the first pass ({first_name}) left images out in {len(triggered)}; "
          f"first pass {np.mean([d[first_name]['seconds'] for d in draws.values()]):.1f} s per draw")
    names = sorted({p for d in triggered.values() for p in d} - {first_name})
    print("| later pass | draws | posed before -> after | right (<= 15 deg) before -> after | wrong "
          "before -> after | every image posed before -> after | s per draw |")
    print("|---|---:|---|---|---|---|---:|")
    for name in names:
        sub = [(key, d) for key, d in triggered.items() if name in d]
        stats = []
        for which in (first_name, name):
            errs = [list(d[which]["errors"].values()) for _, d in sub]
            stats.append((sum(map(len, errs)), sum(sum(e <= 15 for e in x) for x in errs),
                          sum(sum(e > 15 for e in x) for x in errs),
                          sum(len(d[which]["errors"]) == key[1] for key, d in sub)))
        secs = np.mean([d[name]["seconds"] for _, d in sub])
        print(f"| {name} | {len(sub)} | " + " | ".join(f"{a} -> {b}" for a, b in zip(*stats, strict=True))
              + f" | {secs:.1f} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--first", default="xfeat-lighterglue")
    parser.add_argument("--then", nargs="+", default=["aliked-lightglue", "disk-lightglue",
                                                      "aliked-lightglue-640"])
    parser.add_argument("--n-views", type=int, nargs="+", default=[3, 5, 8])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--summary", action="store_true")
    args = parser.parse_args()
    features.confs.update(EXTRA)
    if args.summary:
        summary(args.out)
    else:
        collect(args.out, args.n_views, args.seed, args.first, args.then)
