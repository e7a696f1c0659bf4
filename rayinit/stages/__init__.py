"""The pipeline of ``rayinit run``, one module per stage, in the order the recipe (``rayinit.run``) calls
them; each has a ``main(conf, ...)`` and a dict ``confs`` of named confs. A stage imports only earlier
stages and the infrastructure below them (``rayinit.solution``, ``geometry``, ``conventions``, ``io``,
``models``, ...), never a later stage or the recipe.

1. ``images``: the photos -> an ``ImageSet`` (upright, downscaled processing copies, focal priors,
   object boxes).
2. a. ``features``: local features and matches of every pair, verified -> the pycolmap database;
      ``matches``: the one reader of that database (verified and putative matches per pair).
   b. ``sfm``: the mapping strategies on the database; ``sfm_checks``: which registered images to
      trust -> a ``Solution`` with the checked SfM poses.
3. ``fallback``: the learned prediction for the images SfM did not pose, guided by the matches
   (``guidance``), the two-view start (``two_view``), placed into the SfM world (``align``) -> the
   candidate solutions and the matches' support of each.
4. ``refine``: bundle adjustment of each candidate's predicted poses on the verified matches, and the
   choice among them -> one ``Solution``.
5. ``confidence``: each pose's evidence as a level, and which images ``--unsupported`` writes;
   ``export``: transforms.json, sparse/0, images/, the PLY, cameras.png / .html, report.json.
"""
