"""Test setup (STYLE 8, diffrax's test conftest): jaxfid's runtime configured here, once --
float64 JAX, the CPU code-generation choices, one device (tests that need several run a
subprocess) -- headless matplotlib, tests/ importable.

The compilation cache (issue 27 item 3) is hermetic: one fresh temporary folder per test
session, made by the controller and handed to the xdist workers and every CLI subprocess
through ``JAXFID_CACHE_DIR`` (so the tests never read or fill the user's cache, and a
program compiled by one test is loaded by the next that needs it), removed at the end.
``JAXFID_TEST_CACHE_DIR=FOLDER`` keeps a folder across sessions instead (a CI cache).
"""

import os
import shutil
import sys
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

_OWN_CACHE = None
if not os.environ.get("PYTEST_XDIST_WORKER"):  # the controller, or a run without workers
    _keep = os.environ.get("JAXFID_TEST_CACHE_DIR")
    if _keep:
        os.environ["JAXFID_CACHE_DIR"] = _keep
    else:
        _OWN_CACHE = os.environ["JAXFID_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxfid_test_cache_")

from jaxfid.runtime import configure  # noqa: E402

RUNTIME = configure(devices=1, cache=os.environ["JAXFID_CACHE_DIR"])  # over a JAX_COMPILATION_CACHE_DIR too

# the shared independent reference model (tests/reference_loop.py) is imported by name
sys.path.insert(0, os.path.dirname(__file__))


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core, at most 4 -- each worker is
    a Python with jax (about 1 GB), and the CLI tests start their own subprocesses."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, n))


def pytest_unconfigure(config):
    """The session's own cache folder goes with the session (the controller removes it)."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def _gemm_gflops(threads: int = 1) -> float:
    """This machine's speed now: float64 1024^3 numpy products, one per thread on
    ``threads`` Python threads at once (numpy releases the GIL; one BLAS thread each, as
    configure() asks), the best of five rounds, GFLOP/s in all.  This VM's rate moves over
    hours (2026-12-22: both cores together 83 GFLOP/s at 15:10 UTC, 38 at 16:33, when the
    two cores computed no faster than one), and the suite's wall time with it: the
    summary prints it so that a CI time can be read."""
    import threading
    import time

    import numpy as np

    a = np.random.default_rng(0).standard_normal((1024, 1024))
    best = float("inf")
    for _ in range(5):
        ts = [threading.Thread(target=lambda: a @ a) for _ in range(threads)]
        t = time.perf_counter()
        for th in ts:
            th.start()
        for th in ts:
            th.join()
        best = min(best, time.perf_counter() - t)
    return threads * 2 * 1024**3 / best / 1e9


def _speed() -> str:
    n = min(2, os.cpu_count() or 1)
    return f"{_gemm_gflops(1):.1f} GFLOP/s on one core, {_gemm_gflops(n):.1f} on {n} at once"


_SPEED = {}


def pytest_sessionstart(session):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        _SPEED["start"] = _speed()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not os.environ.get("PYTEST_XDIST_WORKER") and "start" in _SPEED:
        terminalreporter.write_line(f"machine speed (float64 1024^3 numpy products): {_SPEED['start']} at the start; "
                                    f"{_speed()} at the end; load average {os.getloadavg()[0]:.2f}")
