"""Parameter sweeps as files: study TOML, resumable chunked runs, stability and fidelity maps.

Table 3 is thirteen hand-picked points; a *study* is the whole map: the fidelity metric of
SPEC 8 over a grid of any configuration parameters (motion delay x visual delay, dvar per
channel, ts, motion kind, motion-filter gain and break frequency per axis, dt, duration,
any [R] switch), with both stability verdicts, written so that an interrupted run
continues where it stopped.

A study file (TOML) names

* ``base``: ``"nominal"``, a Table 3 number (``1``..``13``) or an inline table in the
  schema ``jaxfid simulate --config`` reads (:func:`jaxfid.config.config_from_dict`);
* ``[parameters]``: each parameter with a list of values or an inclusive range
  ``{start, stop, step}`` (decimal arithmetic: ``0.015 * 3`` is ``0.045``);
* ``grid``: ``"full"`` (every combination, the last parameter varying fastest) or
  ``"zip"`` (value lists of equal length, taken together);
* ``seeds`` (count, or ``{count, start}``), ``[outputs]`` (``keep``, ``band``) and
  ``[run]`` (``dtype``, chunk sizes, ``memory_mb``).

Everything is validated before anything runs; an error names the key's path
(``parameters.del_v[2]``).  See ``docs/sweeps.md`` for the format and
``experiments/study_*.toml`` for examples.

Execution (:func:`run_sweep`): every grid point is one configuration; each distinct
*nominal* (the Table 3 nominal simulator -- perfect motion, dvar 0.1, ts 0.06 s, no delays
-- with the grid point's pilot-side and run settings: dt, duration, model switches, cue
filter, bounds) is simulated on the study's seeds and, as an independent ensemble, on the
seeds ``+10**6`` (SPEC 8).  Configurations that share a layout (model switches, dt,
duration, ts, cues, clip, bound) run together, vmapped, in chunks of
``configs_per_chunk`` configurations x ``seeds_per_chunk`` seeds.  Each finished chunk is
written atomically (write, then rename) to ``DIR/chunks``; a rerun loads finished chunks
instead of recomputing them, and a study whose resolved form hashes differently from the
one in ``DIR/study.toml`` is refused.  Noise depends only on (seed, channel, hold), so a
point's result does not depend on which other points share its chunk.

Outputs: ``DIR/results.csv`` (one row per grid point: the swept parameters, then the
``table3.csv`` status, metric and stability columns), ``DIR/results.npz`` (ensemble HQSF
per grid point and the metric arrays), ``DIR/study.toml`` (the resolved study: a valid
study file itself) and ``DIR/versions.json``.  :func:`plot_study` (``jaxfid plot DIR``)
draws the map.

References
----------
Hess, R. A. and Siwakosit, W., "Assessment of Flight Simulator Fidelity in Multiaxis
Tasks Including Visual Cue Quality", J. Aircraft 38(4), 2001: Table 3, Fig. 20 and the
conclusion that visual cues should lead motion cues.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, fields, replace
from decimal import Decimal
from pathlib import Path

import numpy as np

from ..config import CHANNELS, TABLE3, SimConfig, config_from_dict, config_to_dict, table3_config
from ..model.motion import AXES, TABLE1

__all__ = ["Study", "load_study", "resolve_study", "run_sweep", "read_results", "plot_study", "sweep_figures",
           "mirror_comparison", "register_cli", "RESULT_COLUMNS", "PARAMETER_NAMES"]

#: Columns of ``results.csv`` after the swept parameters: those of ``table3.csv`` (same
#: order), then the linear spectral radius and growth rate and the RMS tracking errors.
RESULT_COLUMNS = ("status", "metric", "metric_roll", "metric_heave", "metric_mean", "metric_ci_low", "metric_ci_high",
                  "noise_floor", "noise_floor_mean", "unstable_fraction", "linear_stable", "seeds",
                  "linear_spectral_radius", "linear_growth_per_s", "rms_error_y_ft", "rms_error_h_ft")

#: Fields of SimConfig that describe the *simulator* (Table 3's columns and the motion
#: filters); the nominal reference keeps its own values of these and takes every other
#: field (pilot-side and run settings) from the grid point.
SIMULATOR_FIELDS = ("name", "motion", "dvar", "ts", "del_m", "del_v", "motion_overrides")

_STUDY_KEYS = ("name", "description", "base", "grid", "parameters", "seeds", "outputs", "run")
_SEEDS_KEYS = ("count", "start")
_OUTPUT_KEYS = ("keep", "band")
_KEEP = ("hqsf", "hqsf_per_record")
_RUN_KEYS = ("dtype", "configs_per_chunk", "seeds_per_chunk", "memory_mb")
_RANGE_KEYS = ("start", "stop", "step")
_MAX_RANGE = 10000
_TRAJ_PER_CHUNK = 512  #: default chunk size in trajectories (a few seconds of work at 60 s runs on one CPU core)
_BYTES_PER_TRAJ = 64 * 1024  #: conservative device memory per trajectory (scan carry, DFT sums, temporaries)
_DEFAULT_CONFIGS_PER_CHUNK = 16

_FIELD_DEFAULTS = {f.name: f.default for f in fields(SimConfig)}
_SCALAR_FIELDS = tuple(n for n in _FIELD_DEFAULTS if n not in ("name", "dvar", "motion_overrides"))


def _param_kinds() -> dict:
    kinds = {n: ("field", n) for n in _SCALAR_FIELDS}
    kinds["dvar"] = ("dvar", tuple(range(len(CHANNELS))))
    kinds["dvar_pos"] = ("dvar", tuple(i for i, c in enumerate(CHANNELS) if c not in ("ydot_e", "hdot_e")))
    kinds["dvar_rate"] = ("dvar", tuple(i for i, c in enumerate(CHANNELS) if c in ("ydot_e", "hdot_e")))
    for i, c in enumerate(CHANNELS):
        kinds[f"dvar_{c}"] = ("dvar", (i,))
    for ax in AXES:
        kinds[f"motion_filter_{ax}"] = ("filter", ax)
        kinds[f"motion_gain_{ax}"] = ("gain", ax)
        kinds[f"motion_break_{ax}"] = ("break", ax)
    return kinds


_KINDS = _param_kinds()
#: Every name a study may vary.
PARAMETER_NAMES = tuple(_KINDS)
_ORDER = {"field": 0, "dvar": 1, "filter": 2, "gain": 3, "break": 3}


# -- study files ----------------------------------------------------------------------
@dataclass(frozen=True)
class Study:
    """A resolved, validated study (:func:`resolve_study`)."""

    name: str
    description: str
    base: SimConfig
    grid: str
    parameters: tuple  # ((name, (values...)), ...) in file order
    points: tuple  # per grid point: tuple of values, same order as ``parameters``
    configs: tuple  # per grid point: SimConfig
    seeds: np.ndarray
    keep: tuple
    band: tuple
    dtype: str
    configs_per_chunk: int
    seeds_per_chunk: int
    memory_mb: float
    resolved: dict  # TOML-able; what ``DIR/study.toml`` holds
    hash: str

    @property
    def names(self) -> tuple:
        return tuple(n for n, _ in self.parameters)


def load_study(path) -> dict:
    """The raw TOML of a study file (ValueError on a missing file or malformed TOML)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"study: {str(path)!r} is not a file")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: malformed TOML: {exc}") from None


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_keys(d, allowed, where):
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a table, got {type(d).__name__} {d!r}")
    for k in d:
        if k not in allowed:
            raise ValueError(f"{where}.{k}: unknown key; expected one of {list(allowed)}" if where else
                             f"{k}: unknown key; expected one of {list(allowed)}")


def _int(v, where, minimum=None):
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        raise ValueError(f"{where}: expected an integer, got {v!r}")
    v = int(v)
    if minimum is not None and v < minimum:
        raise ValueError(f"{where}: must be >= {minimum}, got {v}")
    return v


def _range_values(spec: dict, where: str) -> list:
    _check_keys(spec, _RANGE_KEYS, where)
    for k in _RANGE_KEYS:
        if k not in spec:
            raise ValueError(f"{where}.{k}: missing; a range is {{start, stop, step}} (inclusive)")
        if not _is_num(spec[k]) or not math.isfinite(spec[k]):
            raise ValueError(f"{where}.{k}: expected a finite number, got {spec[k]!r}")
    start, stop, step = (Decimal(repr(spec[k])) for k in _RANGE_KEYS)
    if step <= 0:
        raise ValueError(f"{where}.step: must be > 0, got {spec['step']!r}")
    if stop < start:
        raise ValueError(f"{where}.stop: must be >= start ({spec['start']!r}), got {spec['stop']!r}")
    n = int((stop - start) / step + Decimal("1e-9"))
    if n + 1 > _MAX_RANGE:
        raise ValueError(f"{where}: {n + 1} values; at most {_MAX_RANGE} per range")
    as_int = all(isinstance(spec[k], int) for k in _RANGE_KEYS)
    vals = [start + k * step for k in range(n + 1)]
    return [int(v) for v in vals] if as_int else [float(v) for v in vals]


def _motion_parts(text: str):
    """Split a second/first-order motion filter shorthand into (gain, numerator, den, zeta, w)."""
    num = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
    m = re.fullmatch(rf"\s*(?P<g>{num})\s*(?P<num>[^/]*?)\s*/\s*(?:\[\s*(?P<z>{num})\s*,\s*(?P<wn>{num})\s*\]|"
                     rf"\(\s*(?P<w1>{num})\s*\))\s*", text)
    return m


def _fmt_num(v: float) -> str:
    return f"{float(v):.12g}"


def _motion_text(kw: dict, ax: str, where: str) -> str:
    mo = dict(kw["motion_overrides"])
    return mo.get(ax, TABLE1[kw["motion"]][ax])


def _set_motion(kw: dict, ax: str, text: str):
    mo = dict(kw["motion_overrides"])
    mo[ax] = text
    kw["motion_overrides"] = tuple(sorted(mo.items()))


def _normalise_value(name: str, v, where: str):
    """Type-check one value of parameter ``name`` (and convert ints to float fields)."""
    kind, arg = _KINDS[name]
    if kind == "field":
        ref = _FIELD_DEFAULTS[arg]
        if isinstance(ref, bool):
            if not isinstance(v, bool):
                raise ValueError(f"{where}: expected true/false, got {v!r}")
            return v
        if isinstance(ref, str):
            if not isinstance(v, str):
                raise ValueError(f"{where}: expected a string, got {v!r}")
            return v
        if isinstance(ref, int):
            return _int(v, where)
        if not _is_num(v):
            raise ValueError(f"{where}: expected a number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{where}: expected a finite number, got {v!r}")
        return float(v)
    if kind == "filter":
        if not isinstance(v, str):
            raise ValueError(f"{where}: expected a transfer-function shorthand string, got {v!r}")
        from ..model.notation import parse

        try:
            parse(v)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        return v
    if not _is_num(v) or not math.isfinite(v):
        raise ValueError(f"{where}: expected a finite number, got {v!r}")
    v = float(v)
    if kind == "dvar" and v < 0:
        raise ValueError(f"{where}: a cue-noise variance must be >= 0, got {v!r}")
    if kind == "gain" and v < 0:
        raise ValueError(f"{where}: a motion-filter gain must be >= 0, got {v!r}")
    if kind == "break" and v <= 0:
        raise ValueError(f"{where}: a break frequency must be > 0 rad/s, got {v!r}")
    return v


def _apply(kw: dict, assignments, where: str) -> SimConfig:
    """SimConfig from base kwargs ``kw`` and ``[(name, value, path)]`` (fields, then dvar,
    then motion filters, so that a swept motion kind is in place before its gain changes)."""
    kw = dict(kw)
    for name, v, path in sorted(assignments, key=lambda a: _ORDER[_KINDS[a[0]][0]]):
        kind, arg = _KINDS[name]
        if kind == "field":
            kw[arg] = v
        elif kind == "dvar":
            dv = list(kw["dvar"])
            for i in arg:
                dv[i] = v
            kw["dvar"] = tuple(dv)
        elif kind == "filter":
            _set_motion(kw, arg, v)
        else:
            text = _motion_text(kw, arg, path)
            m = _motion_parts(text)
            if m is None:
                raise ValueError(f"{path}: the {arg} filter of motion {kw['motion']!r} is {text!r}, which has no "
                                 f"gain and break frequency to vary (expected the Table 1 form K(0)^n/[zeta,w] or "
                                 f"K(0)/(w)); set motion to 'large' or 'small' or vary motion_filter_{arg}")
            g, numer = m["g"], m["num"]
            den = f"[{m['z']},{m['wn']}]" if m["wn"] is not None else f"({m['w1']})"
            if kind == "gain":
                g = _fmt_num(v)
            else:
                den = f"[{m['z']},{_fmt_num(v)}]" if m["wn"] is not None else f"({_fmt_num(v)})"
            _set_motion(kw, arg, f"{g}{numer}/{den}")
    try:
        return SimConfig(**kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _base_config(base, where: str) -> SimConfig:
    if isinstance(base, bool):
        raise ValueError(f"{where}: expected 'nominal', a Table 3 number 1..13 or an inline table, got {base!r}")
    if isinstance(base, int):
        base = str(base)
    if isinstance(base, str):
        if base not in TABLE3:
            raise ValueError(f"{where}: unknown Table 3 configuration {base!r}; expected 'nominal' or 1..13 "
                             f"or an inline configuration table")
        return table3_config(base)
    if isinstance(base, dict):
        d = dict(base)
        if isinstance(d.get("base"), int) and not isinstance(d.get("base"), bool):
            d["base"] = str(d["base"])
        return config_from_dict(d, where=where)
    raise ValueError(f"{where}: expected 'nominal', a Table 3 number 1..13 or an inline table, got {base!r}")


def _config_table(cfg: SimConfig) -> dict:
    d = config_to_dict(cfg)
    d["dvar"] = [float(x) for x in d["dvar"]]
    d["motion_overrides"] = {a: t for a, t in d["motion_overrides"]}
    return d


def _auto_chunks(n_groups_max: int, n_seeds: int, memory_mb: float, cpc, spc):
    k = cpc if cpc is not None else min(_DEFAULT_CONFIGS_PER_CHUNK, n_groups_max)
    cap = max(1, int(memory_mb * 2**20 // _BYTES_PER_TRAJ))
    if k > cap:
        k = cap
    if spc is None:
        spc = max(1, min(n_seeds, _TRAJ_PER_CHUNK // k, cap // k))
    return k, min(spc, n_seeds)


def resolve_study(raw: dict, *, where: str = "study") -> Study:
    """Validate a raw study table (from TOML) and resolve it into a :class:`Study`.

    Refuses unknown keys, wrong types, out-of-range values and empty value lists with the
    key's path in the message, before anything runs.
    """
    pre = f"{where}: " if where else ""
    try:
        return _resolve(raw)
    except ValueError as exc:
        raise ValueError(f"{pre}{exc}") from None


def _resolve(raw: dict) -> Study:
    from ..estimate.hqsf import METRIC_OMEGA
    from .table3 import NOMINAL_B_OFFSET

    if not isinstance(raw, dict):
        raise ValueError(f"expected a table, got {type(raw).__name__}")
    _check_keys(raw, _STUDY_KEYS, "")
    name = raw.get("name", "study")
    desc = raw.get("description", "")
    for k, v in (("name", name), ("description", desc)):
        if not isinstance(v, str):
            raise ValueError(f"{k}: expected a string, got {v!r}")
    if "base" not in raw:
        raise ValueError("base: missing; give 'nominal', a Table 3 number 1..13 or an inline table [base]")
    base = _base_config(raw["base"], "base")
    grid = raw.get("grid", "full")
    if grid not in ("full", "zip"):
        raise ValueError(f"grid: expected 'full' or 'zip', got {grid!r}")
    # parameters
    params = raw.get("parameters")
    if params is None:
        raise ValueError("parameters: missing; a study varies at least one parameter")
    if not isinstance(params, dict):
        raise ValueError(f"parameters: expected a table {{name = [values] or {{start, stop, step}}}}, got {params!r}")
    if not params:
        raise ValueError("parameters: empty; a study varies at least one parameter")
    base_kw = {f.name: getattr(base, f.name) for f in fields(SimConfig)}
    resolved_params = []
    for pname, spec in params.items():
        path = f"parameters.{pname}"
        if pname not in _KINDS:
            close = [n for n in PARAMETER_NAMES if n.startswith(pname.split("_")[0])][:8]
            raise ValueError(f"{path}: unknown parameter; expected a SimConfig field, dvar, dvar_pos, dvar_rate, "
                             f"dvar_<channel>, motion_filter_<axis>, motion_gain_<axis> or motion_break_<axis>"
                             + (f" (e.g. {', '.join(close)})" if close else ""))
        if isinstance(spec, dict):
            vals = _range_values(spec, path)
        elif isinstance(spec, list):
            vals = list(spec)
        else:
            raise ValueError(f"{path}: expected a list of values or a range {{start, stop, step}}, got {spec!r}")
        if not vals:
            raise ValueError(f"{path}: empty value list; give at least one value")
        out = []
        for i, v in enumerate(vals):
            vp = f"{path}[{i}]"
            v = _normalise_value(pname, v, vp)
            if v in out:
                raise ValueError(f"{vp}: value {v!r} appears twice")
            _apply(base_kw, [(pname, v, vp)], vp)  # each value on its own against the base
            out.append(v)
        resolved_params.append((pname, tuple(out)))
    # grid
    names = [n for n, _ in resolved_params]
    if grid == "zip":
        lens = {n: len(v) for n, v in resolved_params}
        if len(set(lens.values())) != 1:
            bad = next(n for n in names if lens[n] != lens[names[0]])
            raise ValueError(f"parameters.{bad}: grid = 'zip' needs value lists of equal length; "
                             f"{names[0]} has {lens[names[0]]}, {bad} has {lens[bad]}")
        points = list(zip(*[v for _, v in resolved_params]))
    else:
        points = list(itertools.product(*[v for _, v in resolved_params]))
    configs = []
    for i, pt in enumerate(points):
        desc_pt = ", ".join(f"{n}={v!r}" for n, v in zip(names, pt))
        cfg = _apply(base_kw, [(n, v, f"grid point {i} ({desc_pt})") for n, v in zip(names, pt)],
                     f"grid point {i} ({desc_pt})")
        configs.append(replace(cfg, name=f"p{i:05d}"))
    # seeds
    sd = raw.get("seeds", 32)
    if isinstance(sd, dict):
        _check_keys(sd, _SEEDS_KEYS, "seeds")
        if "count" not in sd:
            raise ValueError("seeds.count: missing")
        count = _int(sd["count"], "seeds.count", 2)
        start = _int(sd.get("start", 0), "seeds.start", 0)
    else:
        count = _int(sd, "seeds", 2)
        start = 0
    if start + count > NOMINAL_B_OFFSET:
        raise ValueError(f"seeds: start + count must be <= {NOMINAL_B_OFFSET} (the independent nominal ensemble "
                         f"uses seeds from {NOMINAL_B_OFFSET}), got {start + count}")
    # outputs
    outs = raw.get("outputs", {})
    _check_keys(outs, _OUTPUT_KEYS, "outputs")
    keep = outs.get("keep", ["hqsf"])
    if not isinstance(keep, list):
        raise ValueError(f"outputs.keep: expected a list drawn from {list(_KEEP)}, got {keep!r}")
    for i, k in enumerate(keep):
        if k not in _KEEP:
            raise ValueError(f"outputs.keep[{i}]: unknown output {k!r}; expected one of {list(_KEEP)}")
    keep = tuple(k for k in _KEEP if k in keep)
    band = outs.get("band", [0.1, 10.0])
    if not (isinstance(band, list) and len(band) == 2 and all(_is_num(b) for b in band)):
        raise ValueError(f"outputs.band: expected two numbers [low, high] in rad/s, got {band!r}")
    lo, hi = float(band[0]), float(band[1])
    w0, w1 = float(METRIC_OMEGA[0]), float(METRIC_OMEGA[-1])
    if not (w0 - 1e-12 <= lo < hi <= w1 + 1e-12):
        raise ValueError(f"outputs.band: need {w0} <= low < high <= {w1} rad/s (the metric's frequency grid), "
                         f"got {band!r}")
    # run
    run = raw.get("run", {})
    _check_keys(run, _RUN_KEYS, "run")
    dtype = run.get("dtype", "float64")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"run.dtype: expected 'float64' or 'float32', got {dtype!r}")
    mem = run.get("memory_mb", 1024)
    if not _is_num(mem) or not math.isfinite(mem) or mem <= 0:
        raise ValueError(f"run.memory_mb: expected a number > 0, got {mem!r}")
    cpc = _int(run["configs_per_chunk"], "run.configs_per_chunk", 1) if "configs_per_chunk" in run else None
    spc = _int(run["seeds_per_chunk"], "run.seeds_per_chunk", 1) if "seeds_per_chunk" in run else None
    cpc, spc = _auto_chunks(len(configs) + 2, count, float(mem), cpc, spc)
    resolved = {
        "name": name, "description": desc, "base": _config_table(base), "grid": grid,
        "parameters": {n: list(v) for n, v in resolved_params},
        "seeds": {"count": count, "start": start},
        "outputs": {"keep": list(keep), "band": [lo, hi]},
        "run": {"dtype": dtype, "configs_per_chunk": cpc, "seeds_per_chunk": spc, "memory_mb": float(mem)},
    }
    return Study(name, desc, base, grid, tuple(resolved_params), tuple(points), tuple(configs),
                 np.arange(start, start + count, dtype=np.int64), keep, (lo, hi), dtype, cpc, spc, float(mem),
                 resolved, _study_hash(resolved))


def _study_hash(resolved: dict) -> str:
    """sha256 of what determines the results (labels ``name``/``description`` excluded;
    parameter order kept: it is the grid order)."""
    blob = {k: v for k, v in resolved.items() if k not in ("name", "description", "parameters")}
    blob["parameters"] = [[n, v] for n, v in resolved["parameters"].items()]
    blob["format"] = 1
    s = json.dumps(blob, sort_keys=True, default=repr)
    return hashlib.sha256(s.encode()).hexdigest()[:20]


# -- a small TOML writer for the resolved study ----------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def study_toml(study: Study) -> str:
    """The resolved study as a TOML study file (resolving it again gives the same hash)."""
    r = study.resolved
    lines = [f"# jaxfid study hash: {study.hash}",
             "# Resolved by `jaxfid sweep`: the base configuration in full, every value list explicit.",
             f"name = {_toml_value(r['name'])}", f"description = {_toml_value(r['description'])}",
             f"grid = {_toml_value(r['grid'])}", ""]
    for sec in ("seeds", "outputs", "run"):
        lines.append(f"[{sec}]")
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in r[sec].items()]
        lines.append("")
    lines.append("[parameters]")
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in r["parameters"].items()]
    lines.append("")
    lines.append("[base]")
    mo = r["base"]["motion_overrides"]
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in r["base"].items() if k != "motion_overrides"]
    lines.append("[base.motion_overrides]")
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in mo.items()]
    return "\n".join(lines) + "\n"


def _read_hash(path: Path) -> str | None:
    try:
        first = path.read_text().splitlines()[0]
    except (OSError, IndexError):
        return None
    m = re.match(r"# jaxfid study hash: ([0-9a-f]+)", first)
    return m.group(1) if m else None


# -- plan -------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Run:
    cfg: SimConfig
    seed_offset: int  # 0, or NOMINAL_B_OFFSET for the independent nominal ensemble


@dataclass(frozen=True)
class _Chunk:
    group: int
    block: int
    sblock: int
    runs: tuple  # run indices, padded to the group's block size by repeating the last
    n_real: int
    s0: int
    s1: int

    @property
    def fname(self) -> str:
        return f"g{self.group:02d}-b{self.block:04d}-s{self.sblock:04d}.npz"


@dataclass(frozen=True)
class _Plan:
    runs: tuple
    point_run: tuple  # grid point -> run index
    point_nominal: tuple  # grid point -> (nominal run, nominal_B run)
    groups: tuple  # tuple of tuples of run indices
    blocks: tuple  # per group: tuple of blocks (tuple of real run indices)
    chunks: tuple


def _nominal_for(cfg: SimConfig) -> SimConfig:
    nom = table3_config("nominal")
    kw = {f.name: getattr(cfg, f.name) for f in fields(SimConfig)}
    for f in SIMULATOR_FIELDS:
        kw[f] = getattr(nom, f)
    return SimConfig(**kw)


def _layout_key(cfg: SimConfig) -> tuple:
    # what rollout.simulate requires to be shared by configurations run together
    return (cfg.model_key(), cfg.cues, cfg.ts, cfg.clip, cfg.bound)


def _plan(study: Study) -> _Plan:
    from .table3 import NOMINAL_B_OFFSET

    runs, point_run, point_nom, nom_index = [], [], [], {}
    for cfg in study.configs:
        nom = _nominal_for(cfg)
        key = json.dumps(config_to_dict(nom), sort_keys=True, default=repr)
        if key not in nom_index:
            k = len(nom_index)
            runs.append(_Run(replace(nom, name=f"nominal{k}"), 0))
            runs.append(_Run(replace(nom, name=f"nominal{k}_B"), NOMINAL_B_OFFSET))
            nom_index[key] = (len(runs) - 2, len(runs) - 1)
        point_nom.append(nom_index[key])
        point_run.append(len(runs))
        runs.append(_Run(cfg, 0))
    gkeys, groups = {}, []
    for j, r in enumerate(runs):
        gk = _layout_key(r.cfg)
        if gk not in gkeys:
            gkeys[gk] = len(groups)
            groups.append([])
        groups[gkeys[gk]].append(j)
    n_seeds = study.seeds.size
    blocks, chunks = [], []
    for gi, g in enumerate(groups):
        nb = -(-len(g) // study.configs_per_chunk)
        K = -(-len(g) // nb)  # balanced blocks: at most nb - 1 padded slots
        bl = [tuple(g[i:i + K]) for i in range(0, len(g), K)]
        blocks.append(tuple(bl))
        for bi, b in enumerate(bl):
            padded = b + (b[-1],) * (K - len(b))
            for si, s0 in enumerate(range(0, n_seeds, study.seeds_per_chunk)):
                chunks.append(_Chunk(gi, bi, si, padded, len(b), s0, min(s0 + study.seeds_per_chunk, n_seeds)))
    return _Plan(tuple(runs), tuple(point_run), tuple(point_nom), tuple(tuple(g) for g in groups), tuple(blocks),
                 tuple(chunks))


# -- execution --------------------------------------------------------------------------
_CHUNK_FIELDS = ("C", "U", "alive", "env", "rms_err", "max_err", "diverge_step")


def _save_atomic_npz(path: Path, **arrays):
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=".", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        delay = os.environ.get("JAXFID_SWEEP_TEST_DELAY_S")  # tests only: widen the in-flight window
        if delay:
            time.sleep(float(delay))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_atomic(path: Path, text: str):
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=".", suffix=".part")
    with os.fdopen(fd, "w", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


def _run_chunk(study: Study, plan: _Plan, ch: _Chunk, path: Path):
    from .engine import simulate
    from ..estimate.stability import linear_verdict

    runs = [plan.runs[j] for j in ch.runs]
    seeds = [study.seeds[ch.s0:ch.s1] + r.seed_offset for r in runs]
    res = simulate([r.cfg for r in runs], seeds, dtype=study.dtype)
    n = ch.n_real
    arrays = {f: getattr(res, f)[:n] for f in _CHUNK_FIELDS}
    if ch.sblock == 0:
        lins = [linear_verdict(md) for md in res.models[:n]]
        arrays["lin_stable"] = np.array([v["stable"] for v in lins])
        arrays["lin_rho"] = np.array([v["spectral_radius"] for v in lins])
        arrays["lin_growth"] = np.array([v["growth_per_s"] for v in lins])
    arrays["study_hash"] = np.array(study.hash)
    arrays["runs"] = np.array(ch.runs[:n])
    _save_atomic_npz(path, **arrays)
    return res.timing


def _load_chunk(path: Path, study: Study):
    try:
        z = np.load(path)
        d = {k: z[k] for k in z.files}
    except Exception:
        return None  # unreadable: recompute (atomic writes make this a disk fault, not a crash)
    if str(d.get("study_hash")) != study.hash:
        raise ValueError(f"{path}: chunk of a different study (hash {d.get('study_hash')}, this study {study.hash}); "
                         f"use another --out directory")
    return d


def _chunk_done(path: Path, study: Study) -> bool:
    """A finished chunk of this study is on disk (refuses one of another study)."""
    if not path.is_file():
        return False
    try:
        with np.load(path) as z:
            h = str(z["study_hash"])
    except Exception:
        return False  # unreadable: recompute it
    if h != study.hash:
        raise ValueError(f"{path}: chunk of a different study (hash {h}, this study {study.hash}); "
                         f"use another --out directory")
    return True


def enable_devices(n: int | None) -> list:
    """Up to ``n`` JAX devices for chunk-parallel runs (on CPU: ``n`` host devices, which
    must be requested before JAX first runs anything)."""
    import jax

    if n and n > 1:
        try:
            jax.config.update("jax_num_cpu_devices", int(n))
        except RuntimeError:
            if len(jax.devices()) < n:
                print(f"jaxfid sweep: --devices {n}: JAX has started already with {len(jax.devices())} device(s); "
                      f"using those", file=sys.stderr)
    devs = jax.devices()
    return devs[:max(1, int(n or 1))]


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else (
        f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


def run_sweep(study, out_dir, *, devices: int | None = None, progress=None, log=None) -> dict:
    """Run (or continue) a study in ``out_dir`` and write its results.

    Parameters
    ----------
    study : path, raw dict or :class:`Study`
    out_dir : path
        Chunks go to ``out_dir/chunks``; results to ``results.csv``, ``results.npz``,
        ``study.toml`` and ``versions.json``.  A directory holding a different study is
        refused (ValueError).
    devices : int, optional
        Run chunks concurrently on this many JAX devices (one thread each).
    progress : callable(done, total), optional
        Called after each chunk (finished or found on disk).
    log : callable(str), optional
        Receives the progress line (chunks done, seeds per second, time left) and notes.

    Returns
    -------
    dict with ``paths``, ``rows``, ``timing`` and ``chunks`` (computed, skipped).
    """
    if not isinstance(study, Study):
        if isinstance(study, dict):
            study = resolve_study(study)
        else:
            study = resolve_study(load_study(study), where=str(study))
    out = Path(out_dir)
    p_study = out / "study.toml"
    cdir = out / "chunks"
    if p_study.exists():
        old = _read_hash(p_study)
        if old != study.hash:
            raise ValueError(f"{out} holds a different study (hash {old}; this study resolves to {study.hash}): "
                             f"the results would be mixed. Use another --out directory, or delete {out} to start over")
    elif cdir.is_dir() and any(cdir.iterdir()):
        raise ValueError(f"{out}/chunks holds chunk files but {p_study} is missing; refusing to mix studies. "
                         f"Use another --out directory, or delete {out}")
    out.mkdir(parents=True, exist_ok=True)
    cdir.mkdir(exist_ok=True)
    if not p_study.exists():
        _write_atomic(p_study, study_toml(study))
    for tmp in cdir.glob(".*.part"):  # left by a killed run: the chunk that was in flight
        tmp.unlink(missing_ok=True)
    plan = _plan(study)
    t0 = time.perf_counter()
    total = len(plan.chunks)
    todo = [ch for ch in plan.chunks if not _chunk_done(cdir / ch.fname, study)]
    skipped = total - len(todo)
    say = log or (lambda s: None)
    say(f"sweep {study.name!r}: {len(study.configs)} grid points x {study.seeds.size} seeds "
        f"({len(plan.runs) - len(study.configs)} nominal ensembles), {len(plan.groups)} layout group(s), "
        f"{total} chunks ({skipped} already done) in {out}")
    state = {"done": skipped, "traj": 0, "t_comp": 0.0}
    traj_left = sum(len(ch.runs) * (ch.s1 - ch.s0) for ch in todo)
    if progress and skipped:
        progress(skipped, total)

    def finished(ch, dt_chunk):
        nonlocal traj_left
        state["done"] += 1
        n = len(ch.runs) * (ch.s1 - ch.s0)
        state["traj"] += n
        traj_left -= n
        el = time.perf_counter() - t0
        rate = state["traj"] / el if el > 0 else float("nan")
        say(f"  chunks {state['done']}/{total} done, {rate:.1f} seeds/s (configuration-seeds), "
            f"{_fmt_s(el)} elapsed, ~{_fmt_s(traj_left / rate if rate > 0 else float('nan'))} left")
        if progress:
            progress(state["done"], total)

    devs = enable_devices(devices) if devices and devices > 1 else None
    if devs is None or len(devs) < 2 or len(todo) < 2:
        for ch in todo:
            t1 = time.perf_counter()
            _run_chunk(study, plan, ch, cdir / ch.fname)
            finished(ch, time.perf_counter() - t1)
    else:
        _run_parallel(study, plan, todo, cdir, devs, finished, say)
    t_chunks = time.perf_counter() - t0
    paths, rows = _write_outputs(study, plan, out)
    timing = {"wall_s": time.perf_counter() - t0, "chunks_s": t_chunks, "chunks_computed": len(todo),
              "chunks_skipped": skipped, "trajectories_computed": state["traj"]}
    from .table3 import versions

    doc = {"versions": versions(), "study_hash": study.hash, "last_run": timing}
    p_v = out / "versions.json"
    _write_atomic(p_v, json.dumps(doc, indent=1))
    paths.append(p_v)
    say(f"sweep {study.name!r}: done in {_fmt_s(timing['wall_s'])} ({len(todo)} chunks computed, {skipped} reused)")
    return {"paths": [p_study] + paths, "rows": rows, "timing": timing, "chunks": (len(todo), skipped),
            "study": study}


def _run_parallel(study, plan, todo, cdir, devs, finished, say):
    import queue
    import threading

    import jax

    q = queue.Queue()
    for ch in todo:
        q.put(ch)
    stop = threading.Event()
    errors, lock = [], threading.Lock()

    def worker(dev):
        while not stop.is_set():
            try:
                ch = q.get_nowait()
            except queue.Empty:
                return
            t1 = time.perf_counter()
            try:
                with jax.default_device(dev):
                    _run_chunk(study, plan, ch, cdir / ch.fname)
            except BaseException as exc:  # noqa: BLE001 - reported in the main thread
                errors.append(exc)
                stop.set()
                return
            with lock:
                finished(ch, time.perf_counter() - t1)

    say(f"  running chunks on {len(devs)} devices: {', '.join(str(d) for d in devs)}")
    threads = [threading.Thread(target=worker, args=(d,), daemon=True) for d in devs]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(0.2)
    except KeyboardInterrupt:
        stop.set()
        raise
    if errors:
        raise errors[0]


# -- outputs ----------------------------------------------------------------------------
class _Arrays:
    """Just what :func:`jaxfid.table3.summarize_configs` reads."""

    def __init__(self, configs, omega, data):
        self.configs = configs
        self.omega = omega
        self.C, self.U = data["C"], data["U"]
        self.alive, self.env, self.rms_err = data["alive"], data["env"], data["rms_err"]
        self.models = None


def _gather(study, plan, cdir, gi, bi) -> dict:
    """One block's runs over all seeds: ``{"index": {run: row}, "linear": [...], field:
    array (runs, seeds, ...)}``, filled chunk by chunk (one chunk in memory at a time, no
    concatenated copies); the DFTs in :func:`jaxfid.kernel.rollout.dft_store_dtype` of the whole
    study (complex64 for large ones: 8192 seeds x 16 runs fit in 2 GB)."""
    from .engine import dft_store_dtype

    chs = sorted((c for c in plan.chunks if c.group == gi and c.block == bi), key=lambda c: c.sblock)
    n_seeds = study.seeds.size
    cdt = dft_store_dtype(len(plan.runs), n_seeds, dtype=study.dtype)
    out = {}
    for c in chs:
        d = _load_chunk(cdir / c.fname, study)
        if d is None:
            raise ValueError(f"{cdir / c.fname}: chunk missing or unreadable; rerun the sweep")
        if not out:
            runs = [int(j) for j in d["runs"]]
            out["index"] = {j: k for k, j in enumerate(runs)}
            out["linear"] = [{"stable": bool(d["lin_stable"][k]), "spectral_radius": float(d["lin_rho"][k]),
                              "growth_per_s": float(d["lin_growth"][k])} for k in range(len(runs))]
            for f in _CHUNK_FIELDS:
                a = d[f]
                dt = cdt if f in ("C", "U") else a.dtype
                out[f] = np.empty((a.shape[0], n_seeds) + a.shape[2:], dt)
        for f in _CHUNK_FIELDS:
            out[f][:, c.s0:c.s1] = d[f]
        del d
    return out


def _cellp(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _write_outputs(study: Study, plan: _Plan, out: Path):
    from ..estimate.hqsf import METRIC_OMEGA, ensemble_hqsf, per_record_hqsf
    from .table3 import _cell, summarize_configs

    cdir = out / "chunks"
    om = np.asarray(METRIC_OMEGA)
    nf = om.size
    n_pts = len(study.configs)
    run_block = {}
    for gi, bl in enumerate(plan.blocks):
        for bi, b in enumerate(bl):
            for j in b:
                run_block[j] = (gi, bi)
    cache = {}

    def get(j):
        """(block arrays, row) of run ``j``; keeps the nominal blocks and the current one."""
        key = run_block[j]
        if key not in cache:
            for k in [k for k in cache if k not in nominal_blocks]:
                del cache[k]
            cache[key] = _gather(study, plan, cdir, *key)
        bd = cache[key]
        return bd, bd["index"][j]

    nominal_blocks = {run_block[j] for pair in plan.point_nominal for j in pair}
    summaries = [None] * n_pts
    hq = np.full((n_pts, 2, nf), np.nan)
    hq_nom = np.full((n_pts, 2, nf), np.nan)
    per_rec = np.full((n_pts, study.seeds.size, 2, nf), np.nan) if "hqsf_per_record" in study.keep else None
    # points grouped by (block, nominal pair): one summarize_configs call each
    todo = {}
    for i in range(n_pts):
        todo.setdefault((run_block[plan.point_run[i]], plan.point_nominal[i]), []).append(i)
    for (_, (jn, jb)), pts in todo.items():
        js = [plan.point_run[i] for i in pts] + [jn, jb]
        picks = [get(j) for j in js]
        # the DFTs as views into the block arrays (summarize_configs indexes them by run)
        data = {f: ([bd[f][k] for bd, k in picks] if f in ("C", "U") else np.stack([bd[f][k] for bd, k in picks]))
                for f in _CHUNK_FIELDS}
        arr = _Arrays([plan.runs[j].cfg for j in js], om, data)
        lin = [bd["linear"][k] for bd, k in picks]
        res = summarize_configs(arr, range(len(pts)), len(pts), len(pts) + 1, study.band, linear=lin)
        for k, (i, (s, h)) in enumerate(zip(pts, res)):
            summaries[i] = s
            if h is not None:
                hq[i] = h
            if per_rec is not None:
                per_rec[i] = per_record_hqsf(data["C"][k], data["U"][k])
        hq_nom[pts] = ensemble_hqsf(data["C"][-2], data["U"][-2], weights=data["alive"][-2], axis=0)
        del data, arr, picks
    names = study.names
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(("point",) + names + RESULT_COLUMNS)
    for i, (pt, s) in enumerate(zip(study.points, summaries)):
        w.writerow([str(i)] + [_cellp(v) for v in pt] + [_cell(s[c]) for c in RESULT_COLUMNS])
    p_csv = out / "results.csv"
    _write_atomic(p_csv, buf.getvalue())
    arrays = {"omega": om, "point": np.arange(n_pts), "parameter_names": np.array(names)}
    for k, n in enumerate(names):
        arrays[f"param_{n}"] = np.array([pt[k] for pt in study.points])
    for c in ("metric", "metric_roll", "metric_heave", "metric_mean", "metric_ci_low", "metric_ci_high",
              "unstable_fraction", "linear_spectral_radius", "linear_growth_per_s"):
        arrays[c] = np.array([np.nan if s[c] is None else float(s[c]) for s in summaries])
    arrays["linear_stable"] = np.array([bool(s["linear_stable"]) for s in summaries])
    arrays["stable"] = np.array([s["status"] == "stable" for s in summaries])
    if "hqsf" in study.keep:
        arrays["hqsf"] = hq
        arrays["hqsf_nominal"] = hq_nom
    if per_rec is not None:
        arrays["hqsf_per_record"] = per_rec
    p_npz = out / "results.npz"
    _save_npz_plain(p_npz, arrays)
    rows = [dict(zip(("point",) + names, (i,) + tuple(pt)), **s) for i, (pt, s) in
            enumerate(zip(study.points, summaries))]
    return [p_csv, p_npz], rows


def _save_npz_plain(path: Path, arrays: dict):
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=".", suffix=".part")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


# -- reading and plotting ------------------------------------------------------------------
def read_results(out_dir) -> tuple[Study, list[dict]]:
    """The study (re-resolved from ``DIR/study.toml``) and ``results.csv`` as dicts
    (numbers as float, empty cells as None)."""
    out = Path(out_dir)
    if not (out / "results.csv").is_file():
        raise ValueError(f"{out}: no results.csv; run `jaxfid sweep STUDY.toml --out {out}` first")
    study = resolve_study(load_study(out / "study.toml"), where=str(out / "study.toml"))
    rows = []
    with open(out / "results.csv", newline="") as f:
        for r in csv.DictReader(f):
            d = {}
            for k, v in r.items():
                if v == "":
                    d[k] = None
                elif v in ("true", "false"):
                    d[k] = v == "true"
                else:
                    try:
                        d[k] = float(v)
                    except ValueError:
                        d[k] = v
            rows.append(d)
    return study, rows


def mirror_comparison(rows, a: str = "del_m", b: str = "del_v") -> dict:
    """Visual leading motion (del_v < del_m) against its mirror (del_m and del_v swapped)
    over every mirrored pair of a del_m x del_v map.

    Returns counts: ``pairs``; ``visual_lead_better`` (stable where the mirror is
    unstable, or a lower ensemble metric when both are stable); ``motion_lead_better``;
    ``both_unstable``; and the mean metric difference (motion-leading minus
    visual-leading) over pairs stable on both sides.
    """
    by = {(r[a], r[b]): r for r in rows}
    out = {"pairs": 0, "visual_lead_better": 0, "motion_lead_better": 0, "both_unstable": 0, "ties": 0,
           "stable_pairs": 0, "mean_metric_gain": float("nan"), "mean_metric_mean_gain": float("nan"),
           "only_visual_lead_stable": 0, "only_motion_lead_stable": 0}
    gains, gains_m = [], []
    for (dm, dv), vis in by.items():
        if not dv < dm or (dv, dm) not in by:
            continue
        mot = by[(dv, dm)]  # motion leads: del_m < del_v
        out["pairs"] += 1
        sv, sm = vis["status"] == "stable", mot["status"] == "stable"
        if not sv and not sm:
            out["both_unstable"] += 1
        elif sv and not sm:
            out["visual_lead_better"] += 1
            out["only_visual_lead_stable"] += 1
        elif sm and not sv:
            out["motion_lead_better"] += 1
            out["only_motion_lead_stable"] += 1
        else:
            out["stable_pairs"] += 1
            d = mot["metric"] - vis["metric"]
            gains.append(d)
            if mot.get("metric_mean") is not None and vis.get("metric_mean") is not None:
                gains_m.append(mot["metric_mean"] - vis["metric_mean"])
            if d > 0:
                out["visual_lead_better"] += 1
            elif d < 0:
                out["motion_lead_better"] += 1
            else:
                out["ties"] += 1
    if gains:
        out["mean_metric_gain"] = float(np.mean(gains))
        out["min_metric_gain"] = float(np.min(gains))
        out["max_metric_gain"] = float(np.max(gains))
    if gains_m:
        out["mean_metric_mean_gain"] = float(np.mean(gains_m))
        out["metric_mean_visual_lead_better"] = int(np.sum(np.array(gains_m) > 0))
    return out


_LABELS = {"del_m": "motion delay $\\delta_m$ (s)", "del_v": "visual delay $\\delta_v$ (s)", "ts": "$t_s$ (s)",
           "dvar": "dvar (all channels)", "metric": "fidelity metric (ensemble HQSF)",
           "metric_mean": "fidelity metric (per record, mean)"}


def plot_study(out_dir, *, x: str | None = None, y: str | None = None, metric: str = "both", out=None,
               fix: dict | None = None, title: str | None = None) -> Path:
    """Heat map of the metric over two numeric swept parameters with the stability boundary
    (unstable fraction 0.5 contour; linear verdict: spectral radius 1 contour; unstable
    cells hatched), or, for one parameter, both metrics as lines with the per-record 95%
    band (one line per value of a categorical second parameter such as ``motion``).
    Further swept parameters are held at ``fix`` (default: their first value).
    Returns the PNG's path (default ``DIR/map.png`` or ``DIR/line.png``)."""
    import matplotlib

    if "MPLBACKEND" not in os.environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    study, rows = read_results(out_dir)
    names = list(study.names)
    metrics = {"both": ["metric", "metric_mean"], "metric": ["metric"], "metric_mean": ["metric_mean"]}.get(metric)
    if metrics is None:
        raise ValueError(f"plot: --metric must be 'metric', 'metric_mean' or 'both', got {metric!r}")
    for k, v in (("x", x), ("y", y)):
        if v is not None and v not in names:
            raise ValueError(f"plot: --{k} {v!r} is not a swept parameter of this study ({names})")
    fix = dict(fix or {})
    for k in fix:
        if k not in names:
            raise ValueError(f"plot: --fix {k}: not a swept parameter ({names})")
    pvals = dict(study.parameters)
    is_num = lambda n: all(_is_num(v) for v in pvals[n])
    series = None
    if study.grid == "zip" or len(names) == 1:
        two_d, x, y = False, x or names[0], None
    else:
        x = x or (y and next(n for n in names if n != y)) or names[0]
        y = y or next(n for n in names if n != x)
        two_d = is_num(x) and is_num(y)
        if not two_d:  # a categorical parameter (motion kind, a switch): one line per value
            if not is_num(x) and is_num(y):
                x, y = y, x
            series, y = y, None
    others = [n for n in names if n not in (x, y, series)] if study.grid == "full" else []
    fixed = {}
    for n in others:
        v = fix.get(n, pvals[n][0])
        fixed[n] = float(v) if _is_num(pvals[n][0]) and not isinstance(v, bool) else v
    sel = [r for r in rows if all(_same(r[n], v) for n, v in fixed.items())]
    if not sel:
        raise ValueError(f"plot: no grid points with {fixed}")
    sub = ", ".join(f"{n}={v}" for n, v in fixed.items())
    head = title or f"{study.name}" + (f" ({sub})" if sub else "")
    b = study.base
    swept = set(names)
    bits = []
    if "motion" not in swept:
        bits.append(f"{b.motion} motion")
    if not swept & {n for n in names if n.startswith("dvar")}:
        bits.append(f"dvar {b.dvar_pos:g}" + (f"/{b.dvar_rate:g}" if b.dvar_rate != b.dvar_pos else ""))
    for n, fmt in (("del_m", "del_m {:g} s"), ("del_v", "del_v {:g} s"), ("ts", "ts {:g} s"),
                   ("duration", "{:g} s runs")):
        if n not in swept:
            bits.append(fmt.format(getattr(b, n)))
    bits.append(f"{study.seeds.size} seeds")
    if not title:
        head += " — " + ", ".join(bits)
    outp = Path(out) if out else Path(out_dir) / ("map.png" if two_d else "line.png")
    if two_d:
        xs = sorted({r[x] for r in sel}, key=_sortkey)
        ys = sorted({r[y] for r in sel}, key=_sortkey)
        grid = {(r[x], r[y]): r for r in sel}
        Z = lambda c: np.array([[_num(grid.get((xv, yv), {}).get(c)) for xv in xs] for yv in ys])
        fig, axs = plt.subplots(1, len(metrics), figsize=(6.4 * len(metrics), 6.0), squeeze=False)
        numeric = all(isinstance(v, float) for v in xs + ys)
        for ax, m in zip(axs[0], metrics):
            vmax = np.nanmax(Z(m)) if np.isfinite(Z(m)).any() else 1.0
            Xc = np.array(xs, float) if numeric else np.arange(len(xs), dtype=float)
            Yc = np.array(ys, float) if numeric else np.arange(len(ys), dtype=float)
            ax.set_facecolor("0.82")
            pc = ax.pcolormesh(Xc, Yc, np.ma.masked_invalid(Z(m)), shading="nearest", cmap="viridis", vmin=0,
                               vmax=vmax)
            fig.colorbar(pc, ax=ax, label=_LABELS.get(m, m))
            dx = np.diff(Xc).min() if Xc.size > 1 else 1.0
            dy = np.diff(Yc).min() if Yc.size > 1 else 1.0
            St = [[grid.get((xv, yv), {}).get("status") for xv in xs] for yv in ys]
            for iy, yv in enumerate(Yc):
                for ix, xv in enumerate(Xc):
                    val = Z(m)[iy, ix]
                    if St[iy][ix] == "unstable":
                        ax.add_patch(Rectangle((xv - dx / 2, yv - dy / 2), dx, dy, fill=False, hatch="///",
                                               color="0.45", lw=0))
                    elif np.isfinite(val) and len(xs) * len(ys) <= 225:
                        ax.text(xv, yv, f"{val:.2f}", ha="center", va="center", fontsize=6,
                                color="w" if val < 0.6 * vmax else "k")
            if Xc.size > 1 and Yc.size > 1:
                uf = Z("unstable_fraction")
                if np.nanmin(uf) < 0.5 < np.nanmax(uf):
                    ax.contour(Xc, Yc, uf, levels=[0.5], colors="r", linewidths=2)
                rho = Z("linear_spectral_radius")
                if np.nanmin(rho) < 1.0 < np.nanmax(rho):
                    ax.contour(Xc, Yc, rho, levels=[1.0], colors="k", linewidths=1.6, linestyles="--")
            ax.plot([], [], "r-", lw=2, label="unstable fraction = 0.5")
            ax.plot([], [], "k--", lw=1.6, label="linear verdict: spectral radius = 1")
            ax.add_patch(Rectangle((0, 0), 0, 0, fill=False, hatch="///", color="0.45", label="status unstable"))
            if {x, y} == {"del_m", "del_v"} and numeric:
                lo, hi = max(Xc.min(), Yc.min()), min(Xc.max(), Yc.max())
                ax.plot([lo, hi], [lo, hi], color="tab:orange", ls=":", lw=1.5, label="$\\delta_m = \\delta_v$")
                _mark_table3(ax, study, x, y, (Xc.min() - dx / 2, Xc.max() + dx / 2),
                             (Yc.min() - dy / 2, Yc.max() + dy / 2))
            ax.set_xlim(Xc.min() - dx / 2, Xc.max() + dx / 2)
            ax.set_ylim(Yc.min() - dy / 2, Yc.max() + dy / 2)
            if not numeric:
                ax.set_xticks(Xc, [str(v) for v in xs])
                ax.set_yticks(Yc, [str(v) for v in ys])
            ax.set(xlabel=_LABELS.get(x, x), ylabel=_LABELS.get(y, y), title=_LABELS.get(m, m))
        h, lab = axs[0][0].get_legend_handles_labels()
        fig.legend(h, lab, loc="lower center", ncol=min(5, len(h)), fontsize=8, frameon=False)
        fig.suptitle(head, fontsize=10)
    else:
        fig, ax = plt.subplots(figsize=(7.5, 4.8))
        groups = [(None, sel)] if series is None else \
            [(sv, [r for r in sel if _same(r[series], sv)]) for sv in pvals[series]]
        xv_all = sorted({r[x] for r in sel}, key=_sortkey)
        numeric = all(isinstance(v, float) for v in xv_all)
        pos = {v: (float(v) if numeric else float(i)) for i, v in enumerate(xv_all)}
        for k, (sv, part) in enumerate(groups):
            part = sorted(part, key=lambda r: _sortkey(r[x]))
            if not part:
                continue
            X = np.array([pos[r[x]] for r in part])
            tag = "" if series is None else f" ({series} = {sv})"
            c_m, c_mm = (f"C{2 * k}", f"C{2 * k + 1}") if series is not None else ("C0", "C1")
            if "metric_mean" in metrics:
                lo = np.array([_num(r["metric_ci_low"]) for r in part])
                hi = np.array([_num(r["metric_ci_high"]) for r in part])
                ax.fill_between(X, lo, hi, color=c_mm, alpha=0.22, lw=0)
                ax.plot(X, [_num(r["metric_mean"]) for r in part], "o-", color=c_mm,
                        label=f"per record, mean, 95% band{tag}")
            if "metric" in metrics:
                ax.plot(X, [_num(r["metric"]) for r in part], "s--", color=c_m, label=f"ensemble HQSF{tag}")
            uns = [pos[r[x]] for r in part if r["status"] == "unstable"]
            if uns:
                ax.plot(uns, np.zeros(len(uns)), "X", color="r", ms=9, clip_on=False,
                        label="unstable" if k == 0 or series is None else None)
        ax.axhline(_num(sel[0]["noise_floor"]), color="0.4", ls=":", lw=1, label="noise floor (ensemble)")
        ax.axhline(_num(sel[0]["noise_floor_mean"]), color="0.4", ls="-.", lw=1, label="noise floor (per record)")
        if not numeric:
            ax.set_xticks(list(pos.values()), [str(v) for v in xv_all])
        ax.set(xlabel=_LABELS.get(x, x), ylabel="fidelity metric", title=head)
        ax.title.set_fontsize(9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout(rect=(0, 0.06, 1, 1) if two_d else (0, 0, 1, 1))
    outp.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(outp, dpi=130)
    plt.close(fig)
    return outp


def _mark_table3(ax, study, x, y, xlim, ylim):
    from ..config import PAPER_METRIC

    b = study.base
    for n, (motion, dp, dr, ts, dm, dv) in TABLE3.items():
        if n == "nominal" or motion != b.motion or abs(ts - b.ts) > 1e-12 or (dp, dr) != (b.dvar_pos, b.dvar_rate):
            continue
        pt = {"del_m": dm, "del_v": dv}
        if not (xlim[0] <= pt[x] <= xlim[1] and ylim[0] <= pt[y] <= ylim[1]):
            continue
        pm = PAPER_METRIC[n]
        ax.plot(pt[x], pt[y], marker="o", ms=7, mfc="none", mec="m", mew=1.5)
        ax.annotate(f"{n}: {'U' if pm is None else pm:}", (pt[x], pt[y]), xytext=(5, 5), textcoords="offset points",
                    fontsize=6.5, color="m", bbox=dict(boxstyle="round,pad=0.1", fc="w", ec="none", alpha=0.75))
    ax.plot([], [], "o", mfc="none", mec="m", label="Table 3 (paper: metric / U = unstable)")


def _num(v):
    return np.nan if v is None or isinstance(v, str) else float(v)


def _same(a, b):
    return abs(a - b) <= 1e-12 * max(1.0, abs(b)) if isinstance(a, float) and isinstance(b, float) else a == b


def _sortkey(v):
    return (0, v, "") if isinstance(v, float) else (1, 0.0, str(v))


def _step(X):
    return float(np.diff(X).min()) if X.size > 1 else 1.0


# -- figures --------------------------------------------------------------------------------
_EXAMPLES = {"delays": ("experiments/study_delays.toml", "sweep_delm_delv"),
             "dvar": ("experiments/study_dvar.toml", "sweep_dvar")}


def _example_raw(key: str) -> dict:
    p = Path(__file__).resolve().parents[1] / _EXAMPLES[key][0]
    if p.is_file():
        return load_study(p)
    # the example studies' content, for an installed package without experiments/
    if key == "delays":
        return {"name": "delays", "base": "1", "grid": "full", "seeds": 128,
                "parameters": {"del_m": {"start": 0.0, "stop": 0.15, "step": 0.015},
                               "del_v": {"start": 0.0, "stop": 0.15, "step": 0.015}}}
    return {"name": "dvar", "base": {"base": "1"}, "grid": "full", "seeds": 64,
            "parameters": {"motion": ["large", "small"], "dvar": [0.0, 0.05, 0.1, 0.15, 0.25, 0.35, 0.5]},
            "outputs": {"keep": ["hqsf", "hqsf_per_record"]}}


def sweep_figures(out_dir, *, quick: bool = False, progress=None, run_dir=None, log=None) -> list[Path]:
    """The sweep figures: the del_m x del_v map (``fig_sweep_delm_delv.png``, from
    ``experiments/study_delays.toml``) and the dvar line (``fig_sweep_dvar.png``, from
    ``experiments/study_dvar.toml``).

    ``quick``: delays on a 4 x 4 grid (0-0.15 s in steps of 0.05 s), dvar at 3 values,
    2 seeds, 8 s runs, in a temporary directory.  Otherwise the studies as written,
    resumable in ``run_dir`` (default ``results/``: ``sweep_delm_delv``, ``sweep_dvar``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, fname in (("delays", "fig_sweep_delm_delv.png"), ("dvar", "fig_sweep_dvar.png")):
        raw = _example_raw(key)
        png = out_dir / fname
        if quick:
            raw = dict(raw)
            if key == "delays":
                raw["parameters"] = {k: {"start": 0.0, "stop": 0.15, "step": 0.05} for k in ("del_m", "del_v")}
            else:
                raw["parameters"] = {"motion": ["large", "small"], "dvar": [0.0, 0.1, 0.25]}
            raw["seeds"] = 2
            raw["base"] = {"base": "1", "duration": 8.0}
            raw["outputs"] = {}
            raw["run"] = {}
            with tempfile.TemporaryDirectory() as td:
                run_sweep(raw, td, progress=progress, log=log)
                plot_study(td, out=png, title=f"{raw['name']} (quick: 2 seeds, 8 s runs)")
        else:
            rd = Path(run_dir) / key if run_dir else Path("results") / _EXAMPLES[key][1]
            run_sweep(resolve_study(raw, where=_EXAMPLES[key][0]), rd, progress=progress, log=log)
            plot_study(rd, out=png)
        paths.append(png)
    return paths


# -- command line ---------------------------------------------------------------------------
def cmd_sweep(args) -> int:
    log = lambda s: print(s, file=sys.stderr, flush=True)
    if args.devices and args.devices > 1:
        enable_devices(args.devices)  # before JAX runs anything
    try:
        res = run_sweep(args.study, args.out, devices=args.devices, log=log)
    except KeyboardInterrupt:
        print(f"jaxfid sweep: interrupted; finished chunks are kept in {Path(args.out) / 'chunks'}. "
              f"Rerun the same command to continue.", file=sys.stderr)
        return 130
    for p in res["paths"]:
        print(f"wrote {p}")
    rows = res["rows"]
    n_st = sum(r["status"] == "stable" for r in rows)
    print(f"{len(rows)} grid points: {n_st} stable, {len(rows) - n_st} unstable; "
          f"{res['chunks'][0]} chunks computed, {res['chunks'][1]} reused; wall {res['timing']['wall_s']:.1f} s")
    return 0


def cmd_plot(args) -> int:
    fix = {}
    for item in args.fix or []:
        if "=" not in item:
            raise ValueError(f"plot: --fix expects NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            fix[k] = float(v)
        except ValueError:
            fix[k] = v
    p = plot_study(args.dir, x=args.x, y=args.y, metric=args.metric, out=args.out, fix=fix)
    print(f"wrote {p}")
    study, rows = read_results(args.dir)
    if {"del_m", "del_v"} <= set(study.names):
        mc = mirror_comparison(rows)
        if mc["pairs"]:
            print(f"visual leading motion vs its mirror (del_m <-> del_v), {mc['pairs']} pairs: visual-lead better "
                  f"in {mc['visual_lead_better']}, motion-lead better in {mc['motion_lead_better']}, both unstable "
                  f"in {mc['both_unstable']}; only the visual-lead side stable in {mc['only_visual_lead_stable']}, "
                  f"only the motion-lead side in {mc['only_motion_lead_stable']}; mean metric gain over "
                  f"{mc['stable_pairs']} pairs stable on both sides (motion-lead minus visual-lead): ensemble "
                  f"metric {mc['mean_metric_gain']:+.3f}, per-record metric_mean {mc['mean_metric_mean_gain']:+.3f}")
    return 0


def register_cli(subparsers) -> None:
    """Add ``sweep`` and ``plot`` to the ``jaxfid`` command line."""
    p = subparsers.add_parser("sweep", help="run (or continue) a parameter study defined in a TOML file",
                              description="Run a study: a grid of configurations x seeds, in resumable chunks. "
                                          "See docs/sweeps.md.")
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", required=True, help="output directory (rerun with the same one to continue)")
    p.add_argument("--devices", type=int, default=0, help="run chunks on N JAX devices (CPU: N host devices)")
    p.set_defaults(func=cmd_sweep)
    p = subparsers.add_parser("plot", help="map (two parameters) or line (one) of a finished sweep")
    p.add_argument("dir", help="a sweep's output directory")
    p.add_argument("--x", default=None, help="parameter on the x axis (default: the first swept)")
    p.add_argument("--y", default=None, help="parameter on the y axis (default: the second swept)")
    p.add_argument("--metric", choices=("both", "metric", "metric_mean"), default="both")
    p.add_argument("--fix", action="append", metavar="NAME=VALUE", help="value of a further swept parameter")
    p.add_argument("--out", default=None, help="PNG path (default DIR/map.png or DIR/line.png)")
    p.set_defaults(func=cmd_plot)
