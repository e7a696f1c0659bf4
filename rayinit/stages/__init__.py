"""The pipeline of ``rayinit run``, one module per stage, in the order the recipe (``rayinit.run``) calls
them; each is numbered in the first line of its docstring and has a ``main(conf, ...)`` and a dict
``confs`` of named confs. A stage imports only stages of the same or an earlier number and the
infrastructure (``rayinit.solution``, ``geometry``, ``conventions``, ``epipolar``, ``guidance``, ``io``,
``models``, ...), never a later stage or the recipe (``scripts/code_layout.py`` checks it).

1. ``images``: the photos -> an ``ImageSet`` (upright processing copies, focal priors, object boxes).
2a. ``features``: local features and matches of every pair, verified -> the pycolmap database;
    ``matches``: the one reader of that database (verified and putative matches per pair).
2b. ``sfm``: the mapping strategies on the database -> ``SfMResult``; ``sfm_checks``: which registered
    images to trust; ``two_view``: the verified pairs' own relative poses (the checks' evidence, and
    the fallback's two-view start).
3. ``fallback``: the learned prediction for the images SfM did not pose, guided by the matches and
   placed into the SfM world (``align``) -> ``Starts``: the candidate solutions and their support.
4. ``refine``: each start's predicted poses bundle-adjusted on the verified matches, and the one the
   matches favour kept -> one ``Solution``.
5a. ``confidence``: each pose's evidence as a level, and which images ``--unsupported`` writes.
5b. ``export``: transforms.json, sparse/0, images/, the PLY, cameras.png / .html, report.json.
"""

import signal
import threading

import pycolmap


def quiet_logs(level: int = 3) -> None:
    """pycolmap's log (glog) goes to stderr only, never to log files in the temp folder, from ``level``
    on: 3 (set when this package is imported) fatal errors only (failures reach rayinit as exceptions or
    empty results; COLMAP's ERROR lines such as "Failed to create any sparse model" are expected outcomes
    here), 0 everything."""
    pycolmap.logging.logtostderr = True
    pycolmap.logging.minloglevel = level
    pycolmap.logging.stderrthreshold = max(level, 2)


def default_sigterm() -> None:
    """SIGTERM back to the operating system's default where Python has no handler for it: importing
    pycolmap installs glog's failure handler, which prints a C++ stack trace on SIGTERM; a library user's
    process then ends quietly (``rayinit.cli.guarded`` installs its own one-line handler)."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


quiet_logs()  # before any stage (or a script composed of them) calls pycolmap
default_sigterm()
