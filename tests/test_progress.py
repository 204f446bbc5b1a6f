"""Progress from inside one chunk (issue 14 item 2: ``duration = 100000`` printed nothing for
minutes): the kernel reports each DFT block to the host when a chunk is long.

References: the numbers with the reports on are bit-identical to those with them off (the
reports are host callbacks and change no arithmetic); the count of reports equals
:func:`jaxfid.kernel.rollout.progress_ticks` -- DFT blocks (:func:`_dft_blocks` of the run's
hold periods) x devices (x configurations x seed tiles when tiled) -- counted here from the
run's length.  A second run with 4 seeds per tile checks the tiled count.
"""

import math
import warnings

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


# -- issue 27 item 6: progress on all long work, host-side ---------------------------------
# References: the number of reports is counted by hand from the job's size (seeds per
# chunk, passes, the tiny study's one chunk and one group); the numbers with progress on
# equal those with it off (progress is host-side and changes nothing the kernel computes).

def test_evaluate_progress_is_quiet_by_default_and_host_side(capsys):
    from jaxfid.studies.study import evaluate

    cfg = table3_config("1", duration=6.0)
    seen = []
    s_on, r_on = evaluate(cfg, seeds=8, progress=lambda d, t: seen.append((d, t)))
    assert seen and seen[-1] == (8, 8) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    s_off, r_off = evaluate(cfg, seeds=8)
    assert "/8 seeds" not in capsys.readouterr().err  # quiet by default
    np.testing.assert_array_equal(r_on.C, r_off.C)
    assert s_on.metric == s_off.metric
    evaluate(cfg, seeds=8, progress=True)
    err = capsys.readouterr().err
    assert "evaluate 1: 8/8 seeds" in err
    with pytest.raises(ValueError, match="progress"):
        evaluate(cfg, seeds=8, progress="yes")


def test_gradient_reports_each_pass(capsys):
    from jaxfid.studies.gradient import metric_and_gradient

    # test_gradient's configuration, seeds and parameters: programs of the same shapes, which the
    # session's compilation cache can share (its forward pass compiles without remat: not that one)
    from test_gradient import CFG, PARAMS, SEEDS

    seen = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 12 s run: the metric's resolution warning
        metric_and_gradient(CFG, PARAMS + ["del_v"], SEEDS, progress=lambda d, t: seen.append((d, t)))
    # by hand: the nominal's run, the forward pass, three runs for del_v (k, k + 1, k - 1)
    assert seen == [(k, 5) for k in range(1, 6)]


TINY = {"name": "tiny", "base": {"base": "1", "duration": 6.0}, "seeds": 4,
        "parameters": {"del_m": [0.0, 0.05]}, "outputs": {"metric_paper": False}}


def test_study_output_phase_reports(tmp_path):
    from jaxfid.studies.study import run_study

    lines, calls = [], []
    run_study(TINY, tmp_path / "s", log=lines.append, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 1)]  # by hand: 2 points + nominal pair = 4 runs x 4 seeds, one chunk
    text = "\n".join(lines)
    assert "estimate" in lines[0]
    for part in ("linear verdicts: block 1/1 (4 configurations)", "summaries: group 1/1 done (2/2 points)",
                 "writing results.csv"):
        assert part in text, text


# -- issue 27 item 5: a study too large for the machine is refused before it is made -------
# Reference: the size in the message is the grid's product of value counts, counted here;
# the refusal comes before any grid point is made: _apply (which makes each point's
# configuration) is called only for the per-value checks (the sum of the value counts),
# never for the 10^7 points.

def test_huge_study_refused_before_its_points_exist(monkeypatch):
    from jaxfid.studies import study as st

    calls = [0]
    real = st._apply

    def counting(*a, **k):
        calls[0] += 1
        return real(*a, **k)

    monkeypatch.setattr(st, "_apply", counting)
    vals = {"del_m": [0.005 * i for i in range(100)], "dvar": [0.01 * i for i in range(1, 101)],
            "ts": [0.01 * i for i in range(2, 12)], "clip": [0.5 + 0.01 * i for i in range(100)]}
    raw = {"name": "huge", "base": "1", "parameters": vals, "seeds": 32}
    n = math.prod(len(v) for v in vals.values())
    assert n == 10**7
    with pytest.raises(ValueError, match=rf"{n} grid points x 32 seeds.*needs about \d+ MB"):
        st.resolve_study(raw)
    assert calls[0] <= sum(len(v) for v in vals.values())  # the per-value checks only
    # a small study under a tiny limit: refused with its size, before any folder is made
    with pytest.raises(ValueError, match=r"2 grid points x 4 seeds.*--max-memory"):
        st.run_study(TINY, "/nonexistent/never_made", max_memory_mb=1)


def test_plan_memory_counts_the_points():
    from jaxfid.studies.study import PLAN_BYTES_PER_POINT, plan_memory_bytes

    # by hand: 10^6 more points cost at least their plan entries
    a = plan_memory_bytes(10, 32, 12120)
    b = plan_memory_bytes(10 + 10**6, 32, 12120)
    assert b - a >= 10**6 * PLAN_BYTES_PER_POINT


def test_time_estimate_has_a_smaller_compile_term_with_a_cached_kernel(monkeypatch, tmp_path):
    from jaxfid import runtime

    monkeypatch.setattr(runtime, "_STATE", {**runtime._STATE, "compilation_cache": str(tmp_path)})
    assert engine.compile_estimate_s() == engine.COMPILE_S_COLD
    (tmp_path / "jit_rollout-abc-cache").write_bytes(b"x")
    assert engine.compile_estimate_s() == engine.COMPILE_S_CACHED < engine.COMPILE_S_COLD
    t = engine.time_estimate_s(3, 128, 12120, devices=2, load=False)  # 64 seeds per device: the full rate
    # by hand: the compile term plus 3 x 128 x 12120 trajectory-steps on 2 cores
    assert t == pytest.approx(engine.COMPILE_S_CACHED + 3 * 128 * 12120 / (2 * engine.STEPS_PER_S_PER_CORE))
    t16 = engine.time_estimate_s(3, 32, 12120, devices=2, load=False, compile_s=0.0)  # 16 per device: half the rate
    assert t16 == pytest.approx(2 * 3 * 32 * 12120 / (2 * engine.STEPS_PER_S_PER_CORE))
    assert engine.load_factor(2) >= 1.0
