"""Tables and plots of ``rayinit benchmark`` records: means per scene, per group and N, Markdown, JSON, PNG.

Averages follow the paper: a draw's metrics, averaged over the draws of a scene and N, then over the
scenes of a group ("synthetic" / "real"); "mean" columns average over N.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

METRICS = ("rot@5", "rot@15", "rot@30", "rot_auc", "cc@0.05", "cc@0.1", "cc@0.2", "cc_auc", "all_posed",
           "seconds")
HEADERS = {"rot@5": "rot@5", "rot@15": "rot@15", "rot@30": "rot@30", "rot_auc": "rot AUC",
           "cc@0.05": "cc@0.05", "cc@0.1": "cc@0.1", "cc@0.2": "cc@0.2", "cc_auc": "cc AUC",
           "all_posed": "all posed", "seconds": "s/draw"}


def _mean(rows: list[dict], key: str) -> float:
    vals = [float(r[key]) for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else float("nan")


def aggregate(records: list[dict]) -> dict:
    """{"per_scene": {group: {scene: {method: {n: {metric: mean over draws}}}}},
        "per_group": {group: {method: {n: {metric: mean over scenes}, "mean": {metric: mean over N}}}}}."""
    cells: dict = defaultdict(list)
    for r in records:
        cells[(r["group"], r["scene"], r["method"], r["n"])].append(r)
    per_scene: dict = defaultdict(lambda: defaultdict(dict))
    for (group, scene, method, n), rows in cells.items():
        cell = {k: _mean(rows, k) for k in METRICS} | {"draws": len(rows)}
        per_scene[group].setdefault(scene, {}).setdefault(method, {})[n] = cell
    per_group: dict = {}
    for group, scenes in per_scene.items():
        by: dict = defaultdict(lambda: defaultdict(list))
        for methods in scenes.values():
            for method, ns in methods.items():
                for n, vals in ns.items():
                    by[method][n].append(vals)
        per_group[group] = {}
        for method, ns in by.items():
            out = {n: {k: float(np.mean([v[k] for v in vals])) for k in METRICS} | {"scenes": len(vals)}
                   for n, vals in sorted(ns.items())}
            out["mean"] = {k: float(np.mean([out[n][k] for n in ns])) for k in METRICS}
            per_group[group][method] = out
    return {"per_scene": {g: dict(s) for g, s in per_scene.items()}, "per_group": per_group}


def _kind(r: dict) -> str:
    return r.get("kind_of_scene") or r["group"]


def _wrong_share(rows: list[dict], among: str = "posed") -> float:
    """Pooled share of the posed (or supported: SfM, refined or guided) images more than 15 deg off."""
    wrong, count = ("n_wrong", "n_posed") if among == "posed" else ("n_wrong_supported", "n_supported")
    if any(wrong not in r for r in rows):
        return float("nan")  # records of a version that did not count it
    total = sum(r[count] for r in rows)
    return sum(r[wrong] for r in rows) / total if total else float("nan")


def written_focal_errors(r: dict) -> list[float]:
    """The focal errors of the images a record's method writes by default: for the pipeline what
    ``--unsupported drop`` writes (``confidence.supported``; every posed image where it would write
    none), else every posed one."""
    from rayinit.stages.export.confidence import supported

    errors = r.get("focal_errors") or []
    levels = (r.get("extra") or {}).get("levels")
    if levels is None:
        return [e for e in errors if e is not None]
    keep = supported(levels)
    keep = keep if keep.any() else np.array([v is not None for v in levels])
    return [e for e, k in zip(errors, keep, strict=True) if k and e is not None]


def _focal(rows: list[dict]) -> dict:
    """Pooled over the posed images of ``rows`` that have a K: the share within 5 % and 10 % of the true
    focal and the median |f / f_true - 1|; ``focal@10 written``: the share within 10 % among the images
    written by default (``written_focal_errors``). NaN for records of a version that did not measure it."""
    errors = [e for r in rows for e in r.get("focal_errors") or [] if e is not None]
    if not errors:
        return {"focal@5": float("nan"), "focal@10": float("nan"), "focal_med": float("nan"),
                "focal@10 written": float("nan")}
    e, w = np.array(errors), np.array([x for r in rows for x in written_focal_errors(r)])
    return {"focal@5": float(np.mean(e < 0.05)), "focal@10": float(np.mean(e < 0.10)),
            "focal_med": float(np.median(e)), "focal@10 written": float(np.mean(w < 0.10)) if len(w) else
            float("nan")}


def _value(r: dict, metric: str) -> float | None:
    """A per-draw metric of a record; ``all_supported``: every image posed with support (SfM, refined or
    guided; the SfM methods support every image they pose)."""
    if metric == "all_supported":
        return float(r.get("n_supported", r["n_posed"]) == r["n"])
    if metric == "focal@10 written":
        e = written_focal_errors(r)
        return float(np.mean(np.array(e) < 0.10)) if e else None
    return None if r.get(metric) is None else float(r[metric])


def by_kind(records: list[dict], labels: list[str]) -> dict:
    """{kind: {method: {metric: value}}} pooled over the draws of every scene of a kind (and kind "all");
    metrics: rot@15, cc@0.1, cc@0.1 reg (mean over draws where defined), all_posed, all_supported, posed
    (share of images with a pose), wrong (share of posed images > 15 deg off, pooled), wrong_supported
    (the same among the supported images), seconds, draws."""
    kinds = sorted({_kind(r) for r in records})
    out: dict = {}
    for kind in [*kinds, "all"]:
        rows_k = [r for r in records if kind == "all" or _kind(r) == kind]
        out[kind] = {}
        for label in labels:
            rows = [r for r in rows_k if r["method"] == label]
            if not rows:
                continue
            out[kind][label] = {
                **{k: _mean(rows, k) for k in ("rot@15", "cc@0.1", "cc@0.1 reg", "all_posed", "seconds")},
                "all_supported": float(np.mean([_value(r, "all_supported") for r in rows])),
                "posed": sum(r["n_posed"] for r in rows) / sum(r["n"] for r in rows),
                "wrong": _wrong_share(rows), "wrong_supported": _wrong_share(rows, "supported"),
                **_focal(rows), "draws": len(rows)}
    return out


PAIRED = ("rot@15", "cc@0.1", "cc@0.1 reg", "all_posed", "all_supported", "wrong", "focal@10",
          "focal@10 written")


def paired(records: list[dict], labels: list[str], baseline: str, resamples: int = 10_000,
           seed: int = 0) -> dict:
    """{kind: {method: {metric: [mean difference, 2.5 %, 97.5 %]}}}: method minus ``baseline`` on the
    same draws (scene, N, draw), with a bootstrap over draws; per kind and "all". "wrong" is the
    difference of pooled wrong shares; "cc@0.1 reg" uses the draws where both define it."""
    base = {(r["scene"], r["n"], r["draw"]): r for r in records if r["method"] == baseline}
    rng = np.random.default_rng(seed)
    out: dict = {}
    for kind in [*sorted({_kind(r) for r in records}), "all"]:
        out[kind] = {}
        for label in labels:
            if label == baseline:
                continue
            pairs = [(r, base[key]) for r in records
                     if r["method"] == label and (key := (r["scene"], r["n"], r["draw"])) in base
                     and (kind == "all" or _kind(r) == kind)]
            if not pairs:
                continue
            res = {}
            for metric in PAIRED:
                if metric == "wrong":
                    a = np.array([[r.get("n_wrong", 0), r["n_posed"], b.get("n_wrong", 0), b["n_posed"]]
                                  for r, b in pairs], dtype=np.float64)

                    def stat(x: np.ndarray) -> np.ndarray:
                        s = x.sum(axis=-2)
                        with np.errstate(invalid="ignore", divide="ignore"):
                            return s[..., 0] / s[..., 1] - s[..., 2] / s[..., 3]
                else:
                    a = np.array([[_value(r, metric) - _value(b, metric)] for r, b in pairs
                                  if _value(r, metric) is not None and _value(b, metric) is not None])

                    def stat(x: np.ndarray) -> np.ndarray:
                        return x[..., 0].mean(axis=-1)
                if not len(a):
                    continue
                idx = rng.integers(0, len(a), size=(resamples, len(a)))
                boot = stat(a[idx])
                finite = boot[np.isfinite(boot)]
                lo, hi = np.percentile(finite, [2.5, 97.5]) if len(finite) else (np.nan, np.nan)
                res[metric] = [float(stat(a)), float(lo), float(hi)]
            res["draws"] = len(pairs)
            out[kind][label] = res
    return out


def _ci(v: list[float] | None) -> str:
    if v is None or not np.isfinite(v[0]):
        return "-"
    return f"{100 * v[0]:+.1f} [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]"


def kind_markdown(records: list[dict], labels: list[str], baseline: str | None) -> list[str]:
    """Per scene kind: accuracy, posed shares and wrong poses; paired differences against ``baseline``."""
    table = by_kind(records, labels)
    lines = ["## By scene kind (all groups pooled)", "",
             "rot@15 and cc@0.1 as the paper counts them (unposed images fail); cc@0.1 reg: centre accuracy "
             "of the images the method registered (SfM-posed or refined on matches), similarity fitted on "
             "them alone, draws with >= 3 such images; all supported: draws where every image was posed "
             "with support (SfM, refined or guided: what --unsupported drop writes); posed: share of images "
             "with a pose; wrong: share of posed images more than 15 deg off (median relative-rotation error "
             "to the other posed images); wrong supp.: the same among the supported images; f@5, f@10: share "
             "of the posed images whose focal is within 5 % / 10 % of the true one (f the mean of fx and "
             "fy), f med: median |f / f_true - 1| (pooled over images); f@10 wr.: f@10 among the images "
             "written by default (--unsupported drop).",
             "",
             "| kind | method | rot@15 | cc@0.1 | cc@0.1 reg | all posed | all supported | posed | wrong | "
             "wrong supp. | f@5 | f@10 | f med | f@10 wr. | s/draw | draws |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for kind, methods in table.items():
        for label in (x for x in labels if x in methods):
            v = methods[label]
            lines.append(f"| {kind} | {label} | {_pct(v['rot@15'])} | {_pct(v['cc@0.1'])} | "
                         f"{_pct(v['cc@0.1 reg'])} | {_pct(v['all_posed'])} | {_pct(v['all_supported'])} | "
                         f"{_pct(v['posed'])} | {_pct(v['wrong'])} | {_pct(v['wrong_supported'])} | "
                         f"{_pct(v['focal@5'])} | {_pct(v['focal@10'])} | {_pct(v['focal_med'])} | "
                         f"{_pct(v['focal@10 written'])} | "
                         f"{v['seconds']:.2f} | {v['draws']} |")
    if baseline and any(r["method"] == baseline for r in records):
        diffs = paired(records, labels, baseline)
        lines += ["", f"Paired differences against {baseline} (same draws; percentage points, mean "
                  "[95 % bootstrap interval over draws]):", "",
                  "| kind | method | rot@15 | cc@0.1 | cc@0.1 reg | all posed | all supported | wrong | "
                  "f@10 | f@10 wr. | draws |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for kind, methods in diffs.items():
            for label in (x for x in labels if x in methods):
                v = methods[label]
                lines.append(f"| {kind} | {label} | " + " | ".join(_ci(v.get(m)) for m in PAIRED)
                             + f" | {v['draws']} |")
    return lines + [""]


def precision(records: list[dict], labels: list[str]) -> dict:
    """{kind: {method: {rule: {...}}}} for records with ``written`` (the pipeline's): per rule of
    ``benchmark.WRITE_RULES`` the pooled precision (pairs of written images within 15 deg / all such
    pairs), the mean over draws of each draw's precision (draws with a pair), written images and draws."""
    rows_all = [r for r in records if r.get("written")]
    out: dict = {}
    for kind in [*sorted({_kind(r) for r in rows_all}), "all"]:
        for label in labels:
            rows = [r for r in rows_all if r["method"] == label and kind in ("all", _kind(r))]
            if not rows:
                continue
            cell = out.setdefault(kind, {}).setdefault(label, {})
            for rule in rows[0]["written"]:
                w = [r["written"][rule] for r in rows]
                pairs = sum(x["pairs"] for x in w)
                draws = [x["right"] / x["pairs"] for x in w if x["pairs"]]
                cell[rule] = {"precision": sum(x["right"] for x in w) / pairs if pairs else float("nan"),
                              "draw_mean": float(np.mean(draws)) if draws else float("nan"),
                              "pairs": pairs, "images": sum(x["images"] for x in w), "draws": len(rows)}
    return out


def precision_markdown(records: list[dict], labels: list[str]) -> list[str]:
    """The precision of what ``--unsupported drop`` writes, under each rule, per scene kind."""
    table = precision(records, labels)
    if not table:
        return []
    lines = ["## Precision of the written poses (--unsupported drop)", "",
             "rot@15 over the pairs of images that --unsupported drop writes (every posed image where none "
             "is supported), on the same poses under two rules: unanchored_dropped (today: images in BA "
             "groups linked to no fixed image are left out) and unanchored_kept (before: they counted as "
             "refined). Pooled: right pairs / pairs; per draw: mean of each draw's share.", "",
             "| kind | method | rule | precision, pooled | precision, mean per draw | pairs | images | "
             "draws |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for kind, methods in table.items():
        for label in (x for x in labels if x in methods):
            for rule, v in methods[label].items():
                lines.append(f"| {kind} | {label} | {rule} | {_pct(v['precision'])} | {_pct(v['draw_mean'])} "
                             f"| {v['pairs']} | {v['images']} | {v['draws']} |")
    return lines + [""]


def _pct(x: float) -> str:
    return f"{100 * x:.1f}" if np.isfinite(x) else "-"


def _cell(metric: str, x: float) -> str:
    if not np.isfinite(x):
        return "-"
    return f"{x:.2f}" if metric == "seconds" else _pct(x)


def markdown(agg: dict, meta: dict, labels: list[str], n_views: list[int]) -> str:
    """The results as Markdown: per group a summary table (mean over N), rot@15 and cc@0.1 by N, and per
    scene; percentages except s/draw."""
    m = meta["machine"]
    lines = [f"# rayinit benchmark: conf `{meta['conf_name']}`", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, torch {m['torch']} "
             f"({m['torch_threads']} threads), {'GPU ' + m['cuda'] if m['cuda'] else 'no GPU'}; "
             f"{meta['workers']} worker(s); wall time {meta['wall_s']:.0f} s.",
             f"N = {', '.join(map(str, n_views))}; {meta['conf']['draws']} draws per scene and N "
             f"(seed {meta['conf']['seed']}). Accuracies in %; AUC in % (rotation 1..180 deg, centre "
             "0.05..1); 'all posed': share of draws where the method posed every image.", ""]
    if meta.get("command"):
        lines += [f"Command: `{meta['command']}`", ""]
    for group, methods in agg["per_group"].items():
        scenes = agg["per_scene"][group]
        lines += [f"## {group} scenes ({len(scenes)}: {', '.join(sorted(scenes))})", "",
                  "Mean over N:", "",
                  "| method | " + " | ".join(HEADERS[k] for k in METRICS) + " |",
                  "|---|" + "---:|" * len(METRICS)]
        for label in (x for x in labels if x in methods):
            vals = [_cell(k, methods[label]["mean"][k]) for k in METRICS]
            lines.append(f"| {label} | " + " | ".join(vals) + " |")
        for metric in ("rot@15", "cc@0.1", "rot_auc", "all_posed"):
            lines += ["", f"{HEADERS[metric]} by N:", "",
                      "| method | " + " | ".join(f"N={n}" for n in n_views) + " | mean |",
                      "|---|" + "---:|" * (len(n_views) + 1)]
            for label in (x for x in labels if x in methods):
                row = methods[label]
                vals = [_pct(row[n][metric]) if n in row else "-" for n in n_views]
                lines.append(f"| {label} | " + " | ".join(vals) + f" | {_pct(row['mean'][metric])} |")
        lines += ["", "Per scene (mean over N):", "",
                  "| scene | method | rot@15 | rot AUC | cc@0.1 | cc AUC | all posed | s/draw |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for scene in sorted(scenes):
            for label in (x for x in labels if x in scenes[scene]):
                ns = scenes[scene][label].values()
                v = {k: float(np.mean([x[k] for x in ns])) for k in METRICS}
                lines.append(f"| {scene} | {label} | {_pct(v['rot@15'])} | {_pct(v['rot_auc'])} | "
                             f"{_pct(v['cc@0.1'])} | {_pct(v['cc_auc'])} | {_pct(v['all_posed'])} | "
                             f"{v['seconds']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def _errors(records: list[dict], group: str, label: str, key: str) -> np.ndarray:
    vals = [np.inf if e is None else e for r in records if r["group"] == group and r["method"] == label
            for e in r[key]]
    return np.asarray(vals, dtype=np.float64)


def plot(output: Path, records: list[dict], agg: dict, labels: list[str], n_views: list[int]) -> list[Path]:
    """accuracy_vs_n.png (rot@15, cc@0.1, all posed vs N) and auc_curves.png (accuracy vs threshold,
    errors pooled over every draw; the rotation panel also shows the curve of uniformly random rotations,
    whose angle has the CDF (x - sin x) / pi) with one row per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(agg["per_group"])
    colors = {label: plt.cm.tab10(i % 10) for i, label in enumerate(labels)}
    paths = []
    fig, axes = plt.subplots(len(groups), 3, figsize=(13, 3.6 * len(groups)), squeeze=False)
    for row, group in zip(axes, groups, strict=True):
        for ax, metric in zip(row, ("rot@15", "cc@0.1", "all_posed"), strict=True):
            for label in labels:
                res = agg["per_group"][group].get(label)
                if res is None:
                    continue
                ns = [n for n in n_views if n in res]
                ax.plot(ns, [100 * res[n][metric] for n in ns], "o-", color=colors[label], label=label)
            ax.set(title=f"{group}: {HEADERS[metric]}", xlabel="N images", ylabel="%", ylim=(-3, 103))
            ax.set_xticks(n_views)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(output / "accuracy_vs_n.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3.6 * len(groups)), squeeze=False)
    rot_t, cc_t = np.arange(0, 181), np.linspace(0, 1, 101)
    for row, group in zip(axes, groups, strict=True):
        for label in labels:
            rot = _errors(records, group, label, "rot_errors")
            cc = _errors(records, group, label, "cc_errors")
            if not len(rot):
                continue
            auc = agg["per_group"][group][label]["mean"]
            row[0].plot(rot_t, [100 * np.mean(rot < t) for t in rot_t], color=colors[label],
                        label=f"{label} (AUC {100 * auc['rot_auc']:.1f})")
            row[1].plot(cc_t, [100 * np.mean(cc < t) for t in cc_t], color=colors[label],
                        label=f"{label} (AUC {100 * auc['cc_auc']:.1f})")
        th = np.radians(rot_t)
        row[0].plot(rot_t, 100 * (th - np.sin(th)) / np.pi, "--", color="0.5", lw=1,
                    label="uniformly random rotations (chance)")
        row[0].set(title=f"{group}: relative rotation", xlabel="threshold (deg)", ylabel="% of pairs under",
                   xlim=(0, 180), ylim=(-3, 103))
        row[1].set(title=f"{group}: camera centre", xlabel="threshold (fraction of scene scale)",
                   ylabel="% of cameras under", xlim=(0, 1), ylim=(-3, 103))
        for ax in row:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    paths.append(output / "auc_curves.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write(output: Path, records: list[dict], meta: dict, labels: list[str], n_views: list[int],
          baseline: str | None = None) -> dict:
    """results.json, results.md and the plots in ``output`` (each replaced atomically); returns
    {"meta", "aggregate", "markdown", "files"}. With ``baseline`` (a method label), results.md also has
    the per-kind tables and paired differences against it."""
    agg = aggregate(records)
    text = markdown(agg, meta, labels, n_views)
    if baseline:
        text += "\n" + "\n".join(kind_markdown(records, labels, baseline))
    if any(r.get("written") for r in records):
        text += "\n" + "\n".join(precision_markdown(records, labels))
    files = plot(output, records, agg, labels, n_views) if records else []
    per_group = {g: {m: {str(k): v for k, v in ns.items()} for m, ns in ms.items()}
                 for g, ms in agg["per_group"].items()}
    per_scene = {g: {s: {m: {str(n): v for n, v in ns.items()} for m, ns in ms.items()}
                     for s, ms in ss.items()} for g, ss in agg["per_scene"].items()}
    body = {"meta": meta, "per_group": per_group, "per_scene": per_scene}
    if any(r.get("written") for r in records):
        body["precision"] = precision(records, labels)
    if baseline:
        body |= {"by_kind": by_kind(records, labels), "paired": paired(records, labels, baseline),
                 "baseline": baseline}
    _write_text(output / "results.json", json.dumps(body, indent=1, default=str) + "\n")
    _write_text(output / "results.md", text + "\n")
    return {"meta": meta, "aggregate": agg, "markdown": text,
            "files": [output / "results.json", output / "results.md", *files]}
