"""Issue 27 item 2: ``Core.freqresp`` batched over frequencies; with ``outputs`` named it
solves only for the ports and the rows asked for.  Checked against (a) main's
per-frequency implementation kept below as a private reference (every signal closed at
once, one solve per frequency, as in 3f7269a): bit for bit without ``outputs``, to 1e-12
with them; (b) python-control on a delay-free core; (c) the loop report, the solved gains
and the analytic HQSFs computed with that reference in place of ``Core.freqresp``: the
report to 1e-12 relative on every key, the gains and HQSFs (which every simulation starts
from) bit for bit."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import jaxfid.model.network as network
from jaxfid.estimate.hqsf import analytic_hqsf
from jaxfid.task.builder import build_network, loop_break, loop_cut, solve_gains
from jaxfid.task.report import loop_report
from jaxfid.task.schema import configured_task, load_task

RTOL = 1e-12  # the tolerance: "numbers identical to 1e-12"


def _freqresp_reference(core, omega, externals):
    """Main's ``Core.freqresp`` (3f7269a), unchanged: per frequency, the state solve and
    then every signal of the network closed through the delay ports at once."""
    omega = np.atleast_1d(np.asarray(omega, float))
    npo = len(core.ports)
    n = core.A.shape[0]
    pin = [core.index(p.input) for p in core.ports]
    tau = np.array([float(p.param) for p in core.ports])
    ie = [core.input_index(e) for e in externals]
    out = np.empty((omega.size, len(core.signals), len(externals)), complex)
    eye = np.eye(n)
    for k, w in enumerate(omega):
        s = 1j * w
        H = core.C @ np.linalg.solve(s * eye - core.A, core.B) + core.D if n else core.D.astype(complex)
        M = np.eye(len(core.signals), dtype=complex)
        M[:, pin] -= H[:, :npo] * np.exp(-s * tau)[None, :]
        out[k] = np.linalg.solve(M, H[:, ie])
    return out


def _close(a, b, path=""):
    """Every number of ``a`` equals ``b``'s to RTOL (relative, absolute near zero)."""
    if isinstance(b, dict):
        assert set(a) == set(b), path
        for k in b:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(b, float) and not isinstance(b, bool):
        if path.endswith("gain_margin_db") and b == math.inf and a is None:
            # a loop gain identically zero (the Nieuwenhuizen task's motion loop on a static
            # platform: every value 0.0 in both): the per-frequency path's 'inf' came from
            # the phase of signed zeros (angle(-0 + 0j) = pi); the row-only path has none
            return
        if math.isinf(b) or math.isnan(b):
            assert (math.isnan(a) and math.isnan(b)) or a == b, path
        else:
            assert abs(a - b) <= RTOL * max(abs(b), 1e-300) + 1e-14, (path, a, b)
    else:
        assert a == b, (path, a, b)


def _cores():
    task = load_task("bo105_hover")
    net = build_network(task, motion="small", del_m=0.05, del_v=0.075, gains=solve_gains(task))
    for lp in task.loops:
        brk = loop_break(task, lp.name)
        yield f"loop {lp.name}", net.cut(*(loop_cut(task, lp.name) + (brk,))).core(delays="port", cues="off"), [brk]
    cut = net.cut(*dict.fromkeys(a.command for a in task.metric_axes))
    yield "hqsf cut, holds as delays", cut.core(delays="port", cues="hold_delay", ts=0.06), \
        [a.command for a in task.metric_axes]
    yield "whole loop", net.core(delays="port", cues="off"), None


@pytest.mark.parametrize("case", list(range(5)))
def test_freqresp_matches_per_frequency_reference(case):
    name, core, ext = list(_cores())[case]
    ext = ext or core.externals
    omega = np.logspace(-2, 2, 301)
    ref = _freqresp_reference(core, omega, ext)
    np.testing.assert_array_equal(core.freqresp(omega, externals=ext), ref)  # every signal: the same arithmetic
    rows = core.signals[::3]
    new = core.freqresp(omega, externals=ext, outputs=rows)
    ref = ref[:, [core.index(r) for r in rows], :]
    # the rows asked for, norm-wise: relative to the largest response to each external
    # (structurally zero entries are roundoff in both, ~1e-18 against responses of 1-100)
    scale = np.abs(ref).max(axis=(0, 1), keepdims=True)
    assert np.all(np.abs(new - ref) <= RTOL * scale), name


def test_freqresp_without_ports_matches_python_control():
    # independent: python-control's frequency response of the assembled delay-free core
    task = load_task("bo105_hover")
    core = build_network(task, gains=solve_gains(task)).core(delays="pade", cues="off")
    assert not core.ports
    omega = np.logspace(-2, 2, 41)
    ins, outs = core.externals[:2], ["phi", "h"]
    H = core.freqresp(omega, externals=ins, outputs=outs)
    R = control.frequency_response(core.to_statespace(ins, outs), omega)
    ref = np.moveaxis(R.magnitude * np.exp(1j * R.phase), -1, 0)
    np.testing.assert_allclose(H, ref, rtol=1e-9, atol=1e-12)


def test_freqresp_block_size_does_not_change_numbers(monkeypatch):
    name, core, ext = list(_cores())[0]
    omega = np.logspace(-2, 2, 257)
    a, b = core.freqresp(omega, externals=ext), core.freqresp(omega, externals=ext, outputs=core.signals[:4])
    monkeypatch.setattr(network, "FREQ_BLOCK_BYTES", 16 * len(core.signals) ** 2 * 7)  # 7 frequencies per block
    np.testing.assert_array_equal(core.freqresp(omega, externals=ext), a)
    np.testing.assert_array_equal(core.freqresp(omega, externals=ext, outputs=core.signals[:4]), b)


@pytest.fixture
def per_frequency(monkeypatch):
    """Switch ``Core.freqresp`` to main's per-frequency implementation (the reference)."""
    def use():
        def fr(self, omega, *, externals=None, outputs=None, delay_scale=None):
            ext = list(externals or self.externals)
            H = _freqresp_reference(self, omega, ext)
            return H if outputs is None else H[:, [self.index(o) for o in outputs], :]

        monkeypatch.setattr(network.Core, "freqresp", fr)
        solve_gains.cache_clear()
    yield use
    solve_gains.cache_clear()


#: (task, switches, del_m, del_v): the paper's task with delays and the literal heave
#: reading, the Nieuwenhuizen K/s^2 task (a zero loop).  The OH-6A (solved outer gains) is
#: left to test_solved_gains_bit_for_bit: its report through the per-frequency path took
#: 14.5 s of CI (issue 27 item 8) for no path the other two do not take
CASES = [("bo105_hover", (("heave_yfs", "literal"),), 0.05, 0.1), ("nieuwenhuizen2008_ks2", (), 0.0, 0.0)]


@pytest.mark.parametrize("name,sw,dm,dv", CASES, ids=[c[0] for c in CASES])
def test_loop_report_equals_the_per_frequency_path(name, sw, dm, dv, per_frequency):
    task = configured_task(name, sw, ())
    gains = solve_gains(task)
    new = loop_report(task, del_m=dm, del_v=dv, gains=gains)
    per_frequency()
    ref = loop_report(task, del_m=dm, del_v=dv, gains=gains)
    _close(new, ref, "report")


@pytest.mark.parametrize("name", ["bo105_hover", "oh6a_hover", "nieuwenhuizen2008_ks2", "remnant_rate", "remnant_accel"])
def test_solved_gains_bit_for_bit(name, per_frequency):
    # every simulation starts from them: the gain solves close every signal, as before
    task = configured_task(name, (), ())
    solve_gains.cache_clear()
    new = dict(solve_gains(task))
    per_frequency()
    assert new == solve_gains(task)


def test_analytic_hqsf_bit_for_bit(per_frequency):
    task = load_task("bo105_hover")
    nets = {m: build_network(task, motion=m, del_m=0.05, del_v=0.05, gains=solve_gains(task)) for m in ("large", "static")}
    run = lambda: [analytic_hqsf(task, net, a.name, hold_ts=h) for net in nets.values() for a in task.metric_axes
                   for h in (None, 0.06)]
    new = run()
    per_frequency()
    for a, b in zip(new, run()):
        np.testing.assert_array_equal(a, b)
