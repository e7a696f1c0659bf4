"""Which image pairs a learned matcher runs on: every pair up to ``exhaustive_up_to`` images; above,
each image's ``retrieval`` most similar images by a cheap signal from the features already extracted
(mutual nearest neighbours among each image's ``keypoints`` strongest descriptors), and, where the file
names number the images in order (frames of a video: ``frame_00042.jpg``), its ``sequential``
neighbours on each side, the retrieval then choosing loop candidates beyond them.

Pairs are (i, j) with i < j, indices into the image list, sorted.
"""

from __future__ import annotations

import itertools
import re

import numpy as np

# exhaustive_up_to: the default features' every-pair range (measured: BENCHMARKS.md section 13);
# retrieval and sequential: pairs per image above it
confs = {"default": {"exhaustive_up_to": 12, "retrieval": 6, "sequential": 2, "keypoints": 256,
                     "min_cossim": 0.8}}
_NUMBERED = re.compile(r"^(.*?)(\d+)\D*$")


def numbered_in_order(names: list[str]) -> bool:
    """Whether the file names (their stems) share one prefix and end in a frame number that increases with
    the list's order (the frames of a video, or photos numbered as shot)."""
    found = [_NUMBERED.match(name.rsplit(".", 1)[0]) for name in names]
    if len(names) < 3 or not all(found):
        return False
    prefixes, numbers = {m.group(1) for m in found}, [int(m.group(2)) for m in found]
    return len(prefixes) == 1 and all(a < b for a, b in itertools.pairwise(numbers))


def similarity(descriptors: list, scores: list | None, keypoints: int, min_cossim: float) -> np.ndarray:
    """(N, N) co-visibility signal: mutual nearest neighbours (cosine > ``min_cossim``) between the
    ``keypoints`` strongest (by ``scores``; else the first) L2-normalised descriptors of each pair."""
    import torch
    from tqdm import tqdm

    kept = []
    for k, d in enumerate(descriptors):
        d = torch.as_tensor(d, dtype=torch.float32)
        if scores is not None and len(d) > keypoints:
            d = d[torch.as_tensor(scores[k]).reshape(-1).argsort(descending=True)[:keypoints]]
        kept.append(torch.nn.functional.normalize(d[:keypoints], dim=1))
    n = len(kept)
    out = np.zeros((n, n))
    for i, j in tqdm(itertools.combinations(range(n), 2), total=n * (n - 1) // 2, desc="pair selection",
                     unit="pair", disable=None, leave=False):
        if len(kept[i]) == 0 or len(kept[j]) == 0:
            continue
        sim = kept[i] @ kept[j].T
        best_j, best_i = sim.max(dim=1), sim.argmax(dim=0)
        mutual = best_i[best_j.indices] == torch.arange(len(kept[i]))
        out[i, j] = out[j, i] = int((mutual & (best_j.values > min_cossim)).sum())
    return out


def select(conf: dict, names: list[str], descriptors: list | None = None,
           scores: list | None = None) -> list[tuple[int, int]]:
    """The pairs to match among ``names`` (module docstring); ``descriptors`` (and ``scores``) per image
    are needed only above ``exhaustive_up_to`` images."""
    n = len(names)
    if n <= conf["exhaustive_up_to"]:
        return list(itertools.combinations(range(n), 2))
    if descriptors is None:
        raise ValueError(f"choosing pairs among {n} images needs their descriptors")
    chosen: set[tuple[int, int]] = set()
    window = conf["sequential"] if numbered_in_order(names) else 0
    for i in range(n):
        chosen |= {(i, j) for j in range(i + 1, min(n, i + window + 1))}
    sim = similarity(descriptors, scores, conf["keypoints"], conf["min_cossim"])
    for i in range(n):
        near = np.abs(np.arange(n) - i) <= window  # itself and its neighbours: not candidates
        order = [j for j in np.argsort(-sim[i], kind="stable") if not near[j]]
        chosen |= {(min(i, j), max(i, j)) for j in order[: conf["retrieval"]]}
    return sorted(chosen)
