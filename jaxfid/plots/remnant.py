"""Figures 4-7 of the paper (the visual cue model in the single-axis remnant study),
drawn from the files :func:`jaxfid.studies.remnant_figures.remnant_figure_data` writes;
headless (Agg), never simulating."""

from __future__ import annotations

import json
import pathlib

import numpy as np

__all__ = ["remnant_figures", "FIGURE_NAMES"]

FIGURE_NAMES = ("fig04_cue_time_history.png", "fig05_remnant_psd_1s.png", "fig06_remnant_psd_1s2.png",
                "fig07_remnant_psd_dvar.png")


def _psd_axes(ax, title):
    ax.set_xscale("log")
    ax.set_xlim(0.1, 100)
    ax.set_xlabel(r"$\omega$ (rad/s)")
    ax.set_ylabel(r"PSD of $n_{eff}$ / mean($e^2$)  (dB)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)


def remnant_figures(data_dir, out_dir) -> list[pathlib.Path]:
    """Write Figs. 4-7 as PNGs into ``out_dir`` from the data files in ``data_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = pathlib.Path(data_dir)
    if not (d / "remnant_figures.npz").is_file():
        raise ValueError(f"{d}: no remnant_figures.npz; run `jaxfid figures` (it computes it first)")
    a = np.load(d / "remnant_figures.npz")
    meta = json.loads((d / "remnant_figures.json").read_text())
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds, dv0 = meta["seeds"], meta["paper_dvar"]
    tag = f"{seeds} seeds" + (" (quick: short records, no calibration)" if meta["quick"] else "")
    paths = []

    def save(fig, name):
        fig.tight_layout()
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    t = a["fig4_t"]
    axs[0].plot(t, a["fig4_e"], "k-", lw=1.2, label="input: displayed error e")
    axs[0].step(t, a["fig4_e_hat"], "r-", lw=0.9, where="post", label=r"output $\hat e$")
    axs[0].set_ylabel("error (units of c)")
    axs[0].legend(fontsize=8, loc="upper right")
    axs[0].set_title(f"Fig. 4: visual model input and output, 1/s, dvar = {dv0:g}, "
                     f"ts = {meta['plants']['1/s']['ts']:g} s, seed 0", fontsize=10)
    axs[1].plot(t, a["fig4_n_eff"], color="tab:blue", lw=0.9)
    axs[1].set_ylabel(r"$n_{eff} = \hat e - e$")
    axs[1].set_xlabel("t (s)")
    for ax in axs:
        ax.grid(True, alpha=0.3)
    save(fig, FIGURE_NAMES[0])

    styles = {"levison1969_flat": ("k-", "tab:gray"), "first_order": ("k--", "tab:green")}
    for fig_i, (key, name) in ((1, ("1s", "1/s")), (2, ("1s2", "1/s^2"))):
        om, db = a[f"psd_{key}_omega"], a[f"psd_{key}_db"]
        sel = (om > 0) & (om <= 100)
        fig, ax = plt.subplots(figsize=(7, 4.6))
        ax.plot(om[sel], db[sel], color="tab:red", lw=0.9, label=f"model, dvar = {dv0:g} (paper)")
        for rname in meta["references"]:
            ls, col = styles.get(rname, ("k:", "tab:purple"))
            ax.plot(a[f"ref_{rname}_omega"], a[f"ref_{rname}_db"], ls, lw=1.8, label=f"reference {rname} (stand-in)")
            cal = meta["calibrated"].get(name, {}).get(rname)
            if cal is not None:
                ax.plot(om[sel], a[f"psd_{key}_cal_{rname}_db"][sel], color=col, lw=0.8,
                        label=f"model, dvar = {cal['dvar']:.3g} fitted to {rname} (loss {cal['loss']:.2g} dB$^2$)")
        ax.axvspan(0.3, 10, color="tab:blue", alpha=0.06, label="calibration band 0.3-10 rad/s")
        p = meta["plants"][name]
        _psd_axes(ax, f"Fig. {fig_i + 4}: effective remnant PSD, vehicle dynamics {name}\n"
                      f"K_e = {p['K_e']:.4g}, Y_PF = {p['Y_PF']}, ts = {p['ts']:g} s, {tag}")
        ax.set_ylim(-60, -5)
        ax.legend(fontsize=7, loc="lower left")
        save(fig, FIGURE_NAMES[fig_i])

    fig, ax = plt.subplots(figsize=(7, 4.6))
    cmap = plt.get_cmap("viridis")
    om = a["fig7_omega"]
    sel = (om > 0) & (om <= 100)
    sweep = meta["dvar_sweep"]
    for i, dv in enumerate(sweep):
        ax.plot(om[sel], a[f"fig7_db_{i}"][sel], color=cmap(i / max(1, len(sweep) - 1)), lw=0.9, label=f"dvar = {dv:g}")
    if "levison1969_flat" in meta["references"]:
        ax.plot(a["ref_levison1969_flat_omega"], a["ref_levison1969_flat_db"], "k-", lw=1.5,
                label="Levison et al. 1969 level (-20 dB)")
    _psd_axes(ax, f"Fig. 7: effective remnant PSD for several dvar, 1/s ({tag})")
    ax.set_ylim(-70, 5)
    ax.legend(fontsize=8, loc="lower left")
    save(fig, FIGURE_NAMES[3])
    return paths
