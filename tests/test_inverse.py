"""Inverse dynamics (SPEC 7) against independent references."""

import control
import numpy as np
import pytest
import scipy.signal

from jaxfid.model.inverse import butterworth_q, command_filter, command_histories, design_inverse, y_des, ydes_rate

OMEGA = np.logspace(-1, 1, 80)


@pytest.fixture(scope="module")
def design():
    return design_inverse()


def _target(design, w):
    return np.diag([1.0 / np.polyval(q, 1j * w) for q in design.q])


def test_eq11_endpoints_and_rate():
    """Eq. 11: y_des(0) = 0, y_des(10) = 100, zero rate at both ends; the analytic rate
    agrees with a central difference (independent)."""
    assert y_des(0.0) == 0.0 and abs(y_des(10.0) - 100.0) < 1e-12
    t = np.linspace(0.01, 9.99, 500)
    h = 1e-6
    fd = (y_des(t + h) - y_des(t - h)) / (2 * h)
    assert np.max(np.abs(fd - ydes_rate(t))) < 1e-6
    assert abs(ydes_rate(1e-9)) < 1e-6 and abs(ydes_rate(10 - 1e-9)) < 1e-6


def test_relative_degrees_structure_and_slope(design):
    """d = (6, 6) after the dynamic extension of h_c; the structural degrees equal the
    high-frequency slope of P (decades per decade), an independent numerical check."""
    assert design.d == (6, 6)
    assert design.extension == (0, 1)
    assert np.allclose(design.hf_slope, -design.rd_structure, atol=0.05)


def test_y_sees_h_c_at_degree_5_without_extension(design):
    """The finding behind the extension: with 10/(s+10), y's relative degree w.r.t. h_c is
    5 (the collective reaches v directly, B[v, delta_C] = -0.059), equal to h's, while y_c
    reaches y at 6.  Checked on P's Markov parameters C A^k B (independent of the path
    search)."""
    P = design.P
    A, B, C = (np.asarray(m) for m in (P.A, P.B, P.C))
    mk = [C @ np.linalg.matrix_power(A, k) @ B for k in range(7)]
    # first nonzero Markov parameter index + 1 = relative degree
    def rd(i, j):
        for k, m in enumerate(mk):
            if abs(m[i, j]) > 1e-6:  # the leading parameters are O(10..1e5); zeros are exact
                return k + 1
    assert rd(0, 1) == 5 and rd(1, 1) == 5 and rd(0, 0) == 6


def test_butterworth_q_unit_dc_and_roots():
    """q has unit DC gain and its roots are on the w_q circle (Butterworth, scipy)."""
    for d in (1, 3, 6):
        q = butterworth_q(d, 2.0)
        assert abs(np.polyval(q, 0.0) - 1.0) < 1e-12
        assert np.allclose(np.abs(np.roots(q)), 2.0)


def test_unreflected_decoupler_PG_is_diag_inverse_q(design):
    """Snell's G: P G = diag(1/q_i) to 1e-8 on a frequency grid (Eq. 4)."""
    err = max(np.abs(design.P(1j * w) @ design.G(1j * w) - _target(design, w)).max() for w in OMEGA)
    assert err < 1e-8


def test_G_has_the_pade_zeros_as_unstable_poles(design):
    """G's unstable poles are P's right-half-plane zeros: those of the order-4 Pade of
    tau0 (control.pade, independent), once per axis."""
    num, _ = control.pade(0.2, 4)
    z = np.roots(num)
    for zk in z:
        assert np.sum(np.abs(design.unstable_poles - zk) < 1e-4) == 2


def test_reflected_decoupler_magnitude_and_phase(design):
    """Reflected G_r: |P G_r| = |1/q_i| (bound 1e-4 absolute, set by the double Pade zeros)
    and P G_r q_i is the all-pass a(s): its phase error after the best pure delay over
    0.1-10 rad/s is below 25 deg (the residual the time shift cannot remove)."""
    mags, phase = [], []
    for w in OMEGA:
        PG = design.P(1j * w) @ design.G_reflected(1j * w)
        T = _target(design, w)
        mags.append(np.abs(np.abs(PG) - np.abs(T)).max())
        phase.append(np.angle(PG[0, 0] / T[0, 0]))
        assert abs(PG[0, 1]) < 1e-4 and abs(PG[1, 0]) < 1e-4
    assert max(mags) < 1e-4
    ph = np.unwrap(phase)
    # best delay fit: phase ~ -w T
    Tfit = -np.sum(ph * OMEGA) / np.sum(OMEGA**2)
    resid = np.degrees(np.abs(ph + OMEGA * Tfit))
    assert resid.max() < 25.0
    assert 0.2 < Tfit < 0.6


def test_reflected_decoupler_is_stable(design):
    ev = np.linalg.eigvals(np.asarray(design.G_reflected.A))
    assert ev.real.max() < 1e-7


def test_command_filter_proper_and_unit_dc(design):
    """f = q/(s/w_h+1)^(d+1) is strictly proper with f(0) = 1 (scipy's tf2zpk, independent)."""
    for d, q in zip(design.d, design.q):
        f = command_filter(q, d, 50.0)
        num, den = f.num[0][0], f.den[0][0]
        assert len(den) - len(np.trim_zeros(num, "f")) == 1
        assert abs(np.polyval(num, 0) / np.polyval(den, 0) - 1) < 1e-12


def test_commands_track_desired_trajectory(design):
    """The nominal linear loop P driven by the commands (simulated independently with
    scipy.signal.lsim) tracks y_des and h_des to a few thousandths of a foot RMS; ydot_c is
    the rate of y_c (central difference away from the command transients)."""
    dt = 0.005
    c = command_histories(int(30.6 / dt), dt, 0.6, design=design)
    u = np.stack([c.y_c, c.h_c], axis=1)
    P = design.P
    _, y, _ = scipy.signal.lsim((np.asarray(P.A), np.asarray(P.B), np.asarray(P.C), np.asarray(P.D)), u, c.time - c.time[0])
    e = y - np.stack([c.y_des, c.h_des], axis=1)
    rms = np.sqrt(np.mean(e**2, axis=0))
    assert np.all(rms < 0.01), rms
    g = np.gradient(c.y_c, dt)
    smooth = (np.abs(c.time + c.shift[0]) > 0.3) & (np.abs(c.time - 10 + c.shift[0]) > 0.3)
    assert np.max(np.abs(g - c.ydot_c)[smooth]) < 1e-3 * np.max(np.abs(c.ydot_c))
    assert 0.0 <= c.shift[0] <= 0.6 and 0.0 <= c.shift[1] <= 0.6


def test_snell_commands_close_to_noncausal_exact_inversion():
    """Independent check (SPEC 7): a non-causal frequency-domain inversion of the nominal
    loop with exact delays (no Pade, no reflection) gives commands within 0.005 ft of
    Snell's, and both track to a few thousandths of a foot RMS in the discrete cues-off
    loop."""
    from jaxfid.config import table3_config
    from jaxfid.model.inverse import noncausal_commands
    from jaxfid.discrete import commands_for
    from jaxfid.studies.engine import simulate

    cfg = table3_config("nominal", cues=False, duration=30.0)
    nc = noncausal_commands(cfg.steps, cfg.dt, cfg.lead_in)
    c = commands_for(cfg)
    assert np.abs(c.y_c - nc.y_c).max() < 5e-3 and np.abs(c.h_c - nc.h_c).max() < 5e-3
    r = simulate([cfg], [0])
    r_nc = simulate([cfg], [0], commands=nc)
    assert np.all(r.rms_err[0, 0] < 0.01) and np.all(r_nc.rms_err[0, 0] < 0.01), (r.rms_err, r_nc.rms_err)
    np.testing.assert_allclose(r.rms_err[0, 0], r_nc.rms_err[0, 0], rtol=0.1)
