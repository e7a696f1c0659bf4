"""Two ``rayinit benchmark`` runs of the same draws (code before and after a change), side by side: the
per-kind table and the paired differences of every method of the second run against the same method of
the first (same scene, N and draw; bootstrap over draws), with ``rayinit.benchmark_report``.

    .venv/bin/python benchmarks/paired_runs.py runs/focal_before runs/focal_after \\
        --labels before after -o runs/focal_paired.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rayinit.benchmark_report import kind_markdown


def load(folder: Path, tag: str) -> list[dict]:
    """The records of ``folder/draws.jsonl``, each method label prefixed with ``tag``."""
    rows = [json.loads(line) for line in (folder / "draws.jsonl").read_text().splitlines() if line.strip()]
    return [{**r, "method": f"{tag}: {r['method']}"} for r in rows]


def main(first: Path, second: Path, labels: tuple[str, str]) -> str:
    a, b = load(first, labels[0]), load(second, labels[1])
    methods = sorted({r["method"].split(": ", 1)[1] for r in a} & {r["method"].split(": ", 1)[1] for r in b})
    lines = [f"# {labels[1]} ({second}) against {labels[0]} ({first})", ""]
    for method in methods:
        records = [r for r in a + b if r["method"].split(": ", 1)[1] == method]
        names = [f"{labels[0]}: {method}", f"{labels[1]}: {method}"]
        lines += [f"## {method}", ""] + kind_markdown(records, names, names[0])[1:]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", type=Path, help="output folder of the first run (the baseline)")
    parser.add_argument("second", type=Path, help="output folder of the second run, same draws")
    parser.add_argument("--labels", nargs=2, default=("before", "after"), metavar=("FIRST", "SECOND"))
    parser.add_argument("-o", "--output", type=Path, help="also write the Markdown here")
    args = parser.parse_args()
    text = main(args.first, args.second, tuple(args.labels))
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
