"""Simulator configurations as data: Table 3 presets, validation, TOML (SPEC 9, 11).

A :class:`SimConfig` is everything that varies between simulator configurations and
the reconstruction switches of SPEC 4-8.  The pilot model itself is frozen at nominal
(Table 2, K_PF solved once) for every configuration [P].

Delays and the hold period must be whole numbers of steps at ``dt``; a value that is not
(to a relative tolerance of 1e-9) is refused, never rounded silently.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

__all__ = ["SimConfig", "TABLE3", "PAPER_METRIC", "table3_config", "load_config", "config_from_dict",
           "config_to_dict", "whole_steps", "CHANNELS", "CUE_CHANNELS", "MOTION_KINDS", "AXES", "METRIC_OMEGA", "BAND",
           "WelchOptions", "WELCH_SEGMENT", "WELCH_WINDOWS", "PAIRINGS", "validate_pairing"]

# -- constants every layer shares (config imports nothing from jaxfid) ---------------------
#: [P] Table 1 motion systems
MOTION_KINDS = ("perfect", "large", "small", "static")
#: [P] Table 1 motion axes
AXES = ("vertical", "lateral", "roll")
#: [P] Fig. 8 cue channels: name -> is a rate channel (uses ``dvar_rate`` in Table 3 configs 5-6)
CUE_CHANNELS = {"phi_e": False, "y_e": False, "ydot_e": True, "h_e": False, "hdot_e": True}
CHANNELS = tuple(CUE_CHANNELS)  # phi_e, y_e, ydot_e, h_e, hdot_e
#: [R] the metric's frequency grid: 0.1-10 rad/s, step 0.05 (SPEC 8).
METRIC_OMEGA = np.round(np.arange(0.1, 10.0 + 1e-9, 0.05), 10)
#: [R] the metric's integration band, rad/s (SPEC 8)
BAND = (0.1, 10.0)
#: [R] Welch segment of the paper's per-record estimator (``metric_paper``, issue 13), s:
#: the maneuver's length, chosen a priori
WELCH_SEGMENT = 10.0
#: windows of the paper's estimator: scipy's periodic Hann [R, default] or rectangular
WELCH_WINDOWS = ("hann", "boxcar")
#: which nominal record each record's ``metric_paper`` is taken against [R, default 'paired']:
#: the nominal on the same seed (common random numbers) or the independent nominal ensemble
PAIRINGS = ("paired", "independent")


def whole_steps(name: str, value: float, dt: float, *, minimum: int = 0) -> int:
    """``value / dt`` as an int, or ValueError naming ``name`` if it is not whole."""
    n = value / dt
    k = int(round(n))
    if abs(n - k) > 1e-9 * max(1.0, abs(n)):
        raise ValueError(f"{name} = {value} s is not a whole number of steps of dt = {dt} s ({n:.6g} steps); "
                         f"use a multiple of dt")
    if k < minimum:
        raise ValueError(f"{name} = {value} s must be at least {minimum} step(s) of dt = {dt} s")
    return k


def validate_pairing(pairing: str) -> str:
    """``pairing`` if it is one of ``PAIRINGS``, else a ValueError naming the option."""
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {PAIRINGS}, got {pairing!r}")
    return pairing


@dataclass(frozen=True)
class WelchOptions:
    """[R] Settings of the streamed Welch spectra behind ``metric_paper`` (issue 13).

    Attributes
    ----------
    segment : float
        ``welch_segment``, s: segment length (default ``WELCH_SEGMENT`` = 10 s); at least
        1 s, a whole and even number of steps (50% overlap), and short enough that the
        record after t = 0 holds at least two segments (checked by :meth:`steps`).
    window : {'hann', 'boxcar'}
        scipy's periodic Hann window (default) or a rectangular one.

    Segments overlap by half (scipy's ``noverlap = nperseg // 2``), each has its mean
    removed (``detrend='constant'``), and only the record after t = 0 is used.
    """

    segment: float = WELCH_SEGMENT
    window: str = "hann"

    def __post_init__(self):
        if self.window not in WELCH_WINDOWS:
            raise ValueError(f"window must be one of {WELCH_WINDOWS}, got {self.window!r}")
        v = self.segment
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"welch_segment must be a finite number of seconds >= 1, got {v!r}")
        if v < 1.0:
            raise ValueError(f"welch_segment = {v} s is shorter than 1 s; allowed: 1 s up to the record length")

    def steps(self, dt: float, duration: float) -> tuple[int, int, int]:
        """``(nperseg, noverlap, n_segments)`` for a record of ``duration`` s after t = 0 at
        ``dt``; ValueError naming ``welch_segment`` when the segment is longer than the
        record, not a whole (even) number of steps, or leaves fewer than two segments."""
        if self.segment > duration + 1e-9:
            raise ValueError(f"welch_segment = {self.segment} s is longer than the record ({duration} s after "
                             f"t = 0); allowed: 1 s to {duration} s")
        M = whole_steps("welch_segment", self.segment, dt, minimum=2)
        if M % 2:
            raise ValueError(f"welch_segment = {self.segment} s is {M} steps of dt = {dt} s; it must be an even "
                             f"number of steps (50% overlap)")
        n = whole_steps("duration", duration, dt)
        nov = M // 2
        nseg = (n - M) // (M - nov) + 1
        if nseg < 2:
            raise ValueError(f"welch_segment = {self.segment} s: a record of {duration} s after t = 0 holds only "
                             f"{nseg} segment (50% overlap); the estimator needs at least 2: use welch_segment <= "
                             f"{2 * duration / 3:.4g} s or a longer duration")
        return M, nov, nseg


@dataclass(frozen=True)
class SimConfig:
    """One simulator configuration.

    Attributes
    ----------
    name : str
    motion : {'perfect', 'large', 'small', 'static'}
        [P] Table 1 motion system.
    dvar : tuple of 5 floats
        [P] cue-noise variance per channel, order ``CHANNELS`` (phi_e, y_e, ydot_e, h_e,
        hdot_e); rate channels ydot_e, hdot_e use ``dvar_rate`` in Table 3 configs 5-6.
    ts : float
        [P] cue sample-and-hold period, s (0.06).
    del_m, del_v : float
        [P] motion and visual delays, s.
    dt : float
        [R] time step, s (0.005: every Table 3 delay is a whole number of steps).
    duration : float
        [R] simulated time after t = 0, s (60).
    lead_in : float
        [R] run starts this long before t = 0 (y_des = 0 there) so commands may lead.
    cues : bool
        visual cue models present (False: removed entirely, ``--no-cues``).
    noise : bool
        cue noise on (False: holds kept, dvar = 0, ``--no-noise``).
    w_f : float
        [R] cue-noise filter break frequency, rad/s.
    clip : float
        [R] noise limit, standard deviations.
    motion_overrides : tuple of (axis, shorthand) pairs
        replace Table 1 filters per axis (sweeps over motion gain / break frequency).
    heave_yfs : {'first_order', 'literal'}
        [R] reading of Table 2's heave force-feel entry (SPEC 4).
    roll_cue_on : {'error', 'phi_visual'}
        [R] where the roll cue sits relative to the Eq. 10 blend.
    lateral_text_reading : bool
        [R] use the paper's text (y_e + 0.2 ydot_e) instead of its transfer function.
    tau0 : float
        [P] pilot time delay (0.2 s), on the visual path; at least one step [R].
    pade_order, w_q, w_h : int, float, float
        [R] inverse-dynamics settings (SPEC 7).
    bound : float
        [R] a seed diverges when any state exceeds this magnitude.
    growth_rate : float
        [R] a seed diverges when its state envelope grows faster than this (1/s) over
        the last ``growth_window`` fraction of the run.
    growth_window : float
    growth_start : float
        [R] the growth test only looks at segments after this time (s), once the
        maneuver (0-10 s) has settled; shorter runs get the bound test only.
    """

    name: str = "custom"
    motion: str = "perfect"
    dvar: tuple = (0.1, 0.1, 0.1, 0.1, 0.1)
    ts: float = 0.06
    del_m: float = 0.0
    del_v: float = 0.0
    dt: float = 0.005
    duration: float = 60.0
    lead_in: float = 0.6
    cues: bool = True
    noise: bool = True
    w_f: float = 10.0
    clip: float = 2.0
    motion_overrides: tuple = ()
    heave_yfs: str = "first_order"
    roll_cue_on: str = "error"
    lateral_text_reading: bool = False
    tau0: float = 0.2
    pade_order: int = 4
    w_q: float = 2.0
    w_h: float = 50.0
    bound: float = 1e4
    growth_rate: float = 0.02
    growth_window: float = 0.5
    growth_start: float = 15.0

    def __post_init__(self):
        if self.motion not in MOTION_KINDS:
            raise ValueError(f"motion: unknown motion kind {self.motion!r}; expected one of {MOTION_KINDS}")
        if len(self.dvar) != len(CHANNELS):
            raise ValueError(f"dvar must have {len(CHANNELS)} values {CHANNELS}, got {self.dvar!r}")
        for ch, v in zip(CHANNELS, self.dvar):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"dvar[{ch}] must be a finite number >= 0, got {v!r}")
        for nm in ("ts", "dt", "duration", "w_f", "clip", "bound", "w_q", "w_h"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{nm} must be a finite number > 0, got {v!r}")
        for nm in ("del_m", "del_v", "lead_in"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{nm} must be a finite delay >= 0 s, got {v!r}")
        whole_steps("del_m", self.del_m, self.dt)
        whole_steps("del_v", self.del_v, self.dt)
        whole_steps("ts", self.ts, self.dt, minimum=1)
        whole_steps("lead_in", self.lead_in, self.dt)
        if not (isinstance(self.tau0, (int, float)) and math.isfinite(self.tau0)):
            raise ValueError(f"tau0 must be a finite number, got {self.tau0!r}")
        whole_steps("tau0", self.tau0, self.dt, minimum=1)
        whole_steps("duration", self.duration, self.dt, minimum=1)
        if self.heave_yfs not in ("first_order", "literal"):
            raise ValueError(f"heave_yfs must be 'first_order' or 'literal', got {self.heave_yfs!r}")
        if self.roll_cue_on not in ("error", "phi_visual"):
            raise ValueError(f"roll_cue_on must be 'error' or 'phi_visual', got {self.roll_cue_on!r}")
        for ax, _ in self.motion_overrides:
            if ax not in AXES:
                raise ValueError(f"motion_overrides: unknown axis {ax!r}; expected one of {AXES}")
        if not 0 < self.growth_window <= 1:
            raise ValueError(f"growth_window must be in (0, 1], got {self.growth_window}")

    # derived ---------------------------------------------------------------------
    @property
    def steps(self) -> int:
        return whole_steps("lead_in", self.lead_in, self.dt) + whole_steps("duration", self.duration, self.dt)

    @property
    def n_hold(self) -> int:
        return whole_steps("ts", self.ts, self.dt, minimum=1)

    @property
    def dvar_pos(self) -> float:
        return self.dvar[CHANNELS.index("y_e")]

    @property
    def dvar_rate(self) -> float:
        return self.dvar[CHANNELS.index("ydot_e")]

    def effective_dvar(self) -> tuple:
        return tuple(self.dvar) if (self.noise and self.cues) else (0.0,) * len(CHANNELS)

    def model_key(self) -> tuple:
        """Fields that change the pilot/inverse model (shared by a whole study)."""
        return (self.heave_yfs, self.roll_cue_on, self.lateral_text_reading, self.tau0, self.pade_order, self.w_q,
                self.w_h, self.dt, self.lead_in, self.steps)


def _dvar(pos: float, rate: float | None = None) -> tuple:
    rate = pos if rate is None else rate
    return tuple(rate if CUE_CHANNELS[ch] else pos for ch in CHANNELS)


#: Table 3 of the paper: (motion, dvar_pos, dvar_rate, ts, del_m, del_v).
TABLE3 = {
    "nominal": ("perfect", 0.1, 0.1, 0.06, 0.0, 0.0),
    "1": ("large", 0.1, 0.1, 0.06, 0.05, 0.05),
    "2": ("small", 0.1, 0.1, 0.06, 0.05, 0.05),
    "3": ("large", 0.25, 0.25, 0.06, 0.05, 0.05),
    "4": ("small", 0.25, 0.25, 0.06, 0.05, 0.05),
    "5": ("large", 0.1, 0.25, 0.06, 0.05, 0.05),
    "6": ("small", 0.1, 0.25, 0.06, 0.05, 0.05),
    "7": ("large", 0.1, 0.1, 0.06, 0.025, 0.075),
    "8": ("large", 0.1, 0.1, 0.06, 0.075, 0.025),
    "9": ("large", 0.1, 0.1, 0.06, 0.035, 0.1),
    "10": ("large", 0.1, 0.1, 0.06, 0.1, 0.035),
    "11": ("large", 0.1, 0.1, 0.06, 0.045, 0.125),
    "12": ("large", 0.1, 0.1, 0.06, 0.125, 0.045),
    "13": ("static", 0.1, 0.1, 0.06, 0.0, 0.05),  # del_m n/a: no motion
}
#: The paper's fidelity metric column (None = "Unstable").
PAPER_METRIC = {"nominal": 0.0, "1": 0.21, "2": 0.47, "3": 0.28, "4": 0.53, "5": 0.30, "6": 0.47, "7": 0.24,
                "8": 0.25, "9": None, "10": 0.29, "11": None, "12": 0.28, "13": None}


def table3_config(preset, **overrides) -> SimConfig:
    """Preset ``'nominal'`` or ``'1'``..``'13'`` of Table 3, with optional overrides."""
    key = str(preset)
    name = preset
    if key not in TABLE3:
        raise ValueError(f"config: unknown Table 3 configuration {name!r}; expected 'nominal' or 1..13")
    motion, dp, dr, ts, dm, dv = TABLE3[key]
    base = dict(name=key, motion=motion, dvar=_dvar(dp, dr), ts=ts, del_m=dm, del_v=dv)
    base.update(overrides)
    return SimConfig(**base)


_FIELD_TYPES = {f.name: f.type for f in fields(SimConfig)}


def config_from_dict(d: dict, *, where: str = "config") -> SimConfig:
    """Build a SimConfig from a TOML-like dict.

    Accepted extra keys: ``base`` (a Table 3 name to start from), ``dvar_pos`` and
    ``dvar_rate`` (instead of the 5-tuple ``dvar``), ``dvar_<channel>``, and a
    ``motion_overrides`` table {axis = shorthand}.  Unknown keys are refused with their
    path.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a table, got {type(d).__name__}")
    d = dict(d)
    base = d.pop("base", None)
    start = config_to_dict(table3_config(base)) if base is not None else config_to_dict(SimConfig())
    dvar = list(start["dvar"])
    if "dvar_pos" in d or "dvar_rate" in d:
        pos = d.pop("dvar_pos", None)
        rate = d.pop("dvar_rate", None)
        for i, ch in enumerate(CHANNELS):
            v = rate if CUE_CHANNELS[ch] else pos
            if v is not None:
                dvar[i] = v
    for i, ch in enumerate(CHANNELS):
        k = f"dvar_{ch}"
        if k in d:
            dvar[i] = d.pop(k)
    if "dvar" in d:
        v = d.pop("dvar")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            dvar = [float(v)] * len(CHANNELS)
        elif isinstance(v, (list, tuple)) and len(v) == len(CHANNELS):
            dvar = list(v)
        else:
            raise ValueError(f"{where}.dvar: expected a number or a list of {len(CHANNELS)} numbers {CHANNELS}")
    start["dvar"] = tuple(dvar)
    if "motion_overrides" in d:
        mo = d.pop("motion_overrides")
        if not isinstance(mo, dict):
            raise ValueError(f"{where}.motion_overrides: expected a table {{axis = shorthand}}")
        for ax, txt in mo.items():
            if ax not in AXES:
                raise ValueError(f"{where}.motion_overrides.{ax}: unknown axis; expected one of {AXES}")
            from .model.notation import parse
            try:
                parse(txt)
            except ValueError as exc:
                raise ValueError(f"{where}.motion_overrides.{ax}: {exc}") from None
        start["motion_overrides"] = tuple(sorted(mo.items()))
    for k, v in d.items():
        if k not in _FIELD_TYPES or k == "dvar":
            raise ValueError(f"{where}.{k}: unknown key; known keys: {sorted(set(_FIELD_TYPES) | {'base', 'dvar_pos', 'dvar_rate'})}")
        ref = start[k]
        if isinstance(ref, bool):
            if not isinstance(v, bool):
                raise ValueError(f"{where}.{k}: expected true/false, got {v!r}")
        elif isinstance(ref, (int, float)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{where}.{k}: expected a number, got {v!r}")
            v = type(ref)(v) if isinstance(ref, int) and float(v).is_integer() else float(v)
        elif isinstance(ref, str):
            if not isinstance(v, str):
                raise ValueError(f"{where}.{k}: expected a string, got {v!r}")
        start[k] = v
    try:
        return SimConfig(**start)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def config_to_dict(cfg: SimConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["dvar"] = tuple(cfg.dvar)
    d["motion_overrides"] = tuple(tuple(x) for x in cfg.motion_overrides)
    return d


def load_config(name_or_path: str) -> SimConfig:
    """A Table 3 name (``nominal``, ``1``..``13``) or a TOML file in the SimConfig schema."""
    s = str(name_or_path)
    if s in TABLE3:
        return table3_config(s)
    p = Path(s)
    if not p.exists():
        raise ValueError(f"config: {s!r} is neither a Table 3 name (nominal, 1..13) nor an existing TOML file")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {p}: malformed TOML: {exc}") from None
    if "config" in data and isinstance(data["config"], dict) and len(data) == 1:
        data = data["config"]
    data.setdefault("name", p.stem)
    return config_from_dict(data, where=str(p))
