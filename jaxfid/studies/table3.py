"""The Table 3 reproduction: jaxfid's main job (SPEC 8-9).

Runs the nominal configuration and configurations 1-13 on seeds ``0..N-1`` (common random
numbers), plus an independent nominal ensemble on seeds ``10**6 ..`` for the per-record
metric and the noise floors, all in one compiled, vmapped rollout; computes both metric
versions, both stability verdicts and the combined status; writes ``table3.csv``,
``table3.json`` (with the run's settings and versions) and ``table3_hqsf.npz``.
"""

from __future__ import annotations

import csv
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ..config import PAPER_METRIC, TABLE3, config_to_dict, table3_config
from ..estimate.metric import BAND, bootstrap_ci, ensemble_metric, per_record_metric
from ..estimate.stability import combined_status, linear_verdict, simulated_verdict

__all__ = ["COLUMNS", "SUMMARY_KEYS", "summarize_configs", "run_table3", "write_table3", "format_table3", "DEFAULT_SEEDS", "NOMINAL_B_OFFSET", "versions"]

DEFAULT_SEEDS = 128
NOMINAL_B_OFFSET = 10**6  #: seeds of the independent nominal ensemble start here
COLUMNS = ("config,motion,dvar_pos,dvar_rate,ts,del_m,del_v,status,metric,metric_roll,metric_heave,metric_mean,"
           "metric_ci_low,metric_ci_high,noise_floor,noise_floor_mean,unstable_fraction,linear_stable,seeds,"
           "paper_metric,paper_status").split(",")


def versions() -> dict:
    import control
    import jax
    import scipy

    from .. import __version__

    return {"jaxfid": __version__, "python": sys.version.split()[0], "jax": jax.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "control": control.__version__, "platform": platform.platform(),
            "jax_backend": jax.default_backend()}


#: Keys of one configuration's summary (:func:`summarize_configs`), in table order.
SUMMARY_KEYS = ("status", "unstable_fraction", "linear_stable", "linear_spectral_radius", "linear_growth_per_s",
                "seeds", "noise_floor", "noise_floor_mean", "rms_error_y_ft", "rms_error_h_ft", "metric",
                "metric_roll", "metric_heave", "metric_mean", "metric_ci_low", "metric_ci_high")


def summarize_configs(result, indices, nominal_index: int, nominal_B_index: int, band=BAND, *,
                      linear=None) -> list[tuple[dict, np.ndarray | None]]:
    """Status, stability and both metric versions of configurations of one rollout (SPEC 8).

    Parameters
    ----------
    result : RolloutResult or any object with ``configs``, ``omega``, ``C``, ``U``,
        ``alive``, ``env``, ``rms_err`` (leading axes config, seed) and, unless ``linear``
        is given, ``models``.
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

    Returns
    -------
    list of (summary, hqsf)
        ``summary`` has the keys ``SUMMARY_KEYS``; ``hqsf`` is the configuration's
        ensemble HQSF (2, n_omega) when it is stable, else None.  Unstable configurations
        have empty (None) metric cells.
    """
    r = result
    om = r.omega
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
        }
        h = None
        if status == "stable" and ok.sum() >= 2:
            em = ensemble_metric(r.C[i], r.U[i], ok, r.C[i0], r.U[i0], r.alive[i0], om, band)
            pr = per_record_metric(r.C[i], r.U[i], ok, r.C[iB], r.U[iB], r.alive[iB], om, band)
            lo, hi = bootstrap_ci(pr)
            row.update(metric=em["metric"], metric_roll=em["metric_roll"], metric_heave=em["metric_heave"],
                       metric_mean=float(np.nanmean(pr)), metric_ci_low=lo, metric_ci_high=hi)
            h = em["hqsf"]
        else:
            row.update(metric=None, metric_roll=None, metric_heave=None, metric_mean=None, metric_ci_low=None,
                       metric_ci_high=None)
        out.append(({k: row[k] for k in SUMMARY_KEYS}, h))
    return out


def run_table3(n_seeds: int = DEFAULT_SEEDS, *, dtype: str = "float64", band=BAND, chunk: int | None = None,
               cache_dir=None, progress=None, overrides: dict | None = None, seed0: int = 0) -> dict:
    """Simulate Table 3 and compute every column (see module docstring)."""
    from .engine import simulate

    if n_seeds < 2:
        raise ValueError(f"seeds must be >= 2 (bootstrap interval, ensemble estimate), got {n_seeds}")
    overrides = dict(overrides or {})
    names = list(TABLE3)
    cfgs = [table3_config(n, **overrides) for n in names]
    nomB = table3_config("nominal", **{**overrides, "name": "nominal_B"})
    seeds = np.arange(seed0, seed0 + n_seeds)
    seeds_B = seeds + NOMINAL_B_OFFSET
    t0 = time.perf_counter()
    r = simulate(cfgs + [nomB], [seeds] * len(cfgs) + [seeds_B], dtype=dtype, chunk=chunk, progress=progress)
    wall = time.perf_counter() - t0
    om = r.omega
    iB = len(cfgs)
    summ = summarize_configs(r, range(len(cfgs)), 0, iB, band)
    rows, hq = [], {}
    for n, cfg, (s, h) in zip(names, cfgs, summ):
        row = {"config": n, "motion": cfg.motion, "dvar_pos": cfg.dvar_pos, "dvar_rate": cfg.dvar_rate, "ts": cfg.ts,
               "del_m": cfg.del_m if cfg.motion != "static" else None, "del_v": cfg.del_v}
        for k in SUMMARY_KEYS:
            row[k] = s[k]
            if k == "seeds":
                row.update(paper_metric=PAPER_METRIC[n], paper_status="unstable" if PAPER_METRIC[n] is None else "stable")
        if h is not None:
            hq[n] = h
        rows.append(row)
    from ..estimate.hqsf import per_record_hqsf

    per_rec = {n: per_record_hqsf(r.C[i], r.U[i]) for i, n in enumerate(names)}
    return {
        "rows": rows, "omega": om, "hqsf_ensemble": hq, "per_record_hqsf": per_rec,
        "per_record_hqsf_nominal_B": per_record_hqsf(r.C[iB], r.U[iB]),
        "settings": {"seeds": int(n_seeds), "seed0": int(seed0), "nominal_B_seed0": int(seed0 + NOMINAL_B_OFFSET),
                     "dtype": dtype, "band_rad_s": list(band), "configs": {n: config_to_dict(c) for n, c in zip(names, cfgs)},
                     "omega_grid": [float(om[0]), float(om[-1]), float(om[1] - om[0])]},
        "timing": {"wall_s": wall, **r.timing},
        "versions": versions(),
    }


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if not np.isfinite(v):
            return ""
        return f"{v:.6g}"
    return str(v)


def write_table3(res: dict, out_dir) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p_csv = out / "table3.csv"
    with open(p_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for row in res["rows"]:
            w.writerow([_cell(row.get(c)) for c in COLUMNS])
    p_json = out / "table3.json"
    clean = lambda v: None if isinstance(v, float) and not np.isfinite(v) else v
    doc = {"rows": [{k: clean(v) for k, v in row.items()} for row in res["rows"]], "settings": res["settings"],
           "timing": res["timing"], "versions": res["versions"], "columns": COLUMNS}
    p_json.write_text(json.dumps(doc, indent=1, default=float))
    p_npz = out / "table3_hqsf.npz"
    arrays = {"omega": res["omega"], "per_record_nominal_B": res["per_record_hqsf_nominal_B"]}
    for n, h in res["hqsf_ensemble"].items():
        arrays[f"ensemble_{n}"] = h
    for n, h in res["per_record_hqsf"].items():
        arrays[f"per_record_{n}"] = h
    np.savez(p_npz, **arrays)
    return [p_csv, p_json, p_npz]


def format_table3(res: dict) -> str:
    f = lambda v, nd=3: "" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))
    lines = [f"{'cfg':8s} {'motion':7s} {'dvar':9s} {'del_m':>6s} {'del_v':>6s} {'status':9s} {'metric':>7s} "
             f"{'roll':>6s} {'heave':>6s} {'mean [95% CI]':>22s} {'unst.fr':>7s} {'lin':>5s} {'paper':>8s}"]
    for r in res["rows"]:
        dv = f"{r['dvar_pos']:g}" + (f"/{r['dvar_rate']:g}" if r["dvar_rate"] != r["dvar_pos"] else "")
        ci = "" if r["metric_mean"] is None else f"{r['metric_mean']:.3f} [{r['metric_ci_low']:.3f},{r['metric_ci_high']:.3f}]"
        paper = "Unstable" if r["paper_metric"] is None else f"{r['paper_metric']:.2f}"
        lines.append(
            f"{r['config']:8s} {r['motion']:7s} {dv:9s} {f(r['del_m']):>6s} {f(r['del_v']):>6s} {r['status']:9s} "
            f"{f(r['metric']):>7s} {f(r['metric_roll']):>6s} {f(r['metric_heave']):>6s} {ci:>22s} "
            f"{r['unstable_fraction']:7.2f} {'yes' if r['linear_stable'] else 'NO':>5s} {paper:>8s}")
    r0 = res["rows"][0]
    lines.append(f"noise floors (nominal vs an independent nominal ensemble): metric {r0['noise_floor']:.3f}, "
                 f"metric_mean {r0['noise_floor_mean']:.3f}; seeds per configuration: {r0['seeds']}")
    return "\n".join(lines)
