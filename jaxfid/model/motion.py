"""Simulator motion systems (paper's Table 1; SPEC section 3).

Each motion system is a linear filter W(s) per axis between the vehicle's motion and what
the pilot feels.  ``perfect`` is W = 1 (flight), ``static`` is W = 0 (no motion at all).

[R] Which signal each filter acts on: ``vertical`` on hddot, ``lateral`` on yddot, ``roll``
on p (the row labels of Table 1), and the vestibular sensor itself is unity.
"""

from __future__ import annotations

import control
import numpy as np

from ..config import AXES, MOTION_KINDS
from .notation import parse

__all__ = ["MOTION_KINDS", "AXES", "AXIS_SIGNAL", "TABLE1", "motion_filter", "check_kind", "check_overrides"]

#: [R] vehicle signal each motion axis acts on.
AXIS_SIGNAL = {"vertical": "hddot", "lateral": "yddot", "roll": "p"}

#: Table 1 of the paper, in shorthand.
TABLE1 = {
    "large": {
        "vertical": "0.8(0)^2/[0.707,0.3]",
        "lateral": "0.5(0)^2/[0.707,0.5]",
        "roll": "0.4(0)^2/[0.707,0.5]",
    },
    "small": {
        "vertical": "0.13(0)^2/[0.707,0.9]",
        "lateral": "0.45(0)^2/[0.707,0.9]",
        "roll": "0.25(0)/(0.81)",
    },
    "perfect": {a: "1" for a in AXES},
    "static": {a: "0" for a in AXES},
}


def check_kind(kind: str) -> str:
    if kind not in MOTION_KINDS:
        raise ValueError(f"motion: unknown motion kind {kind!r}; expected one of {MOTION_KINDS}")
    return kind


def motion_filter(kind: str, axis: str, overrides: dict | None = None) -> control.TransferFunction:
    """W(s) of motion system ``kind`` on ``axis``.

    Parameters
    ----------
    kind : {'perfect', 'large', 'small', 'static'}
    axis : {'vertical', 'lateral', 'roll'}
    overrides : dict, optional
        ``{axis: shorthand}`` replacing Table 1 entries (used by parameter sweeps).
    """
    check_kind(kind)
    if axis not in AXES:
        raise ValueError(f"motion: unknown axis {axis!r}; expected one of {AXES}")
    over = axis in (overrides or {})
    text = overrides[axis] if over else TABLE1[kind][axis]
    where = f"motion_overrides.{axis}" if over else f"motion {kind!r} {axis}"
    try:  # the shorthand is read (and checked) here: config imports no model code
        tf = parse(text)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    nn = len(np.trim_zeros(np.atleast_1d(tf.num[0][0]), "f")) - 1
    nd = len(np.trim_zeros(np.atleast_1d(tf.den[0][0]), "f")) - 1
    if nn > nd:
        raise ValueError(f"{where}: {text!r} is not proper (numerator degree {nn} > denominator degree {nd}); "
                         f"a motion filter needs numerator degree <= denominator degree")
    return tf


def check_overrides(kind: str, overrides, where: str = "") -> None:
    """Read every motion-filter override of a configuration (syntax, properness) so that a
    bad one is refused before anything runs, naming ``where`` (a file) and
    ``motion_overrides.<axis>``."""
    for ax in dict(overrides):
        try:
            motion_filter(kind, ax, dict(overrides))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}" if where else str(exc)) from None
