"""The pipeline of ``rayinit run``: five stages, peers over shared infrastructure, in the order the recipe
(``rayinit.run``) calls them. A stage is a module or a subpackage of this package, numbered in the first
line of its (``__init__.py``'s) docstring, with a dict ``confs`` of named confs and one entry point,
``main(conf, <inputs>, <paths>) -> <output>``: ``conf`` a dict (a named conf or overrides of it: what
the stage does, e.g. refine's ``enabled``, export's ``overwrite``, ``text``, ``unsupported``), then the
earlier stages' outputs it reads, by name, then the folders it reads and writes; it returns one object.
No stage is handed or changes the run's report or timings: its output carries a ``rayinit.record.Record``
(its entries of report.json and its seconds), the recipe merges them in order and stage 5 writes them.
A subpackage's other modules are that stage's own helpers. No module of one stage imports a module of
another: what two stages share lives in one infrastructure module each outside this package (the image
set, ``rayinit.image_set``; the database, ``rayinit.database``; verification and pair screening,
``rayinit.verification``; match support and ``Starts``, ``rayinit.support``; two-view geometry,
``rayinit.two_view``; the similarity fit, ``rayinit.similarity``; ``rayinit.solution``, ``geometry``,
...), and the recipe hands each stage's output to the next (``scripts/code_layout.py`` checks it).

1. ``images``: the photos -> an ``ImageSet`` (upright processing copies, focal priors, object boxes).
2. ``sfm``: features and SfM, one stage because a cascade's later feature passes run between its
   mappings: ``sfm.features`` writes local features and verified matches of the pairs into the pycolmap
   database, then the mapping strategies on it -> ``SfMResult``; ``sfm.checks``: which registered images
   to trust. In ``--mode rays`` the recipe runs this stage without mapping (conf ``"mapping": False``)
   where the fallback or the refinement needs matches; ``sfm.from_workspace``: a COLMAP workspace's
   database and model as the stage's result.
3. ``fallback``: the learned prediction for the images SfM did not pose, guided by the matches and
   placed into the SfM world (``fallback.align``) -> ``Starts``: the candidate solutions and their support.
4. ``refine``: each start's predicted poses bundle-adjusted on the verified matches, and the one the
   matches favour kept -> ``Refined``: one ``Solution``.
5. ``export``: each pose's confidence level and which images ``--unsupported`` writes
   (``export.confidence``, run first), then transforms.json, sparse/0, images/, the PLY, cameras.png /
   .html, report.json (the run's records and its own) -> report.json's dict as written.

``Solution.info`` carries each pose's evidence from the stage that found it to stage 5's grades and
report.json: "merge" (stage 3's alignment: the intrinsics' source per image), "refine" (stage 4, per
image), "guided" (the kept start's guided support, stage 3's, put there by stage 4) and "sfm_checks"
(stage 2's per-image checks, put there by the recipe).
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
