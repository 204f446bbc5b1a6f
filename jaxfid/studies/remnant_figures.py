"""The data of Figs. 4-7 (the visual cue model in the single-axis remnant study):
simulated and calibrated here, drawn by :mod:`jaxfid.plots.remnant` from the files.

* Fig. 4: visual model input (displayed error e) and output (e_hat) time histories, 1/s.
* Figs. 5-6: normalised effective-remnant PSD against the reference curves, 1/s and 1/s^2,
  at the paper's dvar = 1.0 and at the dvar fitted to each shipped reference
  (:func:`jaxfid.studies.calibrate.calibrate`, seeds disjoint from the figure's).
* Fig. 7: the PSD for several dvar values, 1/s.

Every curve and the time history are the kernel's (issue 17): the built-in tasks
``remnant_rate`` and ``remnant_accel`` run by :func:`jaxfid.studies.engine.simulate` with
records, the cue channel's cued error and output read from them
(:func:`jaxfid.studies.remnant.kernel_records`), the PSD by the same normalised Welch
estimator (:func:`jaxfid.studies.remnant.kernel_psd_db`).  The calibration (the fitted
dvar, :func:`jaxfid.studies.calibrate.calibrate`) runs the same task on the kernel too,
rebuilt at each (dvar, w_f) by the parametric build (:class:`jaxfid.studies.calibrate.RemnantProblem`,
issue 16); the calibrated curve is then the engine's at that dvar.

``quick=True`` (short records, few seeds, no calibration) is for headless CI.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from .remnant import (REMNANT_TASKS, SEED_OFFSET_CALIBRATION, RemnantTask, kernel_design, kernel_psd_db,
                      kernel_records, remnant_configs)
from .store import write_npz, write_text

__all__ = ["remnant_figure_data", "DVAR_SWEEP", "PAPER_DVAR", "PLANTS", "TASKS", "DATA_NPZ", "DATA_JSON"]

DVAR_SWEEP = (0.1, 0.3, 1.0, 3.0)  #: dvar values of Fig. 7
PAPER_DVAR = 1.0  #: [P] dvar of the paper's Figs. 4-6
PLANTS = {"1/s": "1/(0)", "1/s^2": "1/(0)^2"}
#: the built-in task of each plant (its vehicle is the plant)
TASKS = {"1/s": REMNANT_TASKS["gain"], "1/s^2": REMNANT_TASKS["lag"]}
DATA_NPZ, DATA_JSON = "remnant_figures.npz", "remnant_figures.json"


def _record_settings(quick: bool) -> dict:
    return dict(nperseg=4096, segments=3) if quick else {}


def remnant_figure_data(out_dir, *, seeds: int = 16, quick: bool = False) -> list[pathlib.Path]:
    """Simulate on the kernel (and, unless ``quick``, calibrate) what Figs. 4-7 draw; write
    ``remnant_figures.npz`` (arrays) and ``remnant_figures.json`` (settings, gains,
    calibrated dvar) into ``out_dir``; return their paths."""
    from .calibrate import SHIPPED, RemnantProblem, calibrate, resolve_reference

    if isinstance(seeds, bool) or int(seeds) < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    seeds = int(seeds)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kw = _record_settings(quick)
    rt = RemnantTask(**kw)  # the analysis settings (settle, Welch segment) of both plants
    seed_arr = np.arange(seeds)
    refs = {name: resolve_reference(name) for name in SHIPPED}
    a, meta = {}, {"seeds": seeds, "quick": bool(quick), "paper_dvar": PAPER_DVAR, "dvar_sweep": list(DVAR_SWEEP),
                   "references": list(refs), "plants": {}, "calibrated": {}, "path": "kernel"}
    for rname, ref in refs.items():
        a[f"ref_{rname}_omega"], a[f"ref_{rname}_db"] = ref.omega, ref.psd_db
    for key, name in (("1s", "1/s"), ("1s2", "1/s^2")):
        dvars = (PAPER_DVAR,) + (tuple(d for d in DVAR_SWEEP if d != PAPER_DVAR) if name == "1/s" else ())
        rec = kernel_records(remnant_configs(TASKS[name], dvars, **kw), seed_arr)
        om, db = kernel_psd_db(rec, settle=rt.settle, nperseg=rt.nperseg)
        a[f"psd_{key}_omega"], a[f"psd_{key}_db"] = om, db[0]
        if name == "1/s":
            t = rec.time
            k = (t >= 20.0) & (t <= 26.0)
            a["fig4_t"], a["fig4_e"] = t[k], rec.e[0, 0, k]
            a["fig4_e_hat"], a["fig4_n_eff"] = rec.e_hat[0, 0, k], rec.n_eff[0, 0, k]
            for i, dv in enumerate(DVAR_SWEEP):
                a["fig7_omega"], a[f"fig7_db_{i}"] = om, db[dvars.index(dv)]
        d = kernel_design(rec.configs[0])
        meta["plants"][name] = {"task": TASKS[name], "K_e": d["K_e"], "Y_PF": d["Y_PF"],
                                "ts": float(rec.configs[0].ts)}
        if not quick:  # the fit (jaxfid calibrate's, through the kernel), then the kernel's curve at it
            m = RemnantProblem(task=TASKS[name], **kw)
            meta["calibrated"][name] = {}
            fits = {}
            for rname, ref in refs.items():
                res = calibrate(m, ref, seeds=seeds, seed_start=SEED_OFFSET_CALIBRATION)
                fits[rname] = res
                meta["calibrated"][name][rname] = {"dvar": float(res["dvar"]), "loss": float(res["loss"])}
            recc = kernel_records(remnant_configs(TASKS[name], [fits[r]["dvar"] for r in refs], **kw), seed_arr)
            _, dbc = kernel_psd_db(recc, settle=rt.settle, nperseg=rt.nperseg)
            for i, rname in enumerate(refs):
                a[f"psd_{key}_cal_{rname}_db"] = dbc[i]
    return [write_npz(out / DATA_NPZ, a), write_text(out / DATA_JSON, json.dumps(meta, indent=1))]
