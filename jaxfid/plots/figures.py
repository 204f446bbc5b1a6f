"""Figures of the rotorcraft example (paper's Figs. 12-20), headless (Agg)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")

__all__ = ["nominal_records", "table3_figures", "make_all"]


def nominal_records(seed: int = 0):
    """Records of the nominal run (with and without cue noise) for Figs. 12-14."""
    from ..config import table3_config
    from ..studies.engine import simulate

    cfgs = [table3_config("nominal"), table3_config("nominal", noise=False, name="nominal_no_noise")]
    return simulate(cfgs, [seed], records=True)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def table3_figures(res: dict, rec, out_dir) -> list[Path]:
    """Figs. 12-20 from a :func:`jaxfid.table3.run_table3` result and nominal records."""
    from ..discrete import config_pilot
    from ..config import table3_config
    from ..estimate.hqsf import analytic_hqsf
    from ..model.loop import build_network

    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    t = rec.records["time"]
    cm = rec.commands

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)

    for sig, fname, ylabel, title in (("delta_A", "fig12_lateral_cyclic.png", "delta_A, in.", "Fig. 12 lateral cyclic, nominal"),
                                      ("delta_C", "fig13_collective.png", "delta_C, in.", "Fig. 13 collective, nominal")):
        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.plot(t, rec.records[sig][0, 0], lw=0.8, label="with visual cue model (seed 0)")
        ax.plot(t, rec.records[sig][1, 0], lw=1.2, ls="--", label="holds only, no cue noise")
        ax.set(xlabel="time, s", ylabel=ylabel, title=title, xlim=(t[0], 20))
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, fname)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(t, cm.y_des, "k", lw=2, alpha=0.4, label="y_des (Eq. 11)")
    ax.plot(t, rec.records["y"][0, 0], lw=1, label="y, with visual cue model")
    ax.plot(t, cm.y_c, lw=0.8, ls=":", label="y_c (inverse-dynamics command)")
    ax.set(xlabel="time, s", ylabel="y, ft", title="Fig. 14 lateral response, nominal", xlim=(t[0], 20))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "fig14_lateral_response.png")

    om = res["omega"]
    nom_cfg = table3_config("nominal")
    net = build_network(config_pilot(nom_cfg), "perfect")
    for k, (axis, fname) in enumerate((("roll", "fig15_hqsf_roll.png"), ("heave", "fig16_hqsf_heave.png"))):
        pr = res["per_record_hqsf"]["nominal"][:, k]
        fig, ax = plt.subplots(figsize=(6.5, 4))
        lo, hi = np.nanpercentile(pr, [10, 90], axis=0)
        ax.fill_between(om, lo, hi, color="C0", alpha=0.2, label="per-record 10-90% band")
        ax.plot(om, pr[0], color="C0", lw=0.8, label="with visual model, one record (seed 0)")
        ax.plot(om, res["hqsf_ensemble"]["nominal"][k], color="C1", lw=1.5, label="with visual model, ensemble H1")
        ax.plot(om, analytic_hqsf(net, axis, om), "k--", lw=1.5, label="without visual model (analytic)")
        ax.set(xlabel="omega, rad/s", ylabel="|U_M/C|", title=f"Fig. {15 + k} HQSF, {axis} axis (nominal)", xlim=(0, 10))
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, fname)
    # Fig. 17: normalizing area, roll; Fig. 18: delta area, heave, nominal vs config 1
    H0 = res["hqsf_ensemble"]["nominal"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(om, H0[0], "k")
    ax.fill_between(om, 0, H0[0], alpha=0.3)
    ax.set(xlabel="omega, rad/s", ylabel="HQSF", title="Fig. 17 normalizing area, roll HQSF (nominal, ensemble)", xlim=(0, 10))
    ax.grid(alpha=0.3)
    save(fig, "fig17_normalizing_area_roll.png")
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if "1" in res["hqsf_ensemble"]:
        H1 = res["hqsf_ensemble"]["1"]
        ax.plot(om, H0[1], "k", label="nominal")
        ax.plot(om, H1[1], "C3", label="configuration 1")
        ax.fill_between(om, H0[1], H1[1], color="C3", alpha=0.3, label="delta area")
    ax.set(xlabel="omega, rad/s", ylabel="HQSF", title="Fig. 18 delta area, heave HQSF (ensemble)", xlim=(0, 10))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "fig18_delta_area_heave.png")
    rows = {r["config"]: r for r in res["rows"]}
    for fname, names, title in (("fig19_metric_configs_1_6.png", [str(i) for i in range(1, 7)], "Fig. 19 configurations 1-6"),
                                ("fig20_metric_configs_7_12.png", [str(i) for i in range(7, 13)], "Fig. 20 configurations 7-12")):
        fig, ax = plt.subplots(figsize=(7, 4))
        x = np.arange(len(names) + 1)
        labels = ["nominal"] + names
        def val(n, k):
            v = rows[n][k]
            return np.nan if v is None else v
        m = [val(n, "metric") for n in labels]
        mm = [val(n, "metric_mean") for n in labels]
        lo = [val(n, "metric_mean") - val(n, "metric_ci_low") for n in labels]
        hi = [val(n, "metric_ci_high") - val(n, "metric_mean") for n in labels]
        pap = [np.nan if rows[n]["paper_metric"] is None else rows[n]["paper_metric"] for n in labels]
        ax.bar(x - 0.27, m, 0.27, label="metric (ensemble HQSF)")
        ax.bar(x, mm, 0.27, yerr=[lo, hi], capsize=3, label="metric_mean (per record) 95% CI")
        ax.bar(x + 0.27, pap, 0.27, label="paper", color="0.6")
        ax.axhline(rows["nominal"]["noise_floor"], color="C0", ls=":", lw=1, label="noise floor (metric)")
        ax.axhline(rows["nominal"]["noise_floor_mean"], color="C1", ls=":", lw=1, label="noise floor (metric_mean)")
        for xi, n in zip(x, labels):
            if rows[n]["status"] == "unstable":
                ax.text(xi, 0.02, "Unstable", rotation=90, ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, labels)
        ax.set(ylabel="fidelity metric", title=title)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.grid(alpha=0.3, axis="y")
        save(fig, fname)
    return paths


def make_all(out_dir, *, seeds: int = 32, remnant_seeds: int | None = None, quick: bool = False, progress=None) -> list[Path]:
    """Every figure of the project (``jaxfid figures``)."""
    from ..studies.table3 import run_table3

    res = run_table3(seeds, progress=progress)
    rec = nominal_records()
    paths = table3_figures(res, rec, out_dir)
    from .remnant_figures import make_figures as remnant_figures

    kw = {"quick": quick}
    if remnant_seeds is not None:
        kw["seeds"] = remnant_seeds
    paths += list(remnant_figures(out_dir, **kw))
    from ..studies.sweep import sweep_figures

    paths += list(sweep_figures(out_dir, quick=quick, progress=progress))
    return paths
