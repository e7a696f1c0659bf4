"""benchmarks/memory_trace.py: the resident size of a rayinit run, sampled by log line."""

import importlib.util
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("memory_trace", ROOT / "benchmarks" / "memory_trace.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_resident_size_of_this_process_and_a_run_that_fails(tmp_path, capsys):
    trace = _module()
    assert 10 < trace.rss_mb(os.getpid()) < 1e6 and trace.rss_mb(2**22 + 12345) == 0.0
    samples, maxrss, rc = trace.trace([str(tmp_path / "missing"), "-o", str(tmp_path / "out")], every=0.05)
    assert rc == 2 and maxrss > 10  # bad input: one line, exit 2; the child's own peak read back
    assert samples and all(mb >= 0 for _, mb, _ in samples)
    assert "missing" in capsys.readouterr().out  # the run's last lines printed where it fails
