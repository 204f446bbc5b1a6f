"""Issue 14, model/config/estimate items: bounded stability check (1), short runs and small
seed counts (5), named configuration errors (9), configuration round trips (11)."""

import dataclasses
import json
import math
import tracemalloc
import warnings

import numpy as np
import pytest
import scipy.optimize
import scipy.stats

from jaxfid.config import (DT_RANGE, MAX_DELAY_S, MAX_DURATION_S, MAX_HOLD_S, PADE_ORDER_RANGE, TABLE3, SimConfig,
                           config_from_dict, config_to_dict, config_to_toml, load_config, table3_config)
from jaxfid.discrete import build_discrete
from jaxfid.estimate.metric import (MIN_SEEDS_FOR_INTERVAL, RECT_3DB_BINS, ResolutionWarning, bootstrap_ci,
                                    bootstrap_coverage, check_duration, min_duration)
from jaxfid.estimate.stability import (DENSE_MAX_STATES, linear_verdict, state_count, step_maps, step_maps_sparse)


# -- item 1: stability check bounded, delays bounded -------------------------------------------

def test_arpack_agrees_with_dense_on_every_table3_configuration():
    """Forced iterative path (ARPACK on the period map as an operator) against the dense
    LAPACK eigenvalues of the formed period map, every Table 3 configuration: spectral
    radius to 1e-9 relative, the same verdict; the sparse one-step maps equal the dense
    ones exactly.  Table 3 itself uses the dense path (every configuration is below
    DENSE_MAX_STATES)."""
    unstable = set()
    for name in TABLE3:
        md = build_discrete(table3_config(name))
        for sample in (False, True):
            np.testing.assert_array_equal(step_maps_sparse(md, sample).toarray(), step_maps(md, sample)[0])
        d = linear_verdict(md, method="dense")
        a = linear_verdict(md, method="iterative")
        assert linear_verdict(md)["method"] == "dense" and d["states"] <= DENSE_MAX_STATES
        assert a["method"] == "iterative" and a["states"] == d["states"] == state_count(md)
        assert abs(a["spectral_radius"] - d["spectral_radius"]) <= 1e-9 * d["spectral_radius"], name
        assert a["stable"] == d["stable"], name
        if not a["stable"]:
            unstable.add(name)
    assert unstable == {"9", "11", "13"}  # the paper's pattern [P]


def test_longest_allowed_delay_verdict_in_seconds_and_bounded_memory():
    """The longest allowed delays (del_v = del_m = MAX_DELAY_S) at the finest allowed dt:
    8431 states, whose dense period map alone would take 570 MB (and the dense
    eigenproblem ~ 10 n^3 = 6e12 flops).  The iterative verdict finishes (in seconds on a quiet
    machine; not timed here) with a Python-heap peak (tracemalloc, numpy included) under 100 MB.  At dt = 0.005 (1141
    states, just above DENSE_MAX_STATES) it agrees with the dense eigenvalues."""
    cfg = table3_config("1", del_v=MAX_DELAY_S, del_m=MAX_DELAY_S, dt=DT_RANGE[0])
    md = build_discrete(cfg)
    nz = state_count(md)
    assert nz > 8000
    tracemalloc.start()
    v = linear_verdict(md)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert v["method"] == "iterative" and np.isfinite(v["spectral_radius"])
    # no wall-clock limit (issue 27 item 8: its speed depends on the machine's load); the
    # memory bound is what shows the dense period map was never formed
    assert peak < 100e6, peak
    md1 = build_discrete(table3_config("1", del_v=1.0))
    a = linear_verdict(md1)
    assert a["method"] == "iterative" and a["states"] > DENSE_MAX_STATES
    d = linear_verdict(md1, method="dense")
    assert abs(a["spectral_radius"] - d["spectral_radius"]) <= 1e-9 * d["spectral_radius"]
    assert a["stable"] == d["stable"]


def test_delay_typed_in_milliseconds_is_refused_by_the_cli(tmp_path, capsys):
    """The issue's command with ``del_v = 80`` (milliseconds meant): refused before any
    simulation, naming del_v and the allowed range (0..MAX_DELAY_S)."""
    from jaxfid.cli import main

    c = tmp_path / "c.toml"
    c.write_text('base="1"\ndel_v=80\n')
    assert main(["simulate", "--config", str(c), "--seeds", "2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "del_v = 80.0 s" in err and f"<= {MAX_DELAY_S:g} s" in err and ">= 0 s" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("kw, match", [
    (dict(del_v=80.0), r"del_v = 80.0 s .*>= 0 s and <= 1 s \(MAX_DELAY_S"),
    (dict(del_m=1.005), r"del_m .*<= 1 s"),
    (dict(tau0=1.5), r"tau0 .*>= 0.005 s and <= 1 s"),
    (dict(duration=0.1, del_v=0.2), r"del_v .*no longer than the run, duration = 0.1 s"),
    (dict(duration=0.1), r"tau0 .*no longer than the run"),  # tau0 = 0.2 s > 0.1 s run
    (dict(ts=0.6), r"ts .*<= 0.5 s \(MAX_HOLD_S"),
    (dict(ts=0.0), r"ts .*>= 0.005 s"),
    (dict(duration=601.0), r"duration .*<= 600 s \(MAX_DURATION_S"),
    (dict(dt=0.05), r"dt .*DT_RANGE"),
    (dict(dt=1e-4), r"dt .*DT_RANGE"),
    (dict(lead_in=6.0), r"lead_in .*MAX_LEAD_IN_S"),
])
def test_timing_fields_out_of_range_are_refused_naming_the_field(kw, match):
    """Each bound [R] of docs/model.md ("Allowed ranges") refuses with the field's name and
    its range."""
    with pytest.raises(ValueError, match=match):
        SimConfig(**kw)


def test_bounds_admit_every_table3_configuration_and_the_longest_delay():
    """The bounds leave Table 3 (delays up to 0.125 s, ts 0.06 s, 60 s) and the limits
    themselves valid."""
    for n in TABLE3:
        table3_config(n)
    SimConfig(del_v=MAX_DELAY_S, del_m=MAX_DELAY_S, tau0=MAX_DELAY_S, ts=MAX_HOLD_S, duration=MAX_DURATION_S)
    assert MAX_DELAY_S >= 8 * max(v[5] for v in TABLE3.values())


# -- item 5: short runs, few seeds --------------------------------------------------------------

def test_min_duration_criterion_and_60s_default_passes():
    """RECT_3DB_BINS against the root of sin(a)/a = 1/sqrt(2) (scipy brentq) and against a
    measured -3 dB width of a rectangular record's DFT magnitude (numpy, 60 s at 5 ms);
    min_duration(0.1 rad/s) = 55.7 s, so 60 s passes and 0.05 s warns naming 55.7 s."""
    a = scipy.optimize.brentq(lambda a: np.sin(a) / a - 1 / np.sqrt(2), 0.1, 3.0)
    assert abs(RECT_3DB_BINS - 4 * a / (2 * np.pi)) < 1e-12
    T, dt = 60.0, 0.005
    t = np.arange(int(T / dt)) * dt
    w = np.linspace(0.0, 0.06, 601)  # the -3 dB half width, 0.046 rad/s, lies inside
    mag = np.abs(np.exp(-1j * np.outer(w, t)).sum(axis=1)) * dt / T  # 1 at 0 rad/s
    k = np.argmax(mag < 1 / np.sqrt(2))  # first crossing of -3 dB, interpolated
    half = np.interp(1 / np.sqrt(2), [mag[k], mag[k - 1]], [w[k], w[k - 1]])
    assert abs(2 * half / (RECT_3DB_BINS * 2 * np.pi / T) - 1) < 1e-3
    assert abs(min_duration() - 55.66) < 0.01 and min_duration((0.2, 10.0)) == pytest.approx(min_duration() / 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_duration(SimConfig().duration)
    with pytest.warns(ResolutionWarning, match=r"duration = 0.05 s .*duration >= 55.7 s"):
        assert not check_duration(0.05)
    with pytest.raises(ValueError, match=r"duration >= 55.7 s"):
        check_duration(30.0, strict=True)


def test_no_interval_below_min_seeds_and_the_min_is_justified():
    """MIN_SEEDS_FOR_INTERVAL <= 16, chosen as the smallest n whose percentile-bootstrap
    coverage (scipy.stats t and normal) is >= 90% at a nominal 95%; a Monte Carlo of
    bootstrap_ci itself on normal samples of that size covers the true mean about that often;
    two draws give no interval."""
    n = MIN_SEEDS_FOR_INTERVAL
    assert 2 < n <= 16
    assert bootstrap_coverage(n) >= 0.90 > bootstrap_coverage(n - 1)
    assert bootstrap_ci([0.3, 0.5]) == (None, None)
    assert bootstrap_ci(np.r_[np.arange(n - 1.0), np.nan]) == (None, None)  # NaN (diverged) seeds do not count
    lo, hi = bootstrap_ci(np.arange(float(n)))
    assert lo < (n - 1) / 2 < hi
    rng = np.random.default_rng(7)
    hits = [lo <= 0.0 <= hi for lo, hi in (bootstrap_ci(rng.standard_normal(n), n_boot=1000, seed=k)
                                           for k in range(400))]
    assert abs(np.mean(hits) - bootstrap_coverage(n)) < 0.05, np.mean(hits)


# -- item 9: named errors ---------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("pade_order = 2.5\n", r"pade_order must be an integer in 1\.\.6"),
    ("pade_order = -2\n", r"pade_order must be an integer in 1\.\.6.*-2"),
    ("pade_order = 8\n", r"pade_order must be an integer in 1\.\.6"),
    ("pade_order = true\n", r"pade_order: expected a number"),
    ('[motion_overrides]\nroll = 3\n', r"motion_overrides\.roll: expected a shorthand string"),
    ("motion_overrides = 3\n", r"motion_overrides: expected a table"),
    ("cues = 1\n", r"cues: expected true/false"),
    ("duration = true\n", r"duration: expected a number"),
    ("dvar_pos = true\n", r"dvar\[phi_e\] must be a finite number"),
    ("dvar = [0.1, 0.1, true, 0.1, 0.1]\n", r"dvar\[ydot_e\] must be a finite number"),
    ("growth_window = 0.0\n", r"growth_window must be in \(0, 1\]"),
    ("w_f = -10.0\n", r"w_f must be > 0"),
    ("growth_start = -1.0\n", r"growth_start must be >= 0"),
    ("name = 3\n", r"name: expected a string"),
])
def test_toml_errors_name_the_key_and_range(tmp_path, text, match):
    """The issue's cases (pade_order 2.5 / -2, an improper motion override) and the same
    class for other fields: ValueError naming the file and the key path, never a TypeError
    from deep inside the model."""
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=match) as exc:
        load_config(str(p))
    assert str(p) in str(exc.value)


def test_every_numeric_field_refuses_bools_strings_and_nonfinite_values():
    """SimConfig directly (what sweeps build): each int/float field refuses True, a string
    and NaN with its own name; the bool fields refuse 1."""
    base = SimConfig()
    for f in dataclasses.fields(SimConfig):
        v = getattr(base, f.name)
        if isinstance(v, bool):
            bad = [1, "yes"]
        elif isinstance(v, (int, float)):
            bad = [True, "1", float("nan")]
        else:
            continue
        for b in bad:
            with pytest.raises(ValueError, match=f.name):
                dataclasses.replace(base, **{f.name: b})


@pytest.mark.parametrize("text, match", [
    ('[motion_overrides]\nroll = "(1)^3"\n', r"motion_overrides\.roll: '\(1\)\^3' is not proper"),
    ('[motion_overrides]\nroll = "0.4(0)^2/[0.707"\n', r"motion_overrides\.roll"),
])
def test_bad_override_is_refused_before_the_run_naming_file_and_key(tmp_path, capsys, text, match):
    """An improper or malformed W(s) in a configuration file is refused by `jaxfid
    simulate` before anything runs (the model reads the shorthand: config imports no model
    code), naming the file and motion_overrides.<axis>; nothing is written."""
    import re

    from jaxfid.cli import main

    p = tmp_path / "c.toml"
    p.write_text('motion = "large"\n' + text)
    assert main(["simulate", "--config", str(p), "--seeds", "2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err) and str(p) in err, err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_improper_override_is_refused_by_the_model():
    """An improper W(s) (numerator degree above denominator's) is refused by the model's
    motion_filter and check_overrides, naming motion_overrides.<axis>; proper and biproper
    ones pass (Table 1's (0)^2/[zeta,w] and "1")."""
    from jaxfid.task.motion import check_overrides, motion_filter
    from jaxfid.task.schema import load_task

    task = load_task("bo105_hover")
    with pytest.raises(ValueError, match=r"motion_overrides\.lateral: .*not proper"):
        motion_filter(task, "large", "lateral", {"lateral": "(0)^3/[0.7,0.5]"})
    with pytest.raises(ValueError, match=r"f\.toml: motion_overrides\.roll: .*not proper"):
        check_overrides(task, "large", (("roll", "(1)^3"),), where="f.toml")
    check_overrides(task, "large", (("roll", "1"), ("vertical", "0.8(0)^2/[0.707,0.3]")))


# -- item 11: round trips ---------------------------------------------------------------------

def _round_trip_configs():
    yield from (table3_config(n) for n in TABLE3)
    yield table3_config("3", motion_overrides=(("roll", "0.4(0)^2/[0.707,0.6]"), ("vertical", "0.5(0)^2/[0.707,0.3]")),
                        dvar=(0.1, 0.2, 0.3, 0.4, 0.5), pade_order=3, noise=False, duration=30.0, name="custom x")


def test_config_round_trips_through_dict_json_toml_and_summary(tmp_path):
    """Every Table 3 configuration and one with motion overrides: config_to_dict -> JSON ->
    config_from_dict, config_to_toml -> load_config, and a summary.json-like file (the
    ``config`` entry, as ``jaxfid simulate`` writes it) -> load_config give back an equal
    SimConfig (dataclass equality: every field)."""
    for cfg in _round_trip_configs():
        d = json.loads(json.dumps(config_to_dict(cfg), default=float))
        assert config_from_dict(d) == cfg
        p = tmp_path / "c.toml"
        p.write_text(config_to_toml(cfg))
        assert load_config(str(p)) == cfg
        s = tmp_path / "summary.json"
        s.write_text(json.dumps({"config": config_to_dict(cfg), "seeds": [0, 1], "status": "stable"}, default=float))
        assert load_config(str(s)) == cfg
        j = tmp_path / "plain.json"
        j.write_text(json.dumps(config_to_dict(cfg)))
        assert load_config(str(j)) == cfg
    bad = tmp_path / "t3.json"
    bad.write_text(json.dumps({"configs": {"1": config_to_dict(table3_config("1")),
                                           "2": config_to_dict(table3_config("2"))}}))
    with pytest.raises(ValueError, match="several configurations"):
        load_config(str(bad))


def test_simulate_summary_feeds_back_in(tmp_path):
    """`jaxfid simulate --config c.toml` (motion overrides, 1 s) writes summary.json whose
    ``config`` entry, read back by load_config (and by simulate --config itself), is the
    same configuration."""
    from jaxfid.cli import main

    c = tmp_path / "c.toml"
    c.write_text('base = "1"\nduration = 1.0\n[motion_overrides]\nroll = "0.4(0)^2/[0.707,0.6]"\n')
    cfg = load_config(str(c))
    assert main(["simulate", "--config", str(c), "--seeds", "2", "--out", str(tmp_path / "o")]) == 0
    back = load_config(str(tmp_path / "o" / "summary.json"))
    assert back == cfg and dict(back.motion_overrides)["roll"] == "0.4(0)^2/[0.707,0.6]"
