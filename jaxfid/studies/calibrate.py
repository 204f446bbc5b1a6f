"""Calibration of the visual cue model against remnant spectra (SPEC 10; paper Figs. 5-6).

Fits log(dvar) -- and with ``fit_filter`` log(w_f), the break frequency of the cue noise
filter -- with optax (L-BFGS by default, Adam as an option) through the differentiable scan of :mod:`jaxfid.studies.remnant`, so
that the model's normalised effective-remnant PSD (dB) matches a reference curve:

    loss(theta) = mean_i (model_db(omega_i) - ref_db(omega_i))^2,  omega_i in band

over the reference's own frequencies in the band (default 0.3-10 rad/s), the model PSD
interpolated linearly in log omega.  Common random numbers: the same noise keys every
iteration; calibration seeds start at 1_000_000 [R], disjoint from the reference seeds
0, 1, ... that ``jaxfid remnant`` uses by default (checked when a reference states its
seeds).  The loss and its gradient (and, for L-BFGS, the line search around them) are
one jitted function, compiled once per shape.

Reference spectra are CSV files ``omega_rad_s,psd_db`` with '#' header lines stating
provenance, sidedness, units and normalisation (:func:`read_reference`).  Shipped:
``levison1969_flat`` and ``first_order``, both parametric stand-ins for the measured data
of Jex, Allen & Magdaleno (1971), which is not available digitised.

References
----------
Hess & Siwakosit (2001), Figs. 5-7.  Levison, Baron & Kleinman, "A Model for Human
Controller Remnant", IEEE Trans. Man-Machine Systems MMS-10(4), 1969.  Jex, Allen &
Magdaleno, AMRL-TR-71-63, 1971.
"""

from __future__ import annotations

import functools
import math
import pathlib
from typing import NamedTuple

import numpy as np

from .remnant import SEED_OFFSET_CALIBRATION, RemnantModel, _psd_db_fn, check_positive

__all__ = [
    "Reference", "SHIPPED", "DATA_DIR", "read_reference", "write_reference", "resolve_reference",
    "parametric_reference", "calibrate", "make_loss", "loss_and_grad_fn", "loss_args", "check_band",
    "calibration_psds", "lbfgs_step_fn", "OPTIMIZERS", "SEED_OFFSET_CALIBRATION", "check_positive", "seed_range",
    "DEFAULT_BAND", "FIRST_ORDER_K2", "FIRST_ORDER_T", "LEVISON_RHO",
]

DATA_DIR = pathlib.Path(__file__).resolve().parents[1] / "data"
SHIPPED = {
    "levison1969_flat": DATA_DIR / "remnant_levison1969_flat.csv",
    "first_order": DATA_DIR / "remnant_first_order.csv",
}
DEFAULT_BAND = (0.3, 10.0)  #: [R] rad/s
LEVISON_RHO = 0.01  #: [L] Levison, Baron & Kleinman 1969 noise ratio -> flat level rho (-20 dB)
FIRST_ORDER_K2 = 0.02  #: [R] K^2 of the first-order stand-in (-17.0 dB at low frequency)
FIRST_ORDER_T = 0.2  #: [R] s, T of the first-order stand-in (break at 5 rad/s)
REFERENCE_GRID = np.logspace(-1, 2, 61)  #: [R] 0.1-100 rad/s, 20 points per decade
CONVENTION = {"sidedness": "one-sided", "units": "per rad/s",
              "normalisation": "mean-square displayed error"}


class Reference(NamedTuple):
    """A reference remnant spectrum in SPEC 10's convention (one-sided, per rad/s, dB)."""

    omega: np.ndarray
    psd_db: np.ndarray
    source: str
    header: tuple
    seeds: tuple | None  # (start, count) when the file states the seeds that made it


# -- reference files ------------------------------------------------------------------------
def _header_fields(lines) -> dict:
    out = {}
    for ln in lines:
        body = ln.lstrip("#").strip()
        if ":" in body:
            k, v = body.split(":", 1)
            out[k.strip().lower()] = v.strip()
    return out


def read_reference(path) -> Reference:
    """Read a reference CSV: '#' comment lines, then ``omega_rad_s,psd_db`` (any order).

    Header lines ``# sidedness: one-sided|two-sided``, ``# units: per rad/s|per Hz`` and
    ``# normalisation: mean-square displayed error`` are honoured (defaults: SPEC 10's
    convention); a two-sided curve is converted by +3.01 dB, a per-Hz one by
    -10 log10(2 pi).  A line ``# jaxfid-seeds: start=S count=N`` records the seeds that
    produced a model-made reference.
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"reference {path}: cannot be read ({exc.strerror})") from None
    lines = text.splitlines()
    header = tuple(ln for ln in lines if ln.lstrip().startswith("#"))
    body = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise ValueError(f"reference {path}: no column header line 'omega_rad_s,psd_db'")
    cols = [c.strip() for c in body[0].split(",")]
    missing = [c for c in ("omega_rad_s", "psd_db") if c not in cols]
    if missing:
        raise ValueError(f"reference {path}: missing column(s) {missing}; expected a header line "
                         f"'omega_rad_s,psd_db', got {body[0]!r}")
    iw, ip = cols.index("omega_rad_s"), cols.index("psd_db")
    rows = []
    for n, ln in enumerate(body[1:], start=2):
        parts = [p.strip() for p in ln.split(",")]
        try:
            rows.append((float(parts[iw]), float(parts[ip])))
        except (IndexError, ValueError):
            raise ValueError(f"reference {path}: data row {n - 1} {ln!r} is not two numbers "
                             "omega_rad_s,psd_db") from None
    if len(rows) < 2:
        raise ValueError(f"reference {path}: needs at least 2 data rows, got {len(rows)}")
    w, p = np.array(rows).T
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(p)) or np.any(w <= 0):
        raise ValueError(f"reference {path}: omega_rad_s must be finite and > 0 and psd_db finite")
    if np.any(np.diff(w) <= 0):
        i = int(np.nonzero(np.diff(w) <= 0)[0][0])
        raise ValueError(f"reference {path}: omega_rad_s must be strictly increasing; row {i + 2} "
                         f"({w[i + 1]}) does not exceed row {i + 1} ({w[i]})")
    meta = _header_fields(header)
    side = meta.get("sidedness", "one-sided").lower()
    if side not in ("one-sided", "two-sided"):
        raise ValueError(f"reference {path}: sidedness must be 'one-sided' or 'two-sided', got {side!r}")
    if side == "two-sided":
        p = p + 10 * np.log10(2.0)
    units = meta.get("units", "per rad/s").lower().replace(" ", "")
    if units not in ("perrad/s", "perhz"):
        raise ValueError(f"reference {path}: units must be 'per rad/s' or 'per Hz', got {meta['units']!r}")
    if units == "perhz":
        p = p - 10 * np.log10(2 * np.pi)
    norm = meta.get("normalisation", meta.get("normalization", CONVENTION["normalisation"])).lower()
    if "mean-square displayed error" not in norm:
        raise ValueError(f"reference {path}: only PSDs normalised by the mean-square displayed error "
                         f"are supported, header says {norm!r}")
    seeds = None
    if "jaxfid-seeds" in meta:
        kv = dict(x.split("=", 1) for x in meta["jaxfid-seeds"].split() if "=" in x)
        try:
            seeds = (int(kv["start"]), int(kv["count"]))
        except (KeyError, ValueError):
            raise ValueError(f"reference {path}: malformed 'jaxfid-seeds' line {meta['jaxfid-seeds']!r}") from None
    return Reference(w, p, str(path), header, seeds)


def write_reference(path, omega, psd_db, provenance, *, seeds: tuple | None = None, extra=()) -> pathlib.Path:
    """Write a reference CSV in SPEC 10's convention with a provenance header."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {ln}" for ln in ([provenance] if isinstance(provenance, str) else provenance)]
    lines += [f"# sidedness: {CONVENTION['sidedness']}", f"# units: {CONVENTION['units']}",
              f"# normalisation: {CONVENTION['normalisation']} (PSD of n_eff / mean(e^2))",
              "# scale: psd_db = 10 log10(normalised PSD)"]
    lines += [f"# {x}" for x in extra]
    if seeds is not None:
        lines.append(f"# jaxfid-seeds: start={int(seeds[0])} count={int(seeds[1])}")
    lines.append("omega_rad_s,psd_db")
    lines += [f"{w:.10g},{p:.6f}" for w, p in zip(np.asarray(omega), np.asarray(psd_db))]
    path.write_text("\n".join(lines) + "\n")
    return path


def parametric_reference(name: str) -> tuple[np.ndarray, np.ndarray, list]:
    """(omega, psd_db, provenance lines) of a shipped parametric stand-in, from its formula."""
    w = REFERENCE_GRID
    if name == "levison1969_flat":
        return w, np.full(w.shape, 10 * np.log10(LEVISON_RHO)), [
            "remnant reference 'levison1969_flat': PARAMETRIC STAND-IN for the measured remnant of "
            "Jex, Allen & Magdaleno (1971), AMRL-TR-71-63 (not available digitised).",
            f"Flat normalised level rho = {LEVISON_RHO} (-20 dB): the classical observation-noise ratio of "
            "Levison, Baron & Kleinman (1969), IEEE Trans. MMS-10(4). A white observation noise of "
            "covariance V = pi rho E[e^2] has a one-sided PSD per rad/s of V/pi = rho E[e^2].",
        ]
    if name == "first_order":
        k2, T = FIRST_ORDER_K2, FIRST_ORDER_T
        return w, 10 * np.log10(k2 / (1 + (T * w) ** 2)), [
            "remnant reference 'first_order': PARAMETRIC STAND-IN for the measured remnant of "
            "Jex, Allen & Magdaleno (1971), AMRL-TR-71-63 (not available digitised).",
            f"First-order shape K^2/(1 + T^2 omega^2) used for remnant fits, K^2 = {k2} "
            f"({10 * np.log10(k2):.2f} dB), T = {T} s (break at {1 / T:g} rad/s); parameters chosen by jaxfid [R].",
        ]
    raise ValueError(f"reference: no shipped reference named {name!r}; shipped: {sorted(SHIPPED)}")


def resolve_reference(name_or_path) -> Reference:
    """A shipped reference by name (``levison1969_flat``, ``first_order``) or a CSV path."""
    key = str(name_or_path)
    key_short = key[len("remnant_"):] if key.startswith("remnant_") else key
    if key_short in SHIPPED:
        return read_reference(SHIPPED[key_short])
    p = pathlib.Path(key)
    if not p.is_file():
        raise ValueError(f"reference {key!r} is neither a shipped reference {sorted(SHIPPED)} nor an "
                         "existing CSV file")
    return read_reference(p)


def check_band(band, ref: Reference, omega_model: np.ndarray) -> tuple[float, float]:
    """Validate ``band`` against the reference's range and the model's frequency grid."""
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise ValueError(f"band must be two numbers LO HI in rad/s, got {band!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"band must satisfy 0 < LO < HI (rad/s), got {lo}, {hi}")
    if lo < ref.omega[0] * (1 - 1e-9) or hi > ref.omega[-1] * (1 + 1e-9):
        raise ValueError(f"band {lo}-{hi} rad/s lies outside the range {ref.omega[0]:g}-{ref.omega[-1]:g} rad/s "
                         f"of reference {ref.source}")
    sel = (ref.omega >= lo) & (ref.omega <= hi)
    if sel.sum() < 2:
        raise ValueError(f"band {lo}-{hi} rad/s holds fewer than 2 points of reference {ref.source}")
    if lo < omega_model[1] or hi > omega_model[-1]:
        raise ValueError(f"band {lo}-{hi} rad/s lies outside the model's Welch grid {omega_model[1]:.4g}-"
                         f"{omega_model[-1]:.4g} rad/s (raise nperseg for a lower LO)")
    return lo, hi


# -- the loss ---------------------------------------------------------------------------
def make_loss(n_delay, n_hold, dt, clip, n_skip, nperseg, fit_filter: bool):
    """The pure calibration loss ``loss(theta, mats, c, keys, ref_logw, ref_db) -> (loss, ok)``.

    theta = [log dvar, log w_f]; without ``fit_filter`` w_f is held (``stop_gradient``).
    ``ok`` flags, per seed, a loop that stayed finite and bounded.
    """
    import jax
    import jax.numpy as jnp

    psd = _psd_db_fn(n_delay, n_hold, dt, clip, n_skip, nperseg)

    def loss(theta, mats, c, keys, ref_logw, ref_db):
        log_wf = theta[1] if fit_filter else jax.lax.stop_gradient(theta[1])
        omega, db, ok = psd(mats, c, jnp.exp(theta[0]), jnp.exp(log_wf), keys)
        model = jnp.interp(ref_logw, jnp.log(omega[1:]), db[1:])
        return jnp.mean((model - ref_db) ** 2), ok

    return loss


@functools.lru_cache(maxsize=None)
def loss_and_grad_fn(n_delay, n_hold, dt, clip, n_skip, nperseg, fit_filter: bool):
    """jit(value_and_grad(:func:`make_loss`)), cached: compiled once per shape.

    Signature: ``f(theta, mats, c, keys, ref_logw, ref_db) -> ((loss, ok), grad)``.
    """
    import jax

    return jax.jit(jax.value_and_grad(make_loss(n_delay, n_hold, dt, clip, n_skip, nperseg, fit_filter),
                                      has_aux=True))


def loss_args(model: RemnantModel, reference: Reference, band, seed_arr):
    """The non-parameter arguments of the loss for ``model`` against ``reference`` in ``band``."""
    import jax.numpy as jnp

    t = model.task
    omega_model = 2 * np.pi * np.fft.rfftfreq(int(t.nperseg), t.dt)
    lo, hi = check_band(band, reference, omega_model)
    sel = (reference.omega >= lo) & (reference.omega <= hi)
    args = (tuple(model.mats), jnp.asarray(model.command), model.keys(seed_arr),
            jnp.asarray(np.log(reference.omega[sel])), jnp.asarray(reference.psd_db[sel]))
    return (lo, hi), int(sel.sum()), args


def seed_range(count: int, start: int) -> np.ndarray:
    """Seeds ``start .. start + count - 1`` (count >= 1)."""
    count = int(count)
    if count < 1:
        raise ValueError(f"seeds must be >= 1, got {count}")
    return np.arange(int(start), int(start) + count)


def model_psd_on(model: RemnantModel, seeds, omega_ref, *, dvar, w_f):
    omega, db = model.psd_db(seeds, dvar=dvar, w_f=w_f)
    return np.interp(np.log(omega_ref), np.log(omega[1:]), db[1:])


@functools.lru_cache(maxsize=None)
def lbfgs_step_fn(n_delay, n_hold, dt, clip, n_skip, nperseg, fit_filter: bool):
    """(optax.lbfgs(), jitted step) for one static configuration (compiled once per shape).

    ``step(theta, state, mats, c, keys, ref_logw, ref_db) -> (theta, state, loss)``: one
    L-BFGS iteration with optax's zoom line search (strong Wolfe) on the loss, which is
    NaN when any seed's loop diverged (the line search then backs off).
    """
    import jax
    import jax.numpy as jnp
    import optax

    loss = make_loss(n_delay, n_hold, dt, clip, n_skip, nperseg, fit_filter)
    opt = optax.lbfgs()

    def step(theta, state, *args):
        def f(p):
            val, ok = loss(p, *args)
            return jnp.where(jnp.all(ok), val, jnp.nan)

        value, grad = optax.value_and_grad_from_state(f)(theta, state=state)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=f)
        return optax.apply_updates(theta, updates), state, value

    return opt, jax.jit(step)


OPTIMIZERS = ("lbfgs", "adam")


def calibrate(model: RemnantModel, reference: Reference, *, band=DEFAULT_BAND, seeds: int = 16,
              seed_start: int = SEED_OFFSET_CALIBRATION, iterations: int = 20, dvar0: float = 1.0,
              w_f0: float | None = None, fit_filter: bool = False, optimizer: str = "lbfgs",
              learning_rate: float = 0.05, xtol: float = 1e-7, progress=None) -> dict:
    """Fit log(dvar) (and log(w_f) with ``fit_filter``) to ``reference`` with optax.

    Parameters
    ----------
    model : RemnantModel
        The built loop (plant, gains, record settings).
    reference : Reference
    band : (lo, hi)
        rad/s, within the reference's range and the model's Welch grid.
    seeds, seed_start : int
        Calibration seeds ``seed_start .. seed_start + seeds - 1`` [R: 1_000_000 + i];
        refused if they overlap the seeds the reference says made it.  The same keys are
        used at every iteration (common random numbers).
    iterations : int
        Most optimizer iterations; L-BFGS stops earlier once max |d theta| < ``xtol``.
    dvar0, w_f0 : float
        Start values (w_f0 defaults to the model's w_f).
    optimizer : {'lbfgs', 'adam'}
        [R] ``optax.lbfgs`` (default: the loss is nearly quadratic in log dvar and L-BFGS
        converges in 2-6 iterations) or ``optax.adam(learning_rate)`` (rings around the
        optimum for tens of iterations; kept as an option).
    learning_rate : float
        Adam's step size on the log parameters.
    xtol : float
        [R] L-BFGS stopping tolerance on the log parameters.
    progress : callable or None
        Called with (iteration, loss, dvar, w_f) for every evaluated point.

    Returns
    -------
    dict
        dvar, w_f (when fitted), loss (at the returned parameters), loss_initial,
        iterations (performed), band, seeds, history, ...
    """
    import jax.numpy as jnp
    import optax

    dvar0 = check_positive("dvar0", dvar0)
    w_f0 = check_positive("w_f0", model.task.w_f if w_f0 is None else w_f0)
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    check_positive("learning_rate", learning_rate)
    iterations = int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    seed_arr = seed_range(seeds, seed_start)
    if reference.seeds is not None:
        rs, rn = reference.seeds
        if seed_arr[0] < rs + rn and rs < seed_arr[-1] + 1:
            raise ValueError(f"seeds {seed_arr[0]}..{seed_arr[-1]} overlap the seeds {rs}..{rs + rn - 1} that made "
                             f"reference {reference.source}; choose a disjoint seed_start")
    t = model.task
    (lo, hi), n_band, args = loss_args(model, reference, band, seed_arr)
    theta = jnp.array([math.log(dvar0), math.log(w_f0)])
    statics = (*model.statics, t.n_skip, int(t.nperseg), bool(fit_filter))
    history = []

    def record(it, loss, th):
        dv, wf = float(np.exp(th[0])), float(np.exp(th[1]))
        if not np.isfinite(loss):
            raise ValueError(f"calibration: the loop diverged or the loss is not finite at iteration {it} "
                             f"(dvar = {dv:.4g}, w_f = {wf:.4g}); lower dvar0")
        history.append({"iteration": it, "loss": float(loss), "dvar": dv, "w_f": wf})
        if progress is not None:
            progress(it, float(loss), dv, wf)

    done = 0
    if optimizer == "lbfgs":
        import jax

        opt, step = lbfgs_step_fn(*statics)
        # strong dtypes, as the jitted step returns them: one compile, not two
        state = jax.tree.map(lambda x: jnp.asarray(x, dtype=x.dtype), opt.init(theta))
        for it in range(iterations):
            new, state, value = step(theta, state, *args)
            if it == 0:
                record(0, float(value), np.asarray(theta))
            done = it + 1
            theta_old, theta = np.asarray(theta), new
            record(done, float(optax.tree_utils.tree_get(state, "value")), np.asarray(theta))
            if np.max(np.abs(np.asarray(theta) - theta_old)) < xtol:
                break
        if iterations == 0:
            (loss, ok), _ = loss_and_grad_fn(*statics)(theta, *args)
            record(0, float(loss) if np.all(np.asarray(ok)) else np.nan, np.asarray(theta))
    else:
        f = loss_and_grad_fn(*statics)
        opt = optax.adam(learning_rate)
        state = opt.init(theta)
        for it in range(iterations + 1):
            (loss, ok), g = f(theta, *args)
            record(it, float(loss) if np.all(np.asarray(ok)) else np.nan, np.asarray(theta))
            if it == iterations:
                break
            updates, state = opt.update(g, state, theta)
            theta = optax.apply_updates(theta, updates)
            done = it + 1
    out = {
        "plant": t.plant, "dvar": history[-1]["dvar"], "loss": history[-1]["loss"],
        "loss_units": "dB^2 (mean squared dB difference over the band)",
        "loss_initial": history[0]["loss"], "dvar0": dvar0, "iterations": done, "max_iterations": iterations,
        "band": [lo, hi], "reference": reference.source, "reference_points_in_band": n_band,
        "seeds": {"start": int(seed_arr[0]), "count": int(seed_arr.size)},
        "fit_filter": bool(fit_filter), "optimizer": optimizer if optimizer == "lbfgs" else f"adam(lr={learning_rate})",
        "K_e": model.design["K_e"], "K_1": model.design["K_1"], "Y_PF": model.design["Y_PF"],
        "ts": t.ts, "tau0": t.tau0, "dt": t.dt, "nperseg": int(t.nperseg), "segments": int(t.segments),
        "history": history,
    }
    if fit_filter:
        out["w_f"] = history[-1]["w_f"]
        out["w_f0"] = w_f0
    else:
        out["w_f_fixed"] = w_f0
    return out


# -- what the calibration figure draws ------------------------------------------------------
def calibration_psds(model: RemnantModel, reference: Reference, result: dict) -> dict:
    """The model's PSD before and after a calibration (on its seeds), with the reference:
    the arrays :func:`jaxfid.plots.calibration.plot_calibration` draws."""
    seeds = np.arange(result["seeds"]["start"], result["seeds"]["start"] + result["seeds"]["count"])
    w0 = result.get("w_f0", result.get("w_f_fixed"))
    w1 = result.get("w_f", w0)
    om, db0 = model.psd_db(seeds, dvar=result["dvar0"], w_f=w0)
    _, db1 = model.psd_db(seeds, dvar=result["dvar"], w_f=w1)
    return {"omega": om, "psd_db_before": db0, "psd_db_after": db1, "reference_omega": reference.omega,
            "reference_psd_db": reference.psd_db}
