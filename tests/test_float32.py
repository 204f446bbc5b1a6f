"""float32, the throughput option, against float64, the reference (SPEC 11; issue 15 item 1).

Both precisions run Table 3 (the nominal, configurations 1-13 on seeds 0-15 and the
independent nominal ensemble on seeds 10**6 + 0..15), 20 s runs.  Every bound is derived
from float32's unit roundoff and the run length:

    eps = 2**-24 (float32's unit roundoff),  N = steps of the run (20.6 s / 5 ms = 4120),
    s   = eps * sqrt(N) = 3.8e-6

``s`` is the relative error of N roundings of independent sign accumulated as a random
walk (every step rounds the state, the delay lines and the DFT sums to float32).  A
quantity then gets ``K s`` times its scale, K the loop's amplification of rounding for
that quantity, stated below with the largest float32 - float64 difference measured on
this run, in units of s:

======================================  ======================  =========  ====================
quantity                                scale                   K (bound)  measured
======================================  ======================  =========  ====================
C, U per record and axis                max over w of |C|, |U|  40, 100    9.5 (C), 23 (U)
RMS tracking error per record (ft)      max |y_des| = 100 ft    5          0.8
metric, metric_roll/heave, noise_floor  the value               10         2.0
metric_mean, its 95% interval,          the value               40         6.8 (mean), 12.7 (CI),
noise_floor_mean                                                           3.6 (floor)
======================================  ======================  =========  ====================

Why the scales: the tracking error is the difference of two ~100 ft numbers (y and
y_des), so its error is set by 100 ft, not by its own size (0.15-4 ft); the DFTs of a
record carry an error at the level of their largest value (the maneuver's low-frequency
peak), not of each frequency's; the per-record metric compares one record's |U/C|
frequency by frequency, without the seed average of the ensemble H1 (which sums |C|^2
over seeds), so its error is larger, most where a record's |C(w)| is small.

The same run at 10 s and 40 s (in units of that run's s): C 7.4 / 11.3, U 14 / 22, RMS
error 1.2 / 0.4, ensemble metrics 4.2 / 1.4, metric_mean 24.8 at 40 s and 240 at 10 s,
where one record of configuration 10 has |C| nearly vanishing at a grid frequency: the
bounds hold for this run length and these seeds; a record like that can exceed the
per-record one elsewhere.  Unstable configurations (9, 11, 13) are compared by status and
unstable fraction only: their growing modes amplify rounding without bound, and no metric
uses their DFTs.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxfid.config import TABLE3, table3_config
from jaxfid.studies.engine import simulate

EPS32 = 2.0**-24  #: float32 unit roundoff
DURATION = 20.0
N_SEEDS = 16
NOMINAL_B_OFFSET = 10**6  # SPEC 8: the independent nominal ensemble's seeds start here
K = {"C": 40.0, "U": 100.0, "rms_err": 5.0, "ensemble": 10.0, "per_record": 40.0}
ENSEMBLE_KEYS = ("metric", "metric_roll", "metric_heave", "noise_floor")
PER_RECORD_KEYS = ("metric_mean", "metric_ci_low", "metric_ci_high", "noise_floor_mean")


def _summarize(result, indices, nominal_index, nominal_B_index):
    """The summary under test (``jaxfid.estimate.summary.summarize``), as (columns, HQSF) pairs."""
    from jaxfid.estimate.summary import summarize

    return [(s.row(), s.hqsf) for s in summarize(result, indices, nominal_index, nominal_B_index)]


def _table3_run(dtype):
    names = list(TABLE3)
    cfgs = [table3_config(n, duration=DURATION) for n in names]
    cfgs.append(table3_config("nominal", duration=DURATION, name="nominal_B"))
    seeds = np.arange(N_SEEDS)
    r = simulate(cfgs, [seeds] * len(names) + [seeds + NOMINAL_B_OFFSET], dtype=dtype)
    summ = [s for s, _ in _summarize(r, range(len(names)), 0, len(names))]
    return r, summ


@pytest.fixture(scope="module")
def runs():
    a, sa = _table3_run("float64")
    b, sb = _table3_run("float32")
    return a, sa, b, sb


def _steps(r):
    return r.configs[0].steps


def violations(a, sa, b, sb, *, C32=None, U32=None) -> list:
    """Every float32 quantity outside its bound (see the module docstring); [] when all hold.

    ``C32``/``U32`` replace the float32 run's DFTs (for the broken variants)."""
    s = EPS32 * np.sqrt(_steps(a))
    C32 = b.C if C32 is None else C32
    U32 = b.U if U32 is None else U32
    bad = []
    names = list(TABLE3)
    stable = [i for i, x in enumerate(sa) if x["status"] == "stable"] + [len(names)]  # + the nominal_B ensemble
    for i, (x, y) in enumerate(zip(sa, sb)):
        if x["status"] != y["status"] or x["unstable_fraction"] != y["unstable_fraction"]:
            bad.append(("status", names[i], x["status"], y["status"], x["unstable_fraction"], y["unstable_fraction"]))
    for nm, A, B in (("C", a.C, C32), ("U", a.U, U32)):
        A, B = A[stable], B[stable].astype(A.dtype)
        rel = np.abs(B - A).max(axis=-1) / np.abs(A).max(axis=-1)  # (config, seed, axis)
        if not rel.max() <= K[nm] * s:
            bad.append((nm, float(rel.max() / s), K[nm]))
    d_rms = np.abs(b.rms_err[stable] - a.rms_err[stable]).max()
    y_max = max(np.abs(a.commands.y_des).max(), np.abs(a.commands.h_des).max())
    if not d_rms <= K["rms_err"] * s * y_max:
        bad.append(("rms_err", float(d_rms / (s * y_max)), K["rms_err"]))
    for i, (x, y) in enumerate(zip(sa, sb)):
        if x["status"] != "stable":
            continue
        for keys, kk in ((ENSEMBLE_KEYS, K["ensemble"]), (PER_RECORD_KEYS, K["per_record"])):
            for k in keys:
                if x[k] == 0.0:  # the nominal against itself: both exactly 0
                    if y[k] != 0.0:
                        bad.append((k, names[i], x[k], y[k]))
                    continue
                units = abs(y[k] - x[k]) / abs(x[k]) / s
                if not units <= kk:
                    bad.append((k, names[i], float(units), kk))
    return bad


def test_float32_table3_within_rounding_bounds(runs):
    """float32 gives every Table 3 configuration float64's status and unstable fraction,
    and C, U, the RMS tracking errors, ``metric``, its per-axis values, ``metric_mean``,
    its 95% interval and both noise floors within the bounds of the module docstring
    (K eps sqrt(N) times each quantity's scale; 16 seeds, 20 s).  Reference: the float64
    run of the same seeds."""
    a, sa, b, sb = runs
    assert b.C.dtype == np.complex64 and a.C.dtype == np.complex128
    assert [x["status"] for x in sa] == ["unstable" if n in ("9", "11", "13") else "stable" for n in TABLE3]
    assert violations(a, sa, b, sb) == []


def test_float32_bounds_catch_a_lost_digit(runs):
    """The bounds can fail: the float32 DFTs rounded to float16 (relative 2**-11 per
    component, 128 s at this run length) break the C and U bounds (measured 118 s and
    125 s), and the ensemble metrics recomputed from them break theirs (noise floor 46 s,
    per-axis metrics 22 s, against 10 s).  The per-record metric moves only 7.5 s: those
    rounding errors have independent signs from frequency to frequency and average out
    over the 199 grid points, unlike the loop's own float32 errors (reference: the same
    float64 run; s = eps sqrt(N) of the module docstring)."""
    a, sa, b, sb = runs
    half = lambda z: z.real.astype(np.float16).astype(np.float32) + 1j * z.imag.astype(np.float16).astype(np.float32)
    C16, U16 = half(b.C), half(b.U)
    bad = violations(a, sa, b, sb, C32=C16, U32=U16)
    assert {v[0] for v in bad} >= {"C", "U"}, bad
    b16 = b._replace(C=C16, U=U16)
    sb16 = [s for s, _ in _summarize(b16, range(len(TABLE3)), 0, len(TABLE3))]
    bad = {v[0] for v in violations(a, sa, b16, sb16)}
    assert bad >= {"C", "U", "noise_floor", "metric_roll", "metric_heave"}, bad
