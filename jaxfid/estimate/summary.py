"""One configuration's summary: status, both stability verdicts, both metric versions
(SPEC 8), used by :func:`jaxfid.studies.engine.simulate`'s callers, Table 3 and every
study.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..config import BAND
from .metric import bootstrap_ci, ensemble_metric, per_record_metric
from .paper_metric import PAPER_KEYS, command_shares, metric_paper_from_result, metric_paper_validity, paper_floor_from_result
from .stability import combined_status, linear_verdict, simulated_verdict

__all__ = ["ConfigSummary", "SUMMARY_KEYS", "summary_keys", "summarize", "rms_column"]


class ConfigSummary(NamedTuple):
    """A configuration's summary (the columns of ``table3.csv`` and ``results.csv``).

    ``metric*`` are None when the configuration is not stable (or has < 2 stable seeds);
    ``hqsf`` is its ensemble HQSF (n_axes, n_omega) when stable, else None.  The task's
    axes and tracked outputs name the per-axis and tracking columns: ``metric_by_axis``
    ``((axis, value), ...)`` gives ``metric_<axis>`` (the paper: ``metric_roll``,
    ``metric_heave``), ``rms_error`` ``((column, value), ...)`` the columns
    ``rms_error_<signal>_<unit>`` (``rms_error_y_ft``); both read as attributes too.
    """

    status: str
    unstable_fraction: float
    linear_stable: bool
    linear_spectral_radius: float
    linear_growth_per_s: float
    seeds: int
    noise_floor: float
    noise_floor_mean: float
    rms_error: tuple
    metric: float | None
    metric_by_axis: tuple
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
    # issue 23 item 2: the smallest share of a command's in-band energy metric_paper's segments
    # capture (jaxfid.estimate.paper_metric.metric_paper_validity) and, when below
    # MIN_COMMAND_SHARE and not forced, why metric_paper is withheld (its columns then None)
    metric_paper_share: float | None = None
    metric_paper_withheld: str | None = None
    # issue 23 item 6: Eq. 9 on the analytic HQSFs (cue holds as delays), None when not stable
    metric_analytic: float | None = None
    hqsf: np.ndarray | None = None

    def __getattr__(self, name):
        for k, v in tuple.__getitem__(self, ConfigSummary._fields.index("metric_by_axis")):
            if name == f"metric_{k}":
                return v
        for k, v in tuple.__getitem__(self, ConfigSummary._fields.index("rms_error")):
            if name == k:
                return v
        raise AttributeError(name)

    def row(self) -> dict:
        """The summary's columns as a dict (without ``hqsf``), the per-axis and tracking
        columns expanded in place."""
        d = {}
        for k, v in self._asdict().items():
            if k == "hqsf":
                continue
            if k == "metric_by_axis":
                d.update((f"metric_{a}", x) for a, x in v)
            elif k == "rms_error":
                d.update(v)
            else:
                d[k] = v
        return d


def summary_keys(axes=("roll", "heave"), tracked=(("y", "ft"), ("h", "ft"))) -> tuple:
    """Keys of one configuration's summary row, in table order (the paper estimator's
    last), for a task's metric axes and ``(tracked output, unit)`` pairs."""
    out = []
    for f in ConfigSummary._fields:
        if f == "hqsf":
            continue
        if f == "metric_by_axis":
            out += [f"metric_{a}" for a in axes]
        elif f == "rms_error":
            out += [rms_column(s, u) for s, u in tracked]
        else:
            out.append(f)
    return tuple(out)


def rms_column(signal: str, unit: str | None) -> str:
    """``rms_error_<signal>_<unit>`` (the unit made a name: ``ft/s`` -> ``ft_per_s``)."""
    u = (unit or "").replace("/", "_per_").replace("^", "").replace(" ", "")
    return f"rms_error_{signal}_{u}" if u else f"rms_error_{signal}"


#: Keys of the paper's task's summary row, in table order.
SUMMARY_KEYS = summary_keys()


def _welch_options(r):
    """The run's :class:`jaxfid.config.WelchOptions` (a result without them: Hann segments
    of the length its first bin implies)."""
    from ..config import WelchOptions

    w = getattr(r, "welch", None)
    return w if w is not None else WelchOptions(segment=round(2 * np.pi / float(r.welch_omega[0]), 9))


def _analytic(cfg, nominal, omega, band):
    from .hqsf import analytic_metric

    return analytic_metric(cfg, nominal, omega=omega, band=band)["metric_analytic"]


def summarize(result, indices, nominal_index: int, nominal_B_index: int, band=BAND, *,
              linear=None, pairing: str = "paired", force_metric_paper: bool = False) -> list[ConfigSummary]:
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
    force_metric_paper : bool
        report ``metric_paper`` even where its validity rule fails
        (:func:`jaxfid.estimate.paper_metric.metric_paper_validity`: ``metric_paper_share``
        below ``MIN_COMMAND_SHARE``); by default it is withheld there (None, the reason in
        ``metric_paper_withheld``).

    ``metric_analytic`` (Eq. 9 on the analytic HQSFs of the configuration and the nominal,
    :func:`jaxfid.estimate.hqsf.analytic_metric`) is given for stable configurations.
    """
    r = result
    om = r.omega
    welch = getattr(r, "welch_cu", None) is not None
    i0, iB = nominal_index, nominal_B_index
    task = r.configs[i0].task_model(base=True)
    axes = tuple(a.name for a in task.metric_axes)
    avg = None if task.metric_average == axes else tuple(axes.index(a) for a in task.metric_average)
    tracked = [(k, rms_column(s, task.units.get(s))) for k, s in enumerate(task.tracked)]
    kw = dict(axes=axes, average=avg)
    pr_floor = per_record_metric(r.C[i0], r.U[i0], r.alive[i0], r.C[iB], r.U[iB], r.alive[iB], om, band, average=avg)
    floor = ensemble_metric(r.C[i0], r.U[i0], r.alive[i0], r.C[iB], r.U[iB], r.alive[iB], om, band, **kw)["metric"]
    paper_nominal = {}  # the nominal's metric_paper floor and command shares: once, not once per configuration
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
            "rms_error": tuple((col, float(np.mean(r.rms_err[i, ok, k])) if ok.any() else None) for k, col in tracked),
            "metric": None, "metric_by_axis": tuple((a, None) for a in axes), "metric_mean": None,
            "metric_ci_low": None, "metric_ci_high": None, "hqsf": None,
        }
        if status == "stable" and ok.sum() >= 2:
            em = ensemble_metric(r.C[i], r.U[i], ok, r.C[i0], r.U[i0], r.alive[i0], om, band, **kw)
            pr = per_record_metric(r.C[i], r.U[i], ok, r.C[iB], r.U[iB], r.alive[iB], om, band, average=avg)
            lo, hi = bootstrap_ci(pr)
            row.update(metric=em["metric"], metric_by_axis=tuple((a, em[f"metric_{a}"]) for a in axes),
                       metric_mean=float(np.nanmean(pr)), metric_ci_low=lo, metric_ci_high=hi, hqsf=em["hqsf"])
            row.update(metric_analytic=_analytic(cfg, r.configs[i0], om, band))
            if welch:
                if not paper_nominal:
                    paper_nominal.update(floor=paper_floor_from_result(r, i0, iB, band=band, omega=om),
                                         shares=command_shares(r.configs[i0], _welch_options(r), band=band, omega=om))
                row.update(metric_paper_from_result(r, i, i0, iB, pairing=pairing, alive=ok, band=band, omega=om,
                                                    floor=paper_nominal["floor"]))
                v = metric_paper_validity(cfg, _welch_options(r), nominal=r.configs[i0], band=band, omega=om,
                                          nominal_shares=paper_nominal["shares"])
                row["metric_paper_share"] = v["share"]
                if not v["valid"]:
                    if force_metric_paper:
                        row["metric_paper_withheld"] = None
                    else:
                        row.update(dict.fromkeys(PAPER_KEYS), metric_paper_withheld=v["reason"])
        out.append(ConfigSummary(**row))
    return out
