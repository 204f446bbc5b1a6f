"""One configuration's summary: status, both stability verdicts, both metric versions
(SPEC 8), used by :func:`jaxfid.studies.engine.simulate`'s callers, Table 3 and every
study.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..config import BAND
from .metric import bootstrap_ci, ensemble_metric, per_record_metric
from .paper_metric import metric_paper_from_result
from .stability import combined_status, linear_verdict, simulated_verdict

__all__ = ["ConfigSummary", "SUMMARY_KEYS", "summarize"]


class ConfigSummary(NamedTuple):
    """A configuration's summary (the columns of ``table3.csv`` and ``results.csv``).

    ``metric*`` are None when the configuration is not stable (or has < 2 stable seeds);
    ``hqsf`` is its ensemble HQSF (2, n_omega) when stable, else None.
    """

    status: str
    unstable_fraction: float
    linear_stable: bool
    linear_spectral_radius: float
    linear_growth_per_s: float
    seeds: int
    noise_floor: float
    noise_floor_mean: float
    rms_error_y_ft: float | None
    rms_error_h_ft: float | None
    metric: float | None
    metric_roll: float | None
    metric_heave: float | None
    metric_mean: float | None
    metric_ci_low: float | None
    metric_ci_high: float | None
    # the paper's own estimator (issue 13, jaxfid.estimate.paper_metric): when the run has Welch spectra
    metric_paper: float | None = None
    metric_paper_p05: float | None = None
    metric_paper_p95: float | None = None
    metric_paper_ci_low: float | None = None
    metric_paper_ci_high: float | None = None
    metric_paper_seeds: int | None = None
    metric_paper_floor: float | None = None
    hqsf: np.ndarray | None = None

    def row(self) -> dict:
        """The summary's columns as a dict (without ``hqsf``)."""
        d = self._asdict()
        d.pop("hqsf")
        return d


#: Keys of one configuration's summary, in table order (the paper estimator's last).
SUMMARY_KEYS = tuple(f for f in ConfigSummary._fields if f != "hqsf")


def summarize(result, indices, nominal_index: int, nominal_B_index: int, band=BAND, *,
              linear=None, pairing: str = "paired") -> list[ConfigSummary]:
    """Status, stability and both metric versions of configurations of one job (SPEC 8).

    Parameters
    ----------
    result : any object with ``configs``, ``omega``, ``C``, ``U``, ``alive``, ``env``,
        ``rms_err`` (leading axes config, seed) and, unless ``linear`` is given,
        ``models`` (a :class:`jaxfid.studies.engine.RolloutResult` has them).
    indices : iterable of int
        The configurations to summarise (indices into ``result``).
    nominal_index, nominal_B_index : int
        The nominal ensemble (same seeds as the configurations: ``metric``) and the
        independent nominal ensemble (disjoint seeds: ``metric_mean`` and the noise floors).
    band : (float, float)
        Metric frequency range, rad/s.
    linear : sequence of dict, optional
        Precomputed :func:`linear_verdict` per entry of ``result`` (``None`` entries are
        computed from ``result.models``).
    pairing : {'paired', 'independent'}
        [R] which nominal record ``metric_paper`` compares seed k with (when ``result`` has
        Welch spectra: ``welch_cu``, ``welch_cc``, ``welch_omega``).
    """
    r = result
    om = r.omega
    welch = getattr(r, "welch_cu", None) is not None
    i0, iB = nominal_index, nominal_B_index
    pr_floor = per_record_metric(r.C[i0], r.U[i0], r.alive[i0], r.C[iB], r.U[iB], r.alive[iB], om, band)
    floor = ensemble_metric(r.C[i0], r.U[i0], r.alive[i0], r.C[iB], r.U[iB], r.alive[iB], om, band)["metric"]
    out = []
    for i in indices:
        cfg = r.configs[i]
        lin = linear[i] if linear is not None and linear[i] is not None else linear_verdict(r.models[i])
        sv = simulated_verdict(r.alive[i], r.env[i], cfg)
        ok = r.alive[i] & ~sv["diverged"]
        status = combined_status(lin["stable"], sv["unstable_fraction"])
        row = {
            "status": status, "unstable_fraction": sv["unstable_fraction"], "linear_stable": lin["stable"],
            "linear_spectral_radius": lin["spectral_radius"], "linear_growth_per_s": lin["growth_per_s"],
            "seeds": int(r.C[i].shape[0]), "noise_floor": floor, "noise_floor_mean": float(np.nanmean(pr_floor)),
            "rms_error_y_ft": float(np.mean(r.rms_err[i, ok, 0])) if ok.any() else None,
            "rms_error_h_ft": float(np.mean(r.rms_err[i, ok, 1])) if ok.any() else None,
            "metric": None, "metric_roll": None, "metric_heave": None, "metric_mean": None, "metric_ci_low": None,
            "metric_ci_high": None, "hqsf": None,
        }
        if status == "stable" and ok.sum() >= 2:
            em = ensemble_metric(r.C[i], r.U[i], ok, r.C[i0], r.U[i0], r.alive[i0], om, band)
            pr = per_record_metric(r.C[i], r.U[i], ok, r.C[iB], r.U[iB], r.alive[iB], om, band)
            lo, hi = bootstrap_ci(pr)
            row.update(metric=em["metric"], metric_roll=em["metric_roll"], metric_heave=em["metric_heave"],
                       metric_mean=float(np.nanmean(pr)), metric_ci_low=lo, metric_ci_high=hi, hqsf=em["hqsf"])
            if welch:
                row.update(metric_paper_from_result(r, i, i0, iB, pairing=pairing, alive=ok, band=band))
        out.append(ConfigSummary(**row))
    return out
