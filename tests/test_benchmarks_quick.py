"""CI smoke test of the benchmark scripts (issue 6): each runs with ``--quick`` in a fresh
interpreter and ends with one JSON line carrying the issue's keys.  Benchmarks are not
timed tests: the figures are not checked, only that the scripts run and report."""

import json
import os
import subprocess
import sys

import pytest
from hang import HANG_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("script,keys", [
    ("rollout.py", {"traj_steps_per_s", "numpy_ratio", "naive_ratio", "roofline_fraction", "dtype", "seeds"}),
    ("table3.py", {"wall_s", "compile_s", "peak_rss_mb", "seeds"}),
    ("gradient.py", {"forward_ratio", "reverse_ratio", "peak_rss_mb_forward", "peak_rss_mb_reverse", "seeds"}),
])
def test_benchmark_quick_ends_with_json(script, keys):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", script), "--quick"], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=HANG_S)
    assert p.returncode == 0, p.stderr[-3000:]
    line = json.loads(p.stdout.strip().splitlines()[-1])
    assert keys <= set(line), line
    assert line["quick"] is True
    for k in keys - {"dtype"}:
        assert isinstance(line[k], (int, float)) and line[k] > 0, (k, line[k])
    if script == "rollout.py":
        assert line["dtype"] == "float64" and line["seeds"] == 1024
