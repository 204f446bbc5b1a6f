"""Progress from inside one chunk (issue 14 item 2: ``duration = 100000`` printed nothing for
minutes): the kernel reports each DFT block to the host when a chunk is long.

References: the numbers with the reports on are bit-identical to those with them off (the
reports are host callbacks and change no arithmetic); the count of reports equals
:func:`jaxfid.kernel.rollout.progress_ticks` -- DFT blocks (:func:`_dft_blocks` of the run's
hold periods) x devices (x configurations x seed tiles when tiled) -- counted here from the
run's length.  A second run with 4 seeds per tile checks the tiled count.
"""

import math

import numpy as np
import pytest

from jaxfid.config import table3_config
from jaxfid.kernel.rollout import DFT_BLOCK_STEPS
from jaxfid.studies import engine


@pytest.fixture(scope="module")
def runs():
    cfgs = [table3_config("1", duration=30.0), table3_config("2", duration=30.0)]
    seeds = np.arange(16)
    seen = []
    old = engine.IN_CHUNK_REPORT_S
    engine.IN_CHUNK_REPORT_S = 0.0  # report every block (the default is every 5 s)
    try:
        on = engine.simulate(cfgs, seeds, chunk=16, progress=lambda d, t: seen.append((d, t)), in_chunk=True)
    finally:
        engine.IN_CHUNK_REPORT_S = old
    off = engine.simulate(cfgs, seeds, chunk=16, progress=lambda d, t: None, in_chunk=False)
    return cfgs, on, off, seen


def test_reports_change_no_number(runs):
    _, on, off, _ = runs
    for f in ("C", "U", "rms_err", "max_err", "peak", "env", "alive", "diverge_step"):
        np.testing.assert_array_equal(getattr(on, f), getattr(off, f), err_msg=f)


def test_tiled_run_reports_per_configuration_and_tile(monkeypatch):
    cfgs = [table3_config("1", duration=6.0), table3_config("2", duration=6.0)]
    seen = []
    monkeypatch.setattr(engine, "IN_CHUNK_REPORT_S", 0.0)
    monkeypatch.setattr(engine, "default_tile", lambda: 8)
    engine.simulate(cfgs, np.arange(16), chunk=16, progress=lambda d, t: seen.append(d), in_chunk=True)
    c = cfgs[0]
    nblk = math.ceil(math.ceil(c.steps / c.n_hold) / max(1, DFT_BLOCK_STEPS // c.n_hold))
    assert len(seen) == nblk * len(cfgs) * 2, (len(seen), nblk)  # 2 tiles of 8 seeds
    assert seen[-1] == 16 and all(0 < d < 16 for d in seen[:-1])


def test_one_report_per_dft_block(runs):
    cfgs, _, _, seen = runs
    c = cfgs[0]
    N = c.n_hold  # steps per hold period
    periods = math.ceil(c.steps / N)
    per_block = max(1, DFT_BLOCK_STEPS // N)
    nblk = math.ceil(periods / per_block)  # DFT blocks, counted from the run's length
    tile, n_pad = engine.seed_layout(16, 1)
    assert tile is None or tile >= n_pad  # one tile: the configurations vmapped, one report per block for all
    expected = nblk
    # every block but the last reports inside the chunk; then the chunk's own report
    assert len(seen) == expected, (len(seen), expected)
    inside = [d for d, _ in seen[:-1]]
    assert all(0 < d < 16 for d in inside) and inside == sorted(inside)
    assert seen[-1] == (16, 16)
