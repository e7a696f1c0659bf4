"""Where a ``rayinit run`` holds its memory: the resident size sampled while it runs, by log line.

    .venv/bin/python benchmarks/memory_trace.py [--every 0.25] [--top 12] -- IMAGES -o OUT [run options]

Runs ``rayinit run`` with the given arguments in a child process, samples its resident set size
(``/proc/PID/status`` VmRSS, the child and its own children) every ``--every`` seconds, and tags each
sample with the last log line the run had written by then (its stage: "[sfm] ...", "[rays] ...").
Prints the run's peak, the peak after each distinct log line (the ``--top`` largest) and the seconds
spent there. The peak of ``os.wait4``'s ``ru_maxrss`` (what ``run_scaling.py`` reports) is printed
beside it: sampling can miss a spike shorter than ``--every``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    """Resident set size (MB) of ``pid`` and its descendants (0 where it is gone)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            status = Path(f"/proc/{p}/status").read_text()
            total += next(float(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS"))
            for task in Path(f"/proc/{p}/task").iterdir():
                children = (task / "children").read_text().split()
                todo += [int(c) for c in children]
        except (FileNotFoundError, ProcessLookupError, StopIteration):
            continue
    return total / 1024


def trace(args: list[str], every: float) -> tuple[list[tuple[float, float, str]], float, int]:
    """Run ``rayinit run ARGS``; samples (seconds, MB, last log line), ru_maxrss MB and the exit code."""
    cmd = [sys.executable, "-m", "rayinit.cli", "run", *args]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
                            bufsize=1)
    last, tail = ["(start-up)"], []

    def read() -> None:
        for line in proc.stdout:
            line = line.strip()
            tail[:] = (tail + [line])[-8:]
            if line.startswith("rayinit: ["):
                last[0] = line[len("rayinit: "):][:100]

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    samples, t0 = [], time.perf_counter()
    while True:  # wait4 without blocking: the child's own ru_maxrss once it ends
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        samples.append((time.perf_counter() - t0, rss_mb(proc.pid), last[0]))
        time.sleep(every)
    proc.returncode = os.waitstatus_to_exitcode(status)
    reader.join(timeout=5)
    if proc.returncode:
        print("the run's last lines:\n  " + "\n  ".join(tail))
    return samples, usage.ru_maxrss / 1024, proc.returncode


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--every", type=float, default=0.25, help="seconds between samples")
    parser.add_argument("--top", type=int, default=12, help="log lines to print, largest peak first")
    parser.add_argument("run_args", nargs=argparse.REMAINDER, help="-- then rayinit run's arguments")
    ns = parser.parse_args()
    run_args = ns.run_args[1:] if ns.run_args[:1] == ["--"] else ns.run_args
    samples, maxrss, rc = trace(run_args, ns.every)
    if not samples:
        print(f"the run ended before the first sample (exit {rc})")
        return 1
    by_line: dict[str, list[float]] = {}
    for k, (t, mb, line) in enumerate(samples):
        end = samples[k + 1][0] if k + 1 < len(samples) else t + ns.every
        peak, seconds = by_line.get(line, [0.0, 0.0])
        by_line[line] = [max(peak, mb), seconds + end - t]
    print(f"exit {rc}; {samples[-1][0]:.1f} s; sampled peak {max(s[1] for s in samples):.0f} MB; "
          f"ru_maxrss {maxrss:.0f} MB")
    print("| peak MB | seconds | after the log line |\n|---:|---:|---|")
    for line, (peak, seconds) in sorted(by_line.items(), key=lambda kv: -kv[1][0])[: ns.top]:
        print(f"| {peak:.0f} | {seconds:.1f} | {line} |")
    return rc


if __name__ == "__main__":
    sys.exit(main())
