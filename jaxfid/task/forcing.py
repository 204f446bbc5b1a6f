"""Direct forcing: externals given as signals (issue 17; ``docs/tasks.md``, ``[forcing]``
with ``kind = "direct"``).

* ``sum_of_sines``: ``sum_k A_k sin(2 pi n_k t / T + phi_k)``, the forcing functions of
  the manual-control literature (integer multiples n_k of the measurement time's base
  frequency, so that every sine fits the measurement window a whole number of times);
* ``csv``: samples, linearly interpolated, 0 outside their time range.

The tracked outputs follow the externals the task names (a target signal) or 0 (a pure
disturbance task).  The result is a :class:`jaxfid.task.inverse.Commands` like the inverse
dynamics', with no design and no shifts.
"""

from __future__ import annotations

import numpy as np

from .inverse import Commands

__all__ = ["signal_values", "direct_commands"]


def signal_values(spec: dict, t) -> np.ndarray:
    """One external's values at times ``t`` (s) from its parsed ``[forcing.signals]`` entry."""
    t = np.asarray(t, float)
    if spec["kind"] == "sum_of_sines":
        w = 2 * np.pi * np.asarray(spec["n"], float) / spec["period"]
        a, ph = np.asarray(spec["amplitude"], float), np.asarray(spec["phase"], float)
        return np.sin(t[:, None] * w[None, :] + ph[None, :]) @ a
    if spec["kind"] == "csv":
        return np.interp(t, np.asarray(spec["time"]), np.asarray(spec["value"]), left=0.0, right=0.0)
    raise ValueError(f"forcing: unknown signal kind {spec['kind']!r}")


def direct_commands(task, steps: int, dt: float, lead_in: float) -> Commands:
    """The externals of a direct-forcing task on ``steps`` samples from t = -lead_in."""
    f = task.forcing
    t = -lead_in + dt * np.arange(steps)
    ext = np.stack([signal_values(f["signals"][e], t) for e in f["externals"]], axis=1)
    des = [ext[:, f["externals"].index(d)] if isinstance(d, str) else np.zeros(steps) for d in
           (f["desired"][s] for s in f["tracked"])]
    desired = np.stack(des, axis=1)
    return Commands(t, ext, f["externals"], desired, f["tracked"], (0.0,) * len(f["tracked"]), None)
