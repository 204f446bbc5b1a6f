"""The calibration figure: the model's remnant PSD before and after fitting dvar (and
w_f), against the reference, from :func:`jaxfid.studies.calibrate.calibration_psds`'
arrays (never simulating)."""

from __future__ import annotations

import pathlib

__all__ = ["plot_calibration"]


def plot_calibration(path, psds: dict, result: dict, *, plant: str) -> pathlib.Path:
    """Model PSD before and after the calibration against the reference (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    om, db0, db1 = psds["omega"], psds["psd_db_before"], psds["psd_db_after"]
    w0 = result.get("w_f0", result.get("w_f_fixed"))
    w1 = result.get("w_f", w0)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    k = (om > 0) & (om <= max(psds["reference_omega"][-1], 30.0))
    ax.semilogx(psds["reference_omega"], psds["reference_psd_db"], "k-", lw=2,
                label=f"reference: {pathlib.Path(result['reference_file']).name}")
    ax.semilogx(om[k], db0[k], color="tab:gray", lw=0.8, label=f"model before (dvar = {result['dvar0']:.3g})")
    lab = f"model after (dvar = {result['dvar']:.3g}" + (f", w_f = {w1:.3g}" if result.get("fit_filter") else "") + ")"
    ax.semilogx(om[k], db1[k], color="tab:red", lw=0.9, label=lab)
    ax.axvspan(*result["band"], color="tab:blue", alpha=0.07, label="calibration band")
    ax.set_xlabel("omega (rad/s)")
    ax.set_ylabel("PSD of n_eff / mean(e^2)  (dB, one-sided per rad/s)")
    ax.set_title(f"Calibration, plant {plant}: loss {result['loss_initial']:.3g} -> {result['loss']:.3g} dB^2 "
                 f"({result['seeds']['count']} seeds)")
    ax.set_xlim(om[1], om[k][-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
