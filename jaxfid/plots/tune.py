"""Figures of a tuning run (``jaxfid tune``, issue 16 item 3), drawn from the files it wrote
(``tune.json``, ``tune_arrays.npz``), never simulating; headless (Agg)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["tune_figures"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    """Write ``fig`` to ``path`` (laid out, 110 dpi), close it, return the path."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def tune_figures(out_dir) -> list[Path]:
    """``tune_hqsf.png`` (each axis' ensemble HQSF before and after, with the nominal, on the
    fresh seeds), ``tune_time.png`` (time histories of one fresh seed: the tracked outputs and
    every limited excursion, before and after, with the limits), ``tune_progress.png`` (the
    metric per iteration) and, with a Pareto study, ``tune_pareto.png`` (the best metric for
    each limit value)."""
    plt = _plt()
    out = Path(out_dir)
    doc = json.loads((out / "tune.json").read_text())
    z = np.load(out / "tune_arrays.npz")
    paths = []
    fs = doc["fresh_seeds"]
    sd = doc["seeds"]
    n_opt, n_chk = sd["optimise"][1] - sd["optimise"][0] + 1, sd["check"][1] - sd["check"][0] + 1
    dur = doc["config"].get("duration")
    # every figure states its seeds and run length (issue 14 item 6)
    runs = f"{n_chk} fresh seeds {sd['check'][0]}-{sd['check'][1]}, optimised on {n_opt}, {dur:g} s runs"
    lab = {t: f"{t} ({doc['metric']} {fs[t]['metric']:.3f})" for t in ("start", "end")}
    axes = [str(a) for a in z["axes"]]
    fig, ax = plt.subplots(1, len(axes), figsize=(5 * len(axes), 4), squeeze=False)
    for k, a in enumerate(axes):
        h = ax[0, k]
        h.loglog(z["omega"], z["hqsf_nominal_end"][k], "k-", lw=1, label="nominal (flight)")
        h.loglog(z["omega"], z["hqsf_start"][k], "C0--", label=lab["start"])
        h.loglog(z["omega"], z["hqsf_end"][k], "C3-", label=lab["end"])
        h.set_xlabel("omega, rad/s")
        h.set_ylabel(f"HQSF |U_M/C|, {a}")
        h.grid(True, which="both", alpha=0.3)
        h.legend(fontsize=8)
    fig.suptitle(f"{doc['name']}: ensemble HQSF before and after tuning\n({runs})", fontsize=11)
    paths.append(_save(fig, out / "tune_hqsf.png"))

    limits = doc["limits"]
    tracked = [str(x) for x in z["tracked"]]
    n = len(tracked) + len(limits)
    fig, ax = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True, squeeze=False)
    t = z["time"]
    for k, x in enumerate(tracked):
        h = ax[k, 0]
        h.plot(t, z[f"desired:{x}"], "k:", lw=1, label="desired")
        h.plot(t, z[f"start:{x}"], "C0--", lw=1, label="start")
        h.plot(t, z[f"end:{x}"], "C3-", lw=1, label="end")
        h.set_ylabel(x)
        h.legend(fontsize=7, loc="upper right")
    for j, lm in enumerate(limits):
        h = ax[len(tracked) + j, 0]
        key = f"platform:{lm['name']}"
        for tag, sty in (("start", "C0--"), ("end", "C3-")):
            if f"{tag}:{key}" in z.files:
                h.plot(t, z[f"{tag}:{key}"], sty, lw=1, label=tag)
        if lm["stat"] == "max":
            h.axhline(lm["limit"], color="k", lw=0.8)
            h.axhline(-lm["limit"], color="k", lw=0.8, label=f"limit {lm['limit']:g}")
        h.set_ylabel(f"{lm['name']}\n{lm['unit']}")
        h.legend(fontsize=7, loc="upper right")
    ax[-1, 0].set_xlabel("t, s")
    fig.suptitle(f"{doc['name']}: one fresh seed before and after tuning ({dur:g} s run)")
    paths.append(_save(fig, out / "tune_time.png"))

    its = doc["iterates"]
    fig, h = plt.subplots(figsize=(6, 3.5))
    h.plot([i["iteration"] for i in its], [i["value"] for i in its], "o-")
    h.set_xlabel("iteration")
    h.set_ylabel(f"{doc['metric']} (optimisation seeds)")
    h.set_title(f"{doc['name']}: the descent ({n_opt} seeds, {dur:g} s runs)", fontsize=10)
    h.grid(True, alpha=0.3)
    paths.append(_save(fig, out / "tune_progress.png"))

    if doc.get("pareto"):
        par = doc["pareto"]
        v = [p["limit"] for p in par]
        m = [p["metric"] for p in par]
        fl = [p["noise_floor"] or 0.0 for p in par]
        fig, h = plt.subplots(figsize=(6, 4))
        h.errorbar(v, m, yerr=fl, fmt="o-", capsize=3, label="best metric (fresh seeds), bar: noise floor")
        h.axhline(fs["start"]["metric"], color="C0", ls="--", label=f"start {fs['start']['metric']:.3f}")
        pl = doc["pareto_limit"]
        h.set_xlabel(f"limit: {pl['stat']} |{pl['name']}|, {pl['unit']}")
        h.set_ylabel(doc["metric"])
        h.grid(True, alpha=0.3)
        h.legend(fontsize=8)
        fig.suptitle(f"{doc['name']}: Pareto front, fidelity against platform limit\n({runs})", fontsize=10)
        paths.append(_save(fig, out / "tune_pareto.png"))
    return paths
