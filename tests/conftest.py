"""Test setup (STYLE 8, diffrax's test conftest): jaxfid's runtime configured here, once --
float64 JAX, the CPU code-generation choices, one device (tests that need several run a
subprocess) -- headless matplotlib, tests/ importable."""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

from jaxfid.runtime import configure  # noqa: E402

RUNTIME = configure(devices=1)

# the shared independent reference model (tests/reference_loop.py) is imported by name
sys.path.insert(0, os.path.dirname(__file__))


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core, at most 4 -- each worker is
    a Python with jax (about 1 GB), and the CLI tests start their own subprocesses."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, n))
