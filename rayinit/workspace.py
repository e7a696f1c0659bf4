"""The work folder's surroundings: room for it, checked before SfM starts (pycolmap aborts the whole
process, exit 134, no clean-up, when its SQLite database meets a full disk), no empty folder of
torch's left beside it, and ``session``: the work folder of a command (``rayinit run``, the pipelines/
scripts) with what killed processes left behind removed first.

The estimate is an upper bound from the number of images and the SIFT feature limit: each image's
keypoints (6 float32) and descriptors (128 bytes) in two databases (SfM, and the matches the learned
path and the refinement use), its keypoints again in each SfM strategy's model, two match lists per
pair (matches and verified inliers, 8 bytes a match), and room for SQLite's journal and small files.
"""

from __future__ import annotations

import contextlib
import getpass
import logging
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

from rayinit.io.atomic import (
    free_bytes,
    mount_point,
    remove_leftovers,
    remove_stale_work_folders,
    size_text,
    work_folder,
)

log = logging.getLogger("rayinit")

FEATURE_BYTES = 152 * 2 + 24 * 4  # per feature of an image: two databases, four strategies' models
MATCH_BYTES = 16  # per feature of a pair: matches and verified inliers
SLACK_BYTES = 16 << 20


def bytes_needed(n_images: int, max_features: int) -> int:
    """Upper bound of what SfM, matching and refinement write into the work folder for ``n_images``."""
    pairs = n_images * (n_images - 1) // 2
    return n_images * max_features * FEATURE_BYTES + pairs * max_features * MATCH_BYTES + SLACK_BYTES


def check(work: str | os.PathLike, n_images: int, max_features: int) -> None:
    """OSError (one line: what is needed, what is free, where) when the disk holding ``work`` has less
    room than ``bytes_needed``."""
    need, free = bytes_needed(n_images, max_features), free_bytes(work)
    if free < need:
        raise OSError(f"the work folder {work} needs up to {size_text(need)} for {n_images} images but its "
                      f"disk ({mount_point(Path(work))}) has {size_text(free)} free: free some space or set "
                      "TMPDIR to a folder on another disk")


def torch_cache_dir() -> Path:
    """Where torch puts its inductor cache by default (``torch._inductor.runtime.cache_dir_utils``, whose
    import alone makes the folder, so named here as torch names it)."""
    try:
        user = getpass.getuser()
    except (KeyError, ModuleNotFoundError, OSError):
        user = f"uid_{os.getuid()}"
    return Path(tempfile.gettempdir()) / ("torchinductor_" + re.sub(r'[\\/:*?"<>|]', "_", user))


@contextlib.contextmanager
def no_empty_torch_cache() -> Iterator[None]:
    """Remove the empty ``$TMPDIR/torchinductor_<user>`` folder that torch makes at the first optimiser
    step (guidance), unless it was there before or ``TORCHINDUCTOR_CACHE_DIR`` names the user's own."""
    given = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    path = torch_cache_dir()
    existed = path.exists()
    try:
        yield
    finally:
        if given is None and not existed:
            with contextlib.suppress(OSError):
                path.rmdir()  # only where empty: a cache torch filled stays
            if os.environ.get("TORCHINDUCTOR_CACHE_DIR") == str(path):  # set by torch on the way
                del os.environ["TORCHINDUCTOR_CACHE_DIR"]


def tidy(out_dir: str | os.PathLike) -> None:
    """Remove what killed processes of this machine left: partial outputs of ``out_dir`` (an old OUT a
    killed ``--overwrite`` had set aside is moved back) and work folders; a warning line each."""
    for line in remove_leftovers(out_dir) + remove_stale_work_folders():
        log.warning("%s", line)


@contextlib.contextmanager
def session() -> Iterator[Path]:
    """A command's work folder (``rayinit.io.atomic.work_folder``: removed on every way out, Ctrl-C and
    SIGTERM included where ``rayinit.cli.guarded`` runs the command; named so that the next command
    removes it after a SIGKILL), without torch's empty cache folder left behind."""
    with work_folder() as tmp, no_empty_torch_cache():
        yield Path(tmp)
