"""The multiaxis pilot/vehicle loop as a signal network, the K_PF solve and the loop report.

Signals (all names used throughout jaxfid):

* externals: ``y_c``, ``ydot_c``, ``h_c`` (commands from :mod:`jaxfid.model.inverse`);
* vehicle: ``h, hdot, hddot, y, ydot, yddot, phi, p``, controls ``delta_A``, ``delta_C``;
* visual (``del_v``-delayed): ``phi_v, y_v, ydot_v, h_v, hdot_v``;
* motion (``del_m``-delayed, then W(s)): ``p_felt, yddot_felt, hddot_felt``;
* Eq. 10 blend: ``phi_sensed = 0.75 phi_v + 0.25/32.2 yddot_felt``;
* visual errors and their cue outputs: ``phi_e, y_e, ydot_e, h_e, hdot_e`` ->
  ``*_hat``;
* outer-loop outputs (inner commands C): ``phi_c``, ``hdot_c``;
* structural model per axis: ``ue_<axis>`` (Y_e output after tau0), ``u_<axis>``,
  ``deltaM_<axis>``, ``u_m_<axis>`` (HQSF numerator).

Loop names: inner ``roll``, ``heave``; outer ``y``, ``h``.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import control
import numpy as np
import scipy.optimize

from ..config import CUE_CHANNELS
from .motion import AXIS_SIGNAL, check_kind, motion_filter, MOTION_KINDS
from .network import Cue, Delay, Lti, Network, static_block, tf_block
from .notation import parse
from .pilot import PilotParams, nominal_pilot
from .vehicle import bo105

__all__ = [
    "INNER", "OUTER", "CUE_CHANNELS", "build_network", "solve_k_pf", "solved_pilot",
    "loop_gain", "loop_margins", "closed_loop_stable", "unstable_modes", "loop_report", "check_delay",
]

INNER = ("roll", "heave")
OUTER = ("y", "h")
_AXIS_CONTROL = {"roll": "delta_A", "heave": "delta_C"}
_AXIS_ERROR = {"roll": "phi_e", "heave": "hdot_e"}
_AXIS_COMMAND = {"roll": "phi_c", "heave": "hdot_c"}
_OUTER_BREAK = {"y": "phi_c", "h": "hdot_c"}


def check_delay(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite delay >= 0 s, got {value}")
    return value


def build_network(pilot: PilotParams, motion: str = "perfect", *, del_m: float = 0.0,
                  del_v: float = 0.0, motion_overrides: dict | None = None,
                  vehicle=None, lateral: str = "two_cues") -> Network:
    """The block diagram of SPEC 4-5 (Fig. 10 of the paper) for one configuration.

    ``pilot`` must have numeric K_PF in both inner loops (see :func:`solved_pilot`).
    ``lateral='two_cues'`` (default) forms phi_c from the separately cued y_e and ydot_e
    (SPEC 5); ``'combined'`` applies Yp_y = K (s+z)/(s+p) to y_e alone -- the same linear
    system when ydot_c = d/dt y_c and cues are off; used to build the plant P of the
    inverse dynamics, whose inputs are y_c and h_c only.
    """
    if lateral not in ("two_cues", "combined"):
        raise ValueError(f"build_network: lateral must be 'two_cues' or 'combined', got {lateral!r}")
    check_kind(motion)
    check_delay("del_m", del_m)
    check_delay("del_v", del_v)
    for ax in INNER:
        if getattr(pilot, ax).K_PF is None:
            raise ValueError(f"build_network: pilot.{ax}.K_PF is None; call solved_pilot() first")
    veh = vehicle if vehicle is not None else bo105()
    els = [Lti("vehicle", veh, tuple(veh.input_labels), tuple(veh.output_labels))]
    for s in ("phi", "y", "ydot", "h", "hdot"):
        els.append(Delay(f"del_v.{s}", del_v, s, f"{s}_v", "visual"))
    felt = {"roll": "p_felt", "lateral": "yddot_felt", "vertical": "hddot_felt"}
    for axis, sig in AXIS_SIGNAL.items():
        els.append(Delay(f"del_m.{sig}", del_m, sig, f"{sig}_m", "motion"))
        els.append(tf_block(f"W.{axis}", motion_filter(motion, axis, motion_overrides), f"{sig}_m", felt[axis]))
    # Eq. 10 blend and the visual errors
    kb = pilot.blend_accel / pilot.g
    if pilot.roll_cue_on == "error":
        els.append(static_block("blend", [[pilot.blend_visual, kb]], ["phi_v", "yddot_felt"], ["phi_sensed"]))
        els.append(static_block("err.phi", [[1.0, -1.0]], ["phi_c", "phi_sensed"], ["phi_e"]))
        els.append(Cue("phi_e", "phi_e", "phi_e_hat"))
        phi_err_used = "phi_e_hat"
    else:
        els.append(Cue("phi_e", "phi_v", "phi_v_hat"))
        els.append(static_block("blend", [[pilot.blend_visual, kb]], ["phi_v_hat", "yddot_felt"], ["phi_sensed"]))
        els.append(static_block("err.phi", [[1.0, -1.0]], ["phi_c", "phi_sensed"], ["phi_e"]))
        phi_err_used = "phi_e"
    errs = (("y", "y_c"), ("ydot", "ydot_c"), ("h", "h_c"), ("hdot", "hdot_c"))
    if lateral == "combined":
        errs = errs[:1] + errs[2:]
    for s, c in errs:
        els.append(static_block(f"err.{s}", [[1.0, -1.0]], [c, f"{s}_v"], [f"{s}_e"]))
        els.append(Cue(f"{s}_e", f"{s}_e", f"{s}_e_hat", rate=CUE_CHANNELS[f"{s}_e"]))
    # outer loops
    o = pilot.outer
    zy, zd = (o.Yp_y_zero, 1.0) if not o.lateral_text_reading else (1.0, o.Yp_y_zero)
    if lateral == "combined":
        outer_y = control.ss(control.tf([o.Yp_y_gain * zd, o.Yp_y_gain * zy], [1.0, o.Yp_y_pole]))
        els.append(Lti("Yp_y", outer_y, ("y_e_hat",), ("phi_c",)))
    else:
        outer_y = control.ss([[-o.Yp_y_pole]], [[zy, zd]], [[o.Yp_y_gain]], [[0.0, 0.0]])
        els.append(Lti("Yp_y", outer_y, ("y_e_hat", "ydot_e_hat"), ("phi_c",)))
    els.append(static_block("Yp_h", [[o.Yp_h]], ["h_e_hat"], ["hdot_c"]))
    # inner loops (structural model)
    for ax, err_hat, felt_sig in (("roll", phi_err_used, "p_felt"), ("heave", "hdot_e_hat", "hddot_felt")):
        il = getattr(pilot, ax)
        ctl = _AXIS_CONTROL[ax]
        els.append(tf_block(f"Y_e.{ax}", parse(il.Y_e), err_hat, f"ue0_{ax}"))
        els.append(Delay(f"tau0.{ax}", pilot.tau0, f"ue0_{ax}", f"ue_{ax}", "pilot"))
        els.append(static_block(f"junction.{ax}", [[1.0, -1.0, -il.K_mdot]], [f"ue_{ax}", f"u_m_{ax}", felt_sig], [f"u_{ax}"]))
        els.append(tf_block(f"Y_NM.{ax}", parse(il.Y_NM), f"u_{ax}", f"deltaM_{ax}"))
        els.append(tf_block(f"Y_FS.{ax}", parse(il.Y_FS), f"deltaM_{ax}", ctl))
        els.append(static_block(f"Y_PF.{ax}", [[il.K_PF]], [ctl], [f"u_m_{ax}"]))
    return Network(els)


# -- loop gains ----------------------------------------------------------------------
def _inner_single_axis(net: Network, axis: str) -> Network:
    other = _AXIS_CONTROL["heave" if axis == "roll" else "roll"]
    return net.cut("phi_c", "hdot_c", other, _AXIS_ERROR[axis])


def loop_gain(net: Network, loop: str, omega, *, single_axis: bool = True) -> np.ndarray:
    """L(j w) of a loop, delays exact, cues off.

    Inner loops are broken at their visual error (phi_e, hdot_e) with both outer loops
    open and, if ``single_axis``, the other axis' control held at zero.  Outer loops are
    broken at their output (phi_c for ``y``, hdot_c for ``h``) with every other loop closed.
    """
    if loop in INNER:
        cut = _inner_single_axis(net, loop) if single_axis else net.cut("phi_c", "hdot_c", _AXIS_ERROR[loop])
        brk = _AXIS_ERROR[loop]
    elif loop in OUTER:
        brk = _OUTER_BREAK[loop]
        cut = net.cut(brk)
    else:
        raise ValueError(f"loop: unknown loop {loop!r}; expected one of {INNER + OUTER}")
    core = cut.core(delays="port", cues="off")
    H = core.freqresp(omega, externals=[brk])
    return -H[:, core.index(brk + "__ret"), 0]


def _k_pf_loop(pilot: PilotParams, axis: str, k: float, w: float, complex_value: bool = False):
    p = replace(pilot, **{axis: replace(getattr(pilot, axis), K_PF=float(k))})
    other = "heave" if axis == "roll" else "roll"
    if getattr(p, other).K_PF is None:
        p = replace(p, **{other: replace(getattr(p, other), K_PF=1.0)})  # cut away: value unused
    L = loop_gain(build_network(p, "perfect"), axis, [w])[0]
    return L if complex_value else abs(L)


def solve_k_pf(pilot: PilotParams, axis: str) -> float:
    """[R] K_PF giving the single-axis inner loop its crossover (SPEC 4).

    Nominal vehicle, perfect motion, cues off, delays exact, Eq. 10 blend in the roll
    loop.  Among the roots of |L(j w_c)| = 1 in ``pilot.k_pf_range`` the first whose
    closed inner loop is stable is returned (the lowest if none is).
    """
    if axis not in INNER:
        raise ValueError(f"solve_k_pf: unknown axis {axis!r}; expected one of {INNER}")
    wc = pilot.inner_crossover
    lo, hi = pilot.k_pf_range
    # Y_PF = K enters the loop as one scalar gain, so L(K) at fixed w is a linear
    # fractional function (alpha + beta K) / (1 + gamma K): three evaluations fix it
    # (a fourth checks it) and the crossover condition is then solved in closed form.
    L = lambda k: _k_pf_loop(pilot, axis, k, wc, complex_value=True)
    l0, l1, l2 = L(0.0), L(1.0), L(2.0)
    beta, gamma = np.linalg.solve(np.array([[1.0, -l1], [2.0, -2.0 * l2]]), np.array([l1 - l0, l2 - l0]))
    mob = lambda k: (l0 + beta * k) / (1.0 + gamma * k)
    if abs(mob(5.0) - L(5.0)) > 1e-8 * abs(L(5.0)):
        mob = L  # not linear fractional (should not happen): evaluate directly
    ks = np.logspace(np.log10(lo), np.log10(hi), 2001)
    f = np.array([abs(mob(k)) - 1.0 for k in ks])
    idx = np.nonzero(np.sign(f[:-1]) != np.sign(f[1:]))[0]
    if idx.size == 0:
        raise ValueError(
            f"K_PF ({axis}): no value in k_pf_range={pilot.k_pf_range} gives |L(j{wc})| = 1 "
            f"(|L| spans {f.min() + 1:.3g}..{f.max() + 1:.3g}); widen k_pf_range or change inner_crossover"
        )
    roots = [scipy.optimize.brentq(lambda k: abs(mob(k)) - 1.0, ks[i], ks[i + 1], xtol=1e-15, rtol=1e-15) for i in idx]
    for r in roots:
        p = replace(pilot, **{axis: replace(getattr(pilot, axis), K_PF=r)})
        other = "heave" if axis == "roll" else "roll"
        if getattr(p, other).K_PF is None:
            p = replace(p, **{other: replace(getattr(p, other), K_PF=1.0)})
        if closed_loop_stable(build_network(p, "perfect"), axis):
            return float(r)
    return float(roots[0])


@functools.lru_cache(maxsize=32)
def solved_pilot(pilot: PilotParams | None = None) -> PilotParams:
    """``pilot`` (default: Table 2) with every ``K_PF = None`` solved by :func:`solve_k_pf`."""
    pilot = pilot or nominal_pilot()
    for ax in INNER:
        if getattr(pilot, ax).K_PF is None:
            pilot = replace(pilot, **{ax: replace(getattr(pilot, ax), K_PF=solve_k_pf(pilot, ax))})
    return pilot


# -- margins and stability -----------------------------------------------------------
def loop_margins(L_of_w, omega=None) -> dict:
    """Every 0 dB crossing, the lowest (crossover), phase margin there, gain margin.

    ``L_of_w`` maps an array of frequencies to L(j w).  The gain margin is taken at the
    lowest frequency above the (lowest) gain crossover where the unwrapped phase crosses
    -180 deg (mod 360); phase crossings below it (conditionally stable loops) are not
    margins in the usual sense and are not reported.
    """
    omega = np.logspace(-2, 2, 4001) if omega is None else np.asarray(omega)
    L = L_of_w(omega)
    mag = np.abs(L)
    f = np.log(mag)
    idx = np.nonzero(np.sign(f[:-1]) != np.sign(f[1:]))[0]
    crossings = []
    for i in idx:
        g = lambda w: np.log(np.abs(L_of_w(np.array([w]))[0]))
        crossings.append(float(scipy.optimize.brentq(g, omega[i], omega[i + 1], xtol=1e-13)))
    phase = np.unwrap(np.angle(L))
    pm = None
    if crossings:
        wc = crossings[0]
        i = int(np.searchsorted(omega, wc))
        ph_c = np.angle(L_of_w(np.array([wc]))[0])
        # unwrap the single value onto the grid's branch
        ref = phase[min(i, omega.size - 1)]
        ph_c = ph_c + 2 * np.pi * np.round((ref - ph_c) / (2 * np.pi))
        pm = float(np.degrees(ph_c) + 180.0)
        pm = (pm + 180.0) % 360.0 - 180.0
    k = np.floor((phase + np.pi) / (2 * np.pi))
    jdx = np.nonzero(np.diff(k) != 0)[0]
    if crossings:
        jdx = jdx[omega[jdx + 1] > crossings[0]]
    gm = wpc = None
    if jdx.size:
        j = jdx[0]
        target = (k[j] if k[j + 1] < k[j] else k[j + 1]) * 2 * np.pi - np.pi
        t = (target - phase[j]) / (phase[j + 1] - phase[j])
        wpc = float(omega[j] * (omega[j + 1] / omega[j]) ** t)
        gm = float(-20 * np.log10(np.abs(L_of_w(np.array([wpc]))[0])))
    return {
        "crossover_rad_s": crossings[0] if crossings else None,
        "crossings_rad_s": crossings,
        "phase_margin_deg": pm,
        "gain_margin_db": gm,
        "phase_crossover_rad_s": wpc,
    }


_LOOP_SIGNALS = {
    "roll": ("u_m_roll", "delta_A", "deltaM_roll", "u_roll", "ue_roll", "phi_sensed", "phi_e"),
    "heave": ("u_m_heave", "delta_C", "deltaM_heave", "u_heave", "ue_heave", "hdot_v", "hdot_e"),
}


def unstable_modes(A: np.ndarray, C: np.ndarray | None = None, *, tol: float = 1e-9) -> np.ndarray:
    """Eigenvalues of ``A`` with Re >= -tol that ``C`` observes.

    A mode is observed when its eigenvector v has |C v| / |v| above 1e-8 times the largest
    such ratio over all modes (scale free: the hidden kinematic integrators give ~1e-14).
    Modes ``C`` cannot see (for example the kinematic integrators y, h and the w state
    when their loops are open) are hidden from the loop and do not make it unstable.
    """
    if not A.size:
        return np.zeros(0, complex)
    ev, V = np.linalg.eig(A)
    sel = ev.real >= -tol
    if C is None:
        return ev[sel]
    ratio = np.linalg.norm(C @ V, axis=0) / np.linalg.norm(V, axis=0)
    seen = ratio > 1e-8 * max(ratio.max(), 1e-300)
    return ev[sel & seen]


def closed_loop_stable(net: Network, loop: str | None = None, *, pade_order: int = 6,
                       single_axis: bool = True) -> bool:
    """Linear stability with Pade delays of ``pade_order``.

    ``loop`` in INNER: that inner loop closed, outer loops open (other axis' control at
    zero if ``single_axis``); modes the loop's own signals cannot observe (the open
    kinematic integrators) are excluded by a PBH test.  ``None`` or an outer loop: the
    whole multiaxis loop, every mode counted.
    """
    C = None
    if loop in INNER:
        other = _AXIS_CONTROL["heave" if loop == "roll" else "roll"]
        net = net.cut("phi_c", "hdot_c", other) if single_axis else net.cut("phi_c", "hdot_c")
    core = net.core(delays="pade", cues="off", pade_order=pade_order)
    if loop in INNER:
        C = core.C[[core.index(s) for s in _LOOP_SIGNALS[loop] if s in core.signals]]
    return unstable_modes(core.A, C).size == 0


def loop_report(pilot: PilotParams | None = None, motions=MOTION_KINDS, *, del_m: float = 0.0,
                del_v: float = 0.0) -> dict:
    """The loop design report of ``jaxfid loops`` (issue 2, item 6).

    Pilot parameters are the nominal (perfect-motion) ones for every motion kind.
    """
    pilot = solved_pilot(pilot)
    rep = {}
    for m in motions:
        net = build_network(pilot, m, del_m=del_m, del_v=del_v)
        full = closed_loop_stable(net)
        rep[m] = {}
        for lp in INNER + OUTER:
            d = loop_margins(lambda w, lp=lp: loop_gain(net, lp, w))
            d.pop("phase_crossover_rad_s")
            entry = {}
            if lp in INNER:
                entry["K_PF"] = getattr(pilot, lp).K_PF
            entry.update(d)
            entry["stable"] = closed_loop_stable(net, lp) if lp in INNER else full
            rep[m][lp] = entry
    return rep
