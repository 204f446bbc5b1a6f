"""Platform excursions of a configuration, from the per-seed reductions of the scan
(issue 16 item 2; :mod:`jaxfid.task.platform` says what each excursion is).

Per seed the rollout keeps, over the run's steps, the maximum of |excursion| and its sum of
squares (RMS = sqrt(sum / steps)).  A configuration's column over its seeds:

* ``platform_<channel>_<quantity>_max``: the largest per-seed maximum (the worst seed: what
  a platform limit must hold for);
* ``platform_<channel>_<quantity>_rms``: the RMS over every seed and step,
  sqrt(mean over seeds of the per-seed mean square).

Seeds that diverged are left out (as from every summary); an excursion that is not an
output of the configuration's filter (perfect motion's velocity and displacement) or a
configuration with no seed left is None (an empty cell), never a number.
"""

from __future__ import annotations

import numpy as np

__all__ = ["platform_columns", "platform_row", "platform_json", "STATS"]

STATS = ("max", "rms")


def platform_columns(quantities) -> tuple:
    """Column names ``platform_<channel>_<quantity>_<max|rms>`` of the excursions."""
    return tuple(f"platform_{q.channel}_{q.quantity}_{s}" for q in quantities for s in STATS)


def platform_row(quantities, available, rms, mx, ok) -> dict:
    """``{column: value or None}`` of one configuration: ``available`` (n_q,) bool,
    ``rms``/``mx`` (B, n_q) per seed, ``ok`` (B,) the seeds kept."""
    ok = np.asarray(ok, bool)
    out = {}
    for i, q in enumerate(quantities):
        good = bool(available[i]) and ok.any()
        r = np.asarray(rms)[ok, i] if good else None
        out[f"platform_{q.channel}_{q.quantity}_max"] = float(np.max(np.asarray(mx)[ok, i])) if good else None
        out[f"platform_{q.channel}_{q.quantity}_rms"] = float(np.sqrt(np.mean(r * r))) if good else None
    return out


def platform_json(quantities, available, rms, mx, ok) -> dict:
    """The excursions of one configuration for a JSON file: per ``<channel>.<quantity>``
    its unit, max and RMS (None where not available, with the reason)."""
    row = platform_row(quantities, available, rms, mx, ok)
    out = {}
    for i, q in enumerate(quantities):
        d = {"unit": q.unit, "max": row[f"platform_{q.channel}_{q.quantity}_max"],
             "rms": row[f"platform_{q.channel}_{q.quantity}_rms"]}
        if not available[i]:
            d["not_available"] = q.reason
        out[q.name] = d
    return out
