"""The confidence levels of stage 5 (``rayinit.stages.export``: its ``main`` grades the poses with this
module's ``main`` before it writes them): confidence per image, the evidence that placed its pose as one of
five levels (strongest first), and which images ``--unsupported`` writes (``main``).

- ``sfm``: registered by SfM and passed the checks of ``rayinit.stages.sfm.checks``; the record names the
  ``strategy`` that posed it and the ``checks`` it passed (None where SfM ran without checks).
- ``refined``: the prediction bundle-adjusted on the matches (source "rays+ba") and linked to the fixed
  images (SfM-posed, or the reference) through shared points (``anchored`` True); ``inliers_to_fixed``
  (k): its 3-D points that a fixed image also sees. The reference image that refinement held fixed is
  ``refined`` too (``reference`` True, k = its points an anchored refined image sees) when at least one
  such image exists: it is the frame the others were adjusted in.
- ``guided``: placed by the match-guided prediction (``rayinit run --guidance``) and not refined by BA:
  ``matches`` of its guidance matches lie on the guided cameras' epipolar lines (at least the run's
  ``min_inliers``), ``energy`` its epipolar energy; stage 4 (``rayinit.stages.refine``) records that
  evidence per image name in ``Solution.info["guided"]`` as ``{"energy": e, "matches": m}``.
- ``unanchored``: bundle-adjusted (source "rays+ba") in a group of images linked to each other but to no
  fixed image (``anchored`` False, k as for ``refined``): the group was fitted back onto the prediction,
  so its internal geometry is BA's but its placement in the world is the learned guess's.
- ``unsupported``: the learned guess alone; nothing in the images supports it.

Images without a pose have no confidence. ``written`` applies ``rayinit run --unsupported``: ``drop``
leaves out the levels in ``DROPPED`` (``unanchored``, ``unsupported``).
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import asdict, dataclass

import numpy as np

from rayinit.solution import Solution

log = logging.getLogger("rayinit")

LEVELS = ("sfm", "refined", "guided", "unanchored", "unsupported")
DROPPED = ("unanchored", "unsupported")  # the levels ``--unsupported drop`` leaves out
COLORS = {"sfm": "#2ca02c", "refined": "#1f77b4", "guided": "#9467bd", "unanchored": "#ff7f0e",
          "unsupported": "#d62728"}
LABELS = {"sfm": "SfM, checked", "refined": "refined by BA", "guided": "guided by matches",
          "unanchored": "BA group not anchored", "unsupported": "unsupported guess"}
POLICIES = ("drop", "keep")
# exit code of ``rayinit run`` where the outputs are written but no pose is supported by the images (every
# one unanchored or an unsupported guess): a person can look at them, a script must not train on them
NO_SUPPORT = 3


@dataclass(frozen=True)
class Confidence:
    """One image's level and the numbers behind it (fields of other levels are None)."""

    level: str
    strategy: str | None = None
    checks: list[str] | None = None
    inliers_to_fixed: int | None = None
    anchored: bool | None = None
    reference: bool | None = None
    energy: float | None = None
    matches: int | None = None

    def record(self) -> dict:
        """The report.json entry: the level and the numbers that apply."""
        return {k: v for k, v in asdict(self).items() if v is not None}


def describe(c: Confidence | None) -> str:
    """The evidence behind a level in a few words (tables, plots)."""
    if c is None:
        return "no pose"
    if c.level == "sfm":
        return f"SfM {c.strategy}, checked" if c.checks is not None else "SfM, unchecked"
    if c.level == "refined":
        return (f"BA reference, {c.inliers_to_fixed} pts to refined" if c.reference else
                f"BA, {c.inliers_to_fixed} pts to fixed")
    if c.level == "unanchored":
        return "BA group, not anchored"
    if c.level == "guided":
        return f"guided, {c.matches} matches fit" + ("" if c.energy is None else f", energy {c.energy:.2g}")
    return "learned guess alone"


def _sfm(checks: dict | None) -> Confidence:
    strategy = checks.get("strategy") if checks else None
    passed = checks.get(strategy, {}).get("checks") if strategy else None
    return Confidence("sfm", strategy=strategy, checks=sorted(passed) if passed is not None else None)


def assess(solution: Solution, names: list[str]) -> list[Confidence | None]:
    """The confidence of each image of ``solution`` (``names`` in its order; None where unposed)."""
    refine = solution.info.get("refine", {})
    refined = refine.get("images", {})
    guided = solution.info.get("guided", {})
    sfm_checks = solution.info.get("sfm_checks", {})
    anchored = any(r.get("reason") == "anchored" for r in refined.values())
    out: list[Confidence | None] = []
    for name, source in zip(names, solution.sources, strict=True):
        evidence = refined.get(name, {})
        if source == "sfm":
            out.append(_sfm(sfm_checks.get(name)))
        elif source == "rays+ba":
            linked = evidence["reason"] == "anchored"
            out.append(Confidence("refined" if linked else "unanchored",
                                  inliers_to_fixed=int(evidence["inliers_to_fixed"]), anchored=linked))
        elif source == "rays" and name == refine.get("reference") and anchored:
            out.append(Confidence("refined", inliers_to_fixed=int(evidence["inliers_to_refined"]),
                                  anchored=True, reference=True))
        elif source == "rays" and name in guided:
            energy = guided[name]["energy"]
            out.append(Confidence("guided", energy=None if energy is None else float(energy),
                                  matches=int(guided[name]["matches"])))
        elif source == "rays":
            out.append(Confidence("unsupported"))
        else:
            out.append(None)
    return out


def supported(levels: list[str | None]) -> np.ndarray:
    """Per image (its level, None where unposed): whether its pose is supported (a level not in
    ``DROPPED``)."""
    return np.array([v is not None and v not in DROPPED for v in levels], dtype=bool)


def written(confidences: list[Confidence | None], policy: str) -> np.ndarray:
    """Which images go into transforms.json / sparse/0 / images/: every posed one with ``"keep"``; with
    ``"drop"`` only the supported ones (``supported``), unless none is (then every posed image is
    written so that a person can look, and the run says so loudly and exits ``NO_SUPPORT``)."""
    if policy not in POLICIES:
        raise ValueError(f"--unsupported must be one of {', '.join(POLICIES)}, got {policy!r}")
    posed = np.array([c is not None for c in confidences], dtype=bool)
    keep = supported([c.level if c is not None else None for c in confidences])
    return keep if policy == "drop" and keep.any() else posed


def outcome(levels: list[Confidence | None], write: np.ndarray) -> dict:
    """report.json's "outcome": poses posed, supported (``supported``) and written, whether no pose is
    supported, and the exit code that says so (0, or ``NO_SUPPORT``): the one rule ``rayinit run``, the
    pipelines/ scripts and the nerfstudio plugin share."""
    kinds = [c.level if c is not None else None for c in levels]
    n_supported = int(supported(kinds).sum())
    none = n_supported == 0
    return {"posed": sum(k is not None for k in kinds), "supported": n_supported,
            "written": int(np.asarray(write, dtype=bool).sum()), "no_pose_supported": none,
            "exit_code": NO_SUPPORT if none else 0}


NO_SUPPORT_WARNING = ("no pose is supported by the images: every written pose is an unsupported learned "
                      "guess or unanchored; the outputs are there to look at, not to train on")


def verdict(prog: str, report: dict, out_dir: str | os.PathLike) -> int:
    """A command's exit code from its report's "outcome" (``outcome``), with the one line on stderr that
    says why where it is not 0."""
    code = int(report["outcome"]["exit_code"])
    if code == NO_SUPPORT:
        print(f"{prog}: no pose is supported by the images (exit code {NO_SUPPORT}): {out_dir} holds "
              "learned guesses to look at, not to train on", file=sys.stderr)
    return code


def main(policy: str, solution: Solution, names: list[str]) -> tuple[list[Confidence | None], np.ndarray]:
    """The stage: every image's confidence (``assess``, once per run) and the images to write under
    ``--unsupported policy`` (``written``), with a warning for every pose without support (an unsupported
    guess, or an unanchored BA group) written or left out."""
    levels = assess(solution, names)
    write = written(levels, policy)
    weak = [i for i, c in enumerate(levels) if c is not None and c.level in DROPPED]
    if not weak:
        return levels, write
    listed = ", ".join(names[i] for i in weak)
    what = _weak_words([levels[i].level for i in weak])
    if policy == "keep":
        log.warning("%d pose(s) are %s, written as asked (--unsupported keep): %s", len(weak), what, listed)
    elif write[weak[0]]:
        log.warning("NO pose is supported by the images: all %d are %s; they are written so that you can "
                    "look (exit code %d), but a NeRF trained on them may be wrong: %s", len(weak), what,
                    NO_SUPPORT, listed)
    else:
        log.warning("%d pose(s) are %s, left out of the outputs (--unsupported drop; report.json keeps "
                    "them): %s", len(weak), what, listed)
    return levels, write


def _weak_words(levels: list[str]) -> str:
    """What the poses without support are, in words: "unsupported learned guesses" and / or "in BA groups
    anchored to no fixed image (placed by the guess)"."""
    words = {"unsupported": "unsupported learned guesses",
             "unanchored": "in BA groups anchored to no fixed image (placed by the guess)"}
    return " or ".join(text for level, text in words.items() if level in levels)
