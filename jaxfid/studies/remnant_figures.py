"""The data of Figs. 4-7 (the visual cue model in the single-axis remnant study):
simulated and calibrated here, drawn by :mod:`jaxfid.plots.remnant` from the files.

* Fig. 4: visual model input (displayed error e) and output (e_hat) time histories, 1/s.
* Figs. 5-6: normalised effective-remnant PSD against the reference curves, 1/s and 1/s^2,
  at the paper's dvar = 1.0 and at the dvar fitted to each shipped reference
  (:func:`jaxfid.studies.calibrate.calibrate`, seeds disjoint from the figure's).
* Fig. 7: the PSD for several dvar values, 1/s.

``quick=True`` (short records, few seeds, no calibration) is for headless CI.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from .remnant import SEED_OFFSET_CALIBRATION, RemnantModel, RemnantTask
from .store import write_npz, write_text

__all__ = ["remnant_figure_data", "DVAR_SWEEP", "PAPER_DVAR", "PLANTS", "DATA_NPZ", "DATA_JSON"]

DVAR_SWEEP = (0.1, 0.3, 1.0, 3.0)  #: dvar values of Fig. 7
PAPER_DVAR = 1.0  #: [P] dvar of the paper's Figs. 4-6
PLANTS = {"1/s": "1/(0)", "1/s^2": "1/(0)^2"}
DATA_NPZ, DATA_JSON = "remnant_figures.npz", "remnant_figures.json"


def _models(quick: bool) -> dict:
    kw = dict(nperseg=4096, segments=3) if quick else {}
    return {name: RemnantModel(RemnantTask(plant=p, **kw)) for name, p in PLANTS.items()}


def remnant_figure_data(out_dir, *, seeds: int = 16, quick: bool = False) -> list[pathlib.Path]:
    """Simulate (and, unless ``quick``, calibrate) what Figs. 4-7 draw; write
    ``remnant_figures.npz`` (arrays) and ``remnant_figures.json`` (settings, gains,
    calibrated dvar) into ``out_dir``; return their paths."""
    from .calibrate import SHIPPED, calibrate, resolve_reference

    if isinstance(seeds, bool) or int(seeds) < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    seeds = int(seeds)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = _models(quick)
    seed_arr = np.arange(seeds)
    refs = {name: resolve_reference(name) for name in SHIPPED}
    a, meta = {}, {"seeds": seeds, "quick": bool(quick), "paper_dvar": PAPER_DVAR, "dvar_sweep": list(DVAR_SWEEP),
                   "references": list(refs), "plants": {}, "calibrated": {}}
    m = models["1/s"]
    rec = m.simulate([0], dvar=PAPER_DVAR)
    t = rec.time
    k = (t >= 20.0) & (t <= 26.0)
    a["fig4_t"], a["fig4_e"] = t[k], np.asarray(rec.e)[0, k]
    a["fig4_e_hat"], a["fig4_n_eff"] = np.asarray(rec.e_hat)[0, k], np.asarray(rec.n_eff)[0, k]
    for rname, ref in refs.items():
        a[f"ref_{rname}_omega"], a[f"ref_{rname}_db"] = ref.omega, ref.psd_db
    for key, name in (("1s", "1/s"), ("1s2", "1/s^2")):
        m = models[name]
        om, db = m.psd_db(seed_arr, dvar=PAPER_DVAR)
        a[f"psd_{key}_omega"], a[f"psd_{key}_db"] = om, db
        ypf = m.design["Y_PF"] if m.design["pf_form"] == "lag" else f"{m.design['K_1']:.4g}"
        meta["plants"][name] = {"K_e": float(m.design["K_e"]), "Y_PF": str(ypf), "ts": float(m.task.ts)}
        if not quick:
            meta["calibrated"][name] = {}
            for rname, ref in refs.items():
                res = calibrate(m, ref, seeds=seeds, seed_start=SEED_OFFSET_CALIBRATION)
                _, dbc = m.psd_db(seed_arr, dvar=res["dvar"])
                a[f"psd_{key}_cal_{rname}_db"] = dbc
                meta["calibrated"][name][rname] = {"dvar": float(res["dvar"]), "loss": float(res["loss"])}
    m = models["1/s"]
    for i, dv in enumerate(DVAR_SWEEP):
        om, db = m.psd_db(seed_arr, dvar=dv)
        a["fig7_omega"], a[f"fig7_db_{i}"] = om, db
    return [write_npz(out / DATA_NPZ, a), write_text(out / DATA_JSON, json.dumps(meta, indent=1))]
