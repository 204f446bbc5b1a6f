"""Structural model of the human pilot (paper's Fig. 8, Table 2; SPEC section 4).

Per inner-loop axis (``roll``: controlled variable phi, control delta_A; ``heave``:
hdot, delta_C)::

    e       = c - m_seen
    e_hat   = VisualCue(e)
    u       = Y_e e_hat(t - tau0) - Y_PF delta - K_mdot mdot_felt
    delta_M = Y_NM u
    delta   = Y_FS delta_M
    u_m     = Y_PF delta                  (proprioceptive signal; HQSF = |U_M / C|, Eq. 8)

and the outer loops ``phi_c = Yp_y (y_c - y)``, ``hdot_c = Yp_h (h_c - h)`` (SPEC 5).

Tags: [P] paper, [L] literature on Hess's structural model, [R] reconstructed here.  All
[R] items are fields of the dataclasses below and can be overridden.

References
----------
Hess & Siwakosit (2001), Table 2 and Eq. 10.  Hess, R. A., "Unified Theory for Aircraft
Handling Qualities and Adverse Aircraft-Pilot Coupling", JGCD 20(6), 1997 (structural
model form).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

__all__ = ["InnerLoop", "OuterLoops", "PilotParams", "HEAVE_YFS_READINGS", "nominal_pilot"]

#: The two readings of Table 2's heave force-feel entry "T_FS 10/(0)(10)" [R].
HEAVE_YFS_READINGS = {
    "first_order": "10/(10)",  # default: 10/(s+10)
    "literal": "10/(0)(10)",  # 10/(s(s+10)), as printed
}


@dataclass(frozen=True)
class InnerLoop:
    """One inner loop of the structural model (shorthand strings, SPEC 1).

    Attributes
    ----------
    Y_e : str
        [P] visual-error equalisation (Table 2).
    Y_NM : str
        [P] neuromuscular dynamics, 100/[0.707,10] for both axes.
    Y_FS : str
        [P]/[R] force-feel system (heave: see ``HEAVE_YFS_READINGS``).
    K_mdot : float
        [P] vestibular gain on the felt rate (heave 0.13; roll "K_m" 3.11 read as the gain
        on p [R]).
    K_PF : float or None
        [R] proprioceptive gain, Y_PF = K_PF.  ``None`` means "solve for the inner-loop
        crossover" (:func:`jaxfid.model.loop.solve_k_pf`); the solved value is never typed in.
    """

    Y_e: str
    Y_NM: str = "100/[0.707,10]"
    Y_FS: str = "1"
    K_mdot: float = 0.0
    K_PF: float | None = None


@dataclass(frozen=True)
class OuterLoops:
    """Outer-loop compensation (Table 2, SPEC 5).

    ``phi_c = Yp_y_gain / (s + Yp_y_pole) * (ydot_e_hat + Yp_y_zero * y_e_hat)`` [P] with
    the combination read from the transfer function 0.238(0.2)/(10) [R; the paper's text
    says y_e + 0.2 ydot_e, which contradicts it: ``lateral_text_reading=True`` uses the
    text].  ``hdot_c = Yp_h * h_e_hat`` [P].
    """

    Yp_y_gain: float = 0.238
    Yp_y_zero: float = 0.2
    Yp_y_pole: float = 10.0
    Yp_h: float = 1.0
    lateral_text_reading: bool = False


@dataclass(frozen=True)
class PilotParams:
    """The whole pilot model.

    Attributes
    ----------
    tau0 : float
        [P] 0.2 s, on the visual path only, outside the proprioceptive loop [L].
    roll, heave : InnerLoop
    outer : OuterLoops
    blend_visual, blend_accel : float
        [P] Eq. 10: phi_sensed = 0.75 phi_visual + 0.25 (1/g) yddot_felt.
    g : float
        32.2 ft/s^2.
    roll_cue_on : {'error', 'phi_visual'}
        [R] where the roll cue model sits: on phi_e = phi_c - phi_sensed (default) or on
        phi_visual alone (before the blend).
    inner_crossover : float
        [P] 2 rad/s, the inner-loop crossover K_PF is solved for.
    k_pf_range : tuple
        [R] bracket searched for K_PF.
    """

    tau0: float = 0.2
    roll: InnerLoop = field(default_factory=lambda: InnerLoop(Y_e="22.95(0.4)/(0)", Y_FS="625/[0.707,25]", K_mdot=3.11))
    heave: InnerLoop = field(default_factory=lambda: InnerLoop(Y_e="0.829", Y_FS=HEAVE_YFS_READINGS["first_order"], K_mdot=0.13))
    outer: OuterLoops = field(default_factory=OuterLoops)
    blend_visual: float = 0.75
    blend_accel: float = 0.25
    g: float = 32.2
    roll_cue_on: str = "error"
    inner_crossover: float = 2.0
    k_pf_range: tuple = (1e-4, 1e3)

    def __post_init__(self):
        if self.tau0 <= 0:
            raise ValueError(f"pilot: tau0 must be > 0 s, got {self.tau0}")
        if self.roll_cue_on not in ("error", "phi_visual"):
            raise ValueError(f"pilot: roll_cue_on must be 'error' or 'phi_visual', got {self.roll_cue_on!r}")


def nominal_pilot(heave_yfs: str = "first_order", **overrides) -> PilotParams:
    """Table 2 pilot with K_PF unsolved.  ``heave_yfs`` is 'first_order' or 'literal'."""
    if heave_yfs not in HEAVE_YFS_READINGS:
        raise ValueError(f"pilot: heave_yfs must be one of {tuple(HEAVE_YFS_READINGS)}, got {heave_yfs!r}")
    p = PilotParams(**overrides)
    return replace(p, heave=replace(p.heave, Y_FS=HEAVE_YFS_READINGS[heave_yfs]))
