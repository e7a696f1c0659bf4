"""rayinit benchmark: method specs, seeded draws, scoring of the harness, outputs, resume, the quick run."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rayinit import benchmark
from rayinit.benchmark import Method, draw_views, parse_method
from rayinit.benchmark_report import aggregate
from rayinit.conventions import apply_similarity
from rayinit.io import read_scene

SMALL = {"synthetic": {"scenes": 1, "seed": 3, "views": 5, "size": 64}, "scenes": [], "split": None,
         "n_views": [3, 4], "draws": 2, "seed": 0, "run_conf": "default"}


def test_parse_method_specs():
    m = parse_method("diffusion")
    assert (m.label, m.kind, m.model) == ("ray diffusion", "diffusion", "default")
    assert parse_method("rt").model == "default_rt"
    m = parse_method("mixed=diffusion@runs/x/latest")
    assert (m.label, m.kind, m.model) == ("mixed", "diffusion", "runs/x/latest")
    assert parse_method("auto@foo").label == "rayinit run (auto) [foo]"
    with pytest.raises(ValueError, match="unknown method 'sift'"):
        parse_method("sift")
    assert parse_method("sfm").label == "SfM auto (checked)" and parse_method("sfm").model == "auto"
    m = parse_method("sfm@global_fewview")
    assert (m.label, m.kind, m.model) == ("SfM global_fewview", "sfm", "global_fewview")
    with pytest.raises(ValueError, match="unknown SfM strategy 'glomap'"):
        parse_method("sfm@glomap")
    with pytest.raises(ValueError, match="colmap takes no model"):
        parse_method("colmap@default")
    assert parse_method("constant").label == "no-information baseline"
    # +GUIDANCE: rayinit run --guidance for the pipeline kinds and the exact-match sampler
    m = parse_method("rays+off")
    assert (m.label, m.kind, m.guidance) == ("rayinit run (rays), unguided", "rays", "off")
    assert parse_method("auto+sampler@foo").label == "rayinit run (auto) [foo], guidance sampler"
    assert parse_method("exact").guidance is None and parse_method("rays").label == "rayinit run (rays)"
    with pytest.raises(ValueError, match="only auto, rays, exact take"):
        parse_method("diffusion+off")
    with pytest.raises(ValueError, match="unknown guidance 'lots'"):
        parse_method("rays+lots")
    m = parse_method("colmap:xfeat-lighterglue")
    assert (m.kind, m.features, m.label) == ("colmap", "xfeat-lighterglue", "COLMAP (xfeat-lighterglue)")
    m = parse_method("auto+off:xfeat-mnn@foo")
    assert (m.guidance, m.features, m.model) == ("off", "xfeat-mnn", "foo")
    assert m.label == "rayinit run (auto) [foo], xfeat-mnn, unguided"
    assert parse_method("sfm:sift@global").label == "SfM global, sift"
    assert parse_method("auto").features is None
    with pytest.raises(ValueError, match="take :FEATURES"):
        parse_method("diffusion:sift")
    with pytest.raises(ValueError, match="unknown features 'orb'"):
        parse_method("colmap:orb")


def test_draws_are_seeded_distinct_and_vary():
    a = draw_views(20, 5, 0, 1, 0)
    assert a == draw_views(20, 5, 0, 1, 0) and len(set(a)) == 5 and all(0 <= i < 20 for i in a)
    draws = {tuple(draw_views(20, 5, 0, 1, d)) for d in range(5)}
    assert len(draws) == 5
    assert draw_views(20, 5, 1, 1, 0) != a


def _truth(folder_of: dict, drop_first: bool = False):
    """A test method: the true cameras of the staged images, in a rotated, scaled, shifted world."""
    def func(image_set, work):
        scene = folder_of["scene"]
        names = [p.name for p in scene.images]
        idx = [names.index(im.name) for im in image_set]
        cams = scene.cameras.subset(idx)
        Q = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
        R, t = apply_similarity(cams.R, cams.t, 2.5, Q, np.array([1.0, -2.0, 0.5]))
        valid = np.ones(len(idx), bool)
        valid[0] = not drop_first
        return R, t, valid
    return func


def test_harness_scores_truth_and_missing_images(tmp_path):
    cache = tmp_path / "cache"
    scenes = benchmark.load_scenes(benchmark.resolve_conf(SMALL), cache)
    holder = {"scene": scenes[0].scene}
    methods = [Method("truth", "diffusion", func=_truth(holder)),
               Method("drop0", "diffusion", func=_truth(holder, drop_first=True))]
    out = tmp_path / "bench"
    res = benchmark.main({**SMALL, "methods": methods}, out, cache=cache, progress=False)
    g = res["aggregate"]["per_group"]["synthetic"]
    for n in (3, 4):
        assert g["truth"][n]["rot@5"] == 1.0 and g["truth"][n]["cc@0.05"] == 1.0
        assert g["truth"][n]["all_posed"] == 1.0 and g["truth"][n]["rot_auc"] > 0.99
        assert g["drop0"][n]["rot@15"] == pytest.approx((n - 2) / n)  # pairs without image 0
        assert g["drop0"][n]["cc@0.1"] == pytest.approx((n - 1) / n)
        assert g["drop0"][n]["all_posed"] == 0.0
    lines = (out / "draws.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 2 * 2  # N values x draws x methods
    body = json.loads((out / "results.json").read_text())
    assert body["per_group"]["synthetic"]["truth"]["3"]["scenes"] == 1
    assert "| truth |" in (out / "results.md").read_text()
    assert (out / "accuracy_vs_n.png").stat().st_size > 10_000 and (out / "auc_curves.png").is_file()
    with pytest.raises(FileExistsError):
        benchmark.main({**SMALL, "methods": methods}, out, cache=cache, progress=False)
    # resume: only the new method runs; old records are kept
    more = methods + [Method("truth2", "diffusion", func=_truth(holder))]
    res = benchmark.main({**SMALL, "methods": more}, out, cache=cache, progress=False, resume=True)
    assert len((out / "draws.jsonl").read_text().splitlines()) == 12
    assert res["aggregate"]["per_group"]["synthetic"]["truth2"][4]["rot@5"] == 1.0


def test_learned_and_colmap_methods_on_a_small_scene(tmp_path, tiny_model):
    conf = {**SMALL, "n_views": [3], "draws": 1,
            "methods": [f"tiny=diffusion@{tiny_model}", f"tinyreg=regression@{tiny_model}", "colmap"]}
    res = benchmark.main(conf, tmp_path / "b", cache=tmp_path / "cache", progress=False)
    recs = [json.loads(x) for x in (tmp_path / "b" / "draws.jsonl").read_text().splitlines()]
    by = {r["method"]: r for r in recs}
    assert by["tiny"]["all_posed"] and by["tiny"]["n_posed"] == 3 and len(by["tiny"]["rot_errors"]) == 6
    assert by["COLMAP (SIFT)"]["extra"]["registered"] == by["COLMAP (SIFT)"]["n_posed"]
    assert set(res["aggregate"]["per_group"]["synthetic"]) == {"tiny", "tinyreg", "COLMAP (SIFT)"}


def test_constant_baseline_scores_the_true_relative_rotations(tmp_path):
    from rayinit.metrics import relative_rotation_errors

    conf = {**SMALL, "n_views": [4], "draws": 1, "methods": ["constant"]}
    benchmark.main(conf, tmp_path / "b", cache=tmp_path / "cache", progress=False)
    rec = json.loads((tmp_path / "b" / "draws.jsonl").read_text())
    scene = read_scene(benchmark.load_scenes(benchmark.resolve_conf(conf), tmp_path / "cache")[0].folder)
    cams = scene.cameras.subset(rec["views"])
    truth = relative_rotation_errors(np.tile(np.eye(3), (4, 1, 1)), cams.R)  # = angles of R_j R_i^T
    assert sorted(rec["rot_errors"]) == pytest.approx(sorted(truth), abs=1e-3)
    assert rec["all_posed"] and rec["cc@0.2"] <= 1.0


def test_aggregate_means_draws_then_scenes():
    def rec(scene, n, draw, rot15):
        base = {k: 0.0 for k in ("rot@5", "rot@30", "rot_auc", "cc@0.05", "cc@0.1", "cc@0.2", "cc_auc",
                                 "seconds")}
        return {**base, "group": "real", "scene": scene, "method": "m", "n": n, "draw": draw,
                "rot@15": rot15, "all_posed": True}

    recs = [rec("a", 3, 0, 1.0), rec("a", 3, 1, 0.0), rec("a", 3, 2, 0.0), rec("b", 3, 0, 1.0)]
    agg = aggregate(recs)
    assert agg["per_scene"]["real"]["a"]["m"][3]["rot@15"] == pytest.approx(1 / 3)
    assert agg["per_group"]["real"]["m"][3]["rot@15"] == pytest.approx((1 / 3 + 1) / 2)


def test_missing_scene_is_named(tmp_path):
    conf = {**SMALL, "synthetic": None, "scenes": [str(tmp_path / "nope")], "methods": ["colmap"]}
    with pytest.raises(FileNotFoundError, match="nope"):
        benchmark.main(conf, tmp_path / "b", progress=False)


@pytest.mark.slow
def test_quick_benchmark_end_to_end(tmp_path):
    from rayinit.cli import main as cli_main

    out = tmp_path / "quick"
    assert cli_main(["benchmark", "--quick", "-o", str(out), "--cache", str(tmp_path / "cache")]) == 0
    body = json.loads((out / "results.json").read_text())
    group = body["per_group"]["synthetic"]
    assert set(group) == {"ray diffusion", "ray regression", "R+T regression", "COLMAP (SIFT)",
                          "rayinit run (auto)", "no-information baseline"}
    for res in group.values():
        assert res["3"]["scenes"] == 10 and res["8"]["scenes"] == 10
    assert group["rayinit run (auto)"]["mean"]["all_posed"] == 1.0  # the fallback always poses everything
    assert len((out / "draws.jsonl").read_text().splitlines()) == 10 * 2 * 2 * 6
    scene = read_scene(Path(body["meta"]["scenes"][0]["folder"]))
    assert len(scene) == 8


def test_registered_scores_count_wrong_images_and_fit_centres_on_registered_ones():
    rng = np.random.default_rng(0)
    R = Rotation.random(5, random_state=1).as_matrix()
    t = rng.normal(size=(5, 3))
    posed = np.ones(5, bool)
    bad_R = R.copy()
    bad_R[0] = Rotation.from_rotvec([0, np.radians(40), 0]).as_matrix() @ R[0]
    bad_t = t.copy()
    bad_t[1] += 10.0  # centre of image 1 far off
    res = benchmark.registered_scores(bad_R, bad_t, R, t, posed, posed)
    assert res["n_wrong"] == 1  # image 0; the others have 3 of 4 pairs right
    registered = np.array([False, False, True, True, True])
    assert benchmark.registered_scores(bad_R, bad_t, R, t, posed, registered)["cc@0.1 reg"] == 1.0
    assert benchmark.registered_scores(R, t, R, t, posed, registered[::-1] & registered)["cc@0.1 reg"] is None


def test_paired_differences_and_bootstrap_intervals():
    from rayinit.benchmark_report import by_kind, paired

    def rec(method, scene, draw, rot15, wrong, posed=4, supported=None):
        supported = posed if supported is None else supported
        return {"method": method, "scene": scene, "group": "real", "kind_of_scene": f"k{scene}", "n": 4,
                "draw": draw, "rot@15": rot15, "cc@0.1": 0.5, "cc@0.1 reg": None, "all_posed": posed == 4,
                "n_posed": posed, "n_wrong": wrong, "n_supported": supported,
                "n_wrong_supported": min(wrong, supported), "seconds": 1.0}

    recs = []
    for d in range(6):
        recs += [rec("base", "a", d, 0.2 * (d % 3), 1), rec("better", "a", d, 0.2 * (d % 3) + 0.25, 0),
                 rec("base", "b", d, 0.5, 0, posed=2), rec("better", "b", d, 0.5 + 0.05 * d, 0, supported=3)]
    diffs = paired(recs, ["base", "better"], "base", resamples=2000)
    mean, lo, hi = diffs["ka"]["better"]["rot@15"]
    assert mean == pytest.approx(0.25) and lo == pytest.approx(0.25) and hi == pytest.approx(0.25)
    mean, lo, hi = diffs["kb"]["better"]["rot@15"]
    assert mean == pytest.approx(0.125) and lo < mean < hi and lo > 0
    assert diffs["ka"]["better"]["wrong"][0] == pytest.approx(-0.25)  # 6 of 24 posed -> 0 of 24
    assert diffs["all"]["better"]["all_posed"][0] == pytest.approx(0.5)
    # "better" poses every image of scene b but supports only 3 of 4: all posed +1, all supported 0 there
    assert diffs["kb"]["better"]["all_posed"][0] == pytest.approx(1.0)
    assert diffs["kb"]["better"]["all_supported"][0] == pytest.approx(0.0)
    assert diffs["all"]["better"]["draws"] == 12
    assert "cc@0.1 reg" not in diffs["all"]["better"]  # never defined
    table = by_kind(recs, ["base", "better"])
    assert table["kb"]["base"]["posed"] == pytest.approx(0.5)
    assert table["all"]["base"]["wrong"] == pytest.approx(6 / 36)
    assert table["ka"]["base"]["wrong_supported"] == pytest.approx(6 / 24)
    assert table["kb"]["better"]["all_supported"] == 0.0


def test_sfm_methods_share_one_database_per_draw(tmp_path, monkeypatch):
    from rayinit.stages.sfm import features

    calls = []
    real = features.extract_sift
    monkeypatch.setattr(features, "extract_sift", lambda *a, **k: calls.append(1) or real(*a, **k))
    conf = {**SMALL, "synthetic": {**SMALL["synthetic"], "size": 256}, "n_views": [3], "draws": 1,
            "methods": ["colmap", "sfm@incremental", "sfm@global", "sfm@auto"], "sfm_threads": 1}
    benchmark.main(conf, tmp_path / "b", cache=tmp_path / "cache", progress=False)
    lines = (tmp_path / "b" / "draws.jsonl").read_text().splitlines()
    recs = {r["method"]: r for r in map(json.loads, lines)}
    assert len(calls) == 1  # one extraction for four SfM methods
    assert set(recs) == {"COLMAP (SIFT)", "SfM incremental", "SfM global", "SfM auto (checked)"}
    assert all(r["seconds"] > 0 and r["error"] is None for r in recs.values())
    md = (tmp_path / "b" / "results.md").read_text()
    assert "Paired differences against COLMAP (SIFT)" in md


def test_learned_features_are_matched_once_per_draw_and_verified_per_setting(tmp_path, monkeypatch):
    from rayinit import verification
    from rayinit.stages.sfm import features

    calls = {"learned": 0, "verify": 0}
    real_learned, real_verify = features.learned_matches, verification.verify

    def learned(*a, **k):
        calls["learned"] += 1
        return real_learned(*a, **k)

    def verify(*a, **k):
        calls["verify"] += 1
        return real_verify(*a, **k)

    monkeypatch.setattr(features, "learned_matches", learned)
    monkeypatch.setattr(verification, "verify", verify)
    conf = {**SMALL, "synthetic": {**SMALL["synthetic"], "size": 256}, "n_views": [3], "draws": 1,
            "methods": ["colmap:xfeat-mnn", "sfm:xfeat-mnn@incremental", "sfm:xfeat-mnn@global"],
            "sfm_threads": 1}
    benchmark.main(conf, tmp_path / "b", cache=tmp_path / "cache", progress=False)
    recs = [json.loads(x) for x in (tmp_path / "b" / "draws.jsonl").read_text().splitlines()]
    assert calls == {"learned": 1, "verify": 2}  # COLMAP's two-view thresholds differ from rayinit's
    assert {r["method"] for r in recs} == {"COLMAP (xfeat-mnn)", "SfM incremental, xfeat-mnn",
                                           "SfM global, xfeat-mnn"}
    assert all(r["error"] is None for r in recs)


def test_precision_of_the_written_poses_under_both_rules():
    """Per draw, the pairs of images --unsupported drop writes and how many are within 15 deg, today
    (unanchored left out) and under the rule before (unanchored written as refined); pooled in results."""
    from rayinit.benchmark_report import precision, precision_markdown
    from rayinit.metrics import pair_indices

    levels = ["sfm", "sfm", "unanchored", "unanchored", "unsupported"]
    pi, pj = pair_indices(5)
    wrong = {2, 3}  # the unanchored pair is placed far off
    errors = np.array([40.0 if (i in wrong) != (j in wrong) else 1.0 for i, j in zip(pi, pj, strict=True)])
    got = benchmark.written_precision(levels, errors)
    assert got == {"unanchored_dropped": {"images": 2, "pairs": 2, "right": 2},
                   "unanchored_kept": {"images": 4, "pairs": 12, "right": 4}}
    nothing = benchmark.written_precision(["unsupported", "unanchored", None], np.zeros(6))
    assert nothing == {"unanchored_dropped": {"images": 2, "pairs": 2, "right": 2},  # none kept: all posed
                       "unanchored_kept": {"images": 1, "pairs": 0, "right": 0}}
    records = [{"method": "auto", "group": "real", "scene": "s", "kind_of_scene": "scene", "written": w}
               for w in (got, nothing)]
    table = precision(records, ["auto"])
    assert table["all"]["auto"]["unanchored_dropped"]["precision"] == 1.0
    assert table["all"]["auto"]["unanchored_kept"]["precision"] == pytest.approx(4 / 12)
    assert table["all"]["auto"]["unanchored_kept"]["draw_mean"] == pytest.approx(4 / 12)  # draws with a pair
    lines = precision_markdown(records, ["auto"])
    assert "| all | auto | unanchored_kept | 33.3 | 33.3 | 12 | 5 | 2 |" in lines
