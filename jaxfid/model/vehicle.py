"""BO-105 hover, lateral/vertical axes (SPEC section 2; paper's vehicle model).

States ``x = [w, v, p, phi, y, h]`` (ft/s, ft/s, rad/s, rad, ft, ft), controls
``u = [delta_C, delta_A]`` (in.).  The first four states and the A, B matrices are the
paper's; the kinematic integrators ``ydot = v`` and ``hdot = -w`` are added [R: w is
positive down, so a positive collective climbs].

Outputs are every signal the pilot loops use: ``h, hdot, hddot, y, ydot, yddot, phi, p``,
where ``hddot = -wdot`` and ``yddot = vdot`` are taken from the state equation, including
its direct control feedthrough.
"""

from __future__ import annotations

import control
import numpy as np

__all__ = ["A_PAPER", "B_PAPER", "STATES", "INPUTS", "OUTPUTS", "bo105"]

#: Paper's state matrix for [w, v, p, phi].
A_PAPER = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [0.0, -0.036, -1.76, 32.2],
        [0.0, -0.063, -9.91, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ]
)
#: Paper's control matrix, columns [delta_C, delta_A].
B_PAPER = np.array(
    [
        [-11.1, 0.0086],
        [-0.059, 0.807],
        [-0.13, 2.8],
        [0.0, 0.0],
    ]
)

STATES = ("w", "v", "p", "phi", "y", "h")
INPUTS = ("delta_C", "delta_A")
OUTPUTS = ("h", "hdot", "hddot", "y", "ydot", "yddot", "phi", "p")


def bo105(A: np.ndarray = A_PAPER, B: np.ndarray = B_PAPER, name: str = "vehicle") -> control.StateSpace:
    """The vehicle as a named :class:`control.StateSpace`.

    Parameters
    ----------
    A, B : array_like
        4x4 and 4x2 matrices of the paper's [w, v, p, phi] model (defaults: the paper's).
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    if A.shape != (4, 4) or B.shape != (4, 2):
        raise ValueError(f"vehicle: A must be 4x4 and B 4x2, got {A.shape} and {B.shape}")
    Af = np.zeros((6, 6))
    Bf = np.zeros((6, 2))
    Af[:4, :4] = A
    Bf[:4] = B
    Af[4, 1] = 1.0  # ydot = v
    Af[5, 0] = -1.0  # hdot = -w
    i = {s: k for k, s in enumerate(STATES)}
    C = np.zeros((8, 6))
    D = np.zeros((8, 2))
    C[0, i["h"]] = 1.0
    C[1, i["w"]] = -1.0
    C[2] = -Af[i["w"]]
    D[2] = -Bf[i["w"]]
    C[3, i["y"]] = 1.0
    C[4, i["v"]] = 1.0
    C[5] = Af[i["v"]]
    D[5] = Bf[i["v"]]
    C[6, i["phi"]] = 1.0
    C[7, i["p"]] = 1.0
    return control.ss(Af, Bf, C, D, states=list(STATES), inputs=list(INPUTS), outputs=list(OUTPUTS), name=name)
