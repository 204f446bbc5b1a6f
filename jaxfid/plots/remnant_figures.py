"""Figures 4-7 of the paper: the visual cue model in the single-axis remnant study.

* Fig. 4: visual model input (displayed error e) and output (e_hat) time histories, 1/s.
* Fig. 5: normalised effective-remnant PSD against the reference curves, 1/s.
* Fig. 6: the same for 1/s^2.
* Fig. 7: the PSD for several dvar values, 1/s.

The paper's dvar = 1.0 is drawn in Figs. 5-6 together with the model at the dvar fitted
to each shipped reference (:func:`jaxfid.studies.calibrate.calibrate`, seeds disjoint from the
figure's); ``quick=True`` (short records, few seeds, no calibration) is for headless CI.
Everything runs with the Agg backend.
"""

from __future__ import annotations

import pathlib

import numpy as np

from ..studies.remnant import SEED_OFFSET_CALIBRATION, RemnantModel, RemnantTask

__all__ = ["make_figures", "FIGURE_NAMES", "DVAR_SWEEP"]

FIGURE_NAMES = ("fig04_cue_time_history.png", "fig05_remnant_psd_1s.png", "fig06_remnant_psd_1s2.png",
                "fig07_remnant_psd_dvar.png")
DVAR_SWEEP = (0.1, 0.3, 1.0, 3.0)  #: dvar values of Fig. 7
PAPER_DVAR = 1.0  #: [P] dvar of the paper's Figs. 4-6
PLANTS = {"1/s": "1/(0)", "1/s^2": "1/(0)^2"}


def _models(quick: bool) -> dict:
    kw = dict(nperseg=4096, segments=3) if quick else {}
    return {name: RemnantModel(RemnantTask(plant=p, **kw)) for name, p in PLANTS.items()}


def _psd_axes(ax, title):
    ax.set_xscale("log")
    ax.set_xlim(0.1, 100)
    ax.set_xlabel(r"$\omega$ (rad/s)")
    ax.set_ylabel(r"PSD of $n_{eff}$ / mean($e^2$)  (dB)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)


def make_figures(out_dir, *, seeds: int = 16, quick: bool = False) -> list[pathlib.Path]:
    """Write Figs. 4-7 as PNGs into ``out_dir``; return their paths.

    Parameters
    ----------
    out_dir : path
    seeds : int
        Seeds averaged per PSD (seeds 0..seeds-1; calibrations use 1_000_000 + i).
    quick : bool
        Short records (4096-step segments, 3 per seed) and no calibration.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..studies.calibrate import SHIPPED, calibrate, resolve_reference

    seeds = int(seeds)
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = _models(quick)
    seed_arr = np.arange(seeds)
    refs = {name: resolve_reference(name) for name in SHIPPED}
    paths = []

    # Fig. 4 -----------------------------------------------------------------------------
    m = models["1/s"]
    rec = m.simulate([0], dvar=PAPER_DVAR)
    t = rec.time
    k = (t >= 20.0) & (t <= 26.0)
    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axs[0].plot(t[k], np.asarray(rec.e)[0, k], "k-", lw=1.2, label="input: displayed error e")
    axs[0].step(t[k], np.asarray(rec.e_hat)[0, k], "r-", lw=0.9, where="post", label=r"output $\hat e$")
    axs[0].set_ylabel("error (units of c)")
    axs[0].legend(fontsize=8, loc="upper right")
    axs[0].set_title(f"Fig. 4: visual model input and output, 1/s, dvar = {PAPER_DVAR:g}, ts = {m.task.ts:g} s",
                     fontsize=10)
    axs[1].plot(t[k], np.asarray(rec.n_eff)[0, k], color="tab:blue", lw=0.9)
    axs[1].set_ylabel(r"$n_{eff} = \hat e - e$")
    axs[1].set_xlabel("t (s)")
    for a in axs:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    paths.append(out / FIGURE_NAMES[0])
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Figs. 5-6 --------------------------------------------------------------------------
    for fig_i, name in ((1, "1/s"), (2, "1/s^2")):
        m = models[name]
        om, db = m.psd_db(seed_arr, dvar=PAPER_DVAR)
        sel = (om > 0) & (om <= 100)
        fig, ax = plt.subplots(figsize=(7, 4.6))
        ax.plot(om[sel], db[sel], color="tab:red", lw=0.9, label=f"model, dvar = {PAPER_DVAR:g} (paper)")
        styles = {"levison1969_flat": ("k-", "tab:gray"), "first_order": ("k--", "tab:green")}
        for rname, ref in refs.items():
            ls, col = styles[rname]
            ax.plot(ref.omega, ref.psd_db, ls, lw=1.8, label=f"reference {rname} (stand-in)")
            if not quick:
                res = calibrate(m, ref, seeds=seeds, seed_start=SEED_OFFSET_CALIBRATION)
                _, dbc = m.psd_db(seed_arr, dvar=res["dvar"])
                ax.plot(om[sel], dbc[sel], color=col, lw=0.8,
                        label=f"model, dvar = {res['dvar']:.3g} fitted to {rname} (loss {res['loss']:.2g} dB$^2$)")
        ax.axvspan(0.3, 10, color="tab:blue", alpha=0.06, label="calibration band 0.3-10 rad/s")
        ypf = m.design["Y_PF"] if m.design["pf_form"] == "lag" else f"{m.design['K_1']:.4g}"
        _psd_axes(ax, f"Fig. {fig_i + 4}: effective remnant PSD, vehicle dynamics {name}\n"
                      f"K_e = {m.design['K_e']:.4g}, Y_PF = {ypf}, ts = {m.task.ts:g} s, {seeds} seeds")
        ax.set_ylim(-60, -5)
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        paths.append(out / FIGURE_NAMES[fig_i])
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    # Fig. 7 ------------------------------------------------------------------------------
    m = models["1/s"]
    fig, ax = plt.subplots(figsize=(7, 4.6))
    cmap = plt.get_cmap("viridis")
    for i, dv in enumerate(DVAR_SWEEP):
        om, db = m.psd_db(seed_arr, dvar=dv)
        sel = (om > 0) & (om <= 100)
        ax.plot(om[sel], db[sel], color=cmap(i / max(1, len(DVAR_SWEEP) - 1)), lw=0.9, label=f"dvar = {dv:g}")
    ax.plot(refs["levison1969_flat"].omega, refs["levison1969_flat"].psd_db, "k-", lw=1.5,
            label="Levison et al. 1969 level (-20 dB)")
    _psd_axes(ax, f"Fig. 7: effective remnant PSD for several dvar, 1/s ({seeds} seeds)")
    ax.set_ylim(-70, 5)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    paths.append(out / FIGURE_NAMES[3])
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
