"""The fast kernel against its readable reference (``jaxfid.kernel.reference``), and the
cues inside the multiaxis loop against the standalone visual cue model.

Agreement is stated as: every float reduction equal to 1e-12 relative to its *scale*,
the largest |value| of that quantity over the seeds -- per signal for the DFTs (phi_c,
hdot_c, u_m_roll, u_m_heave: over frequencies, Re and Im), per axis for sse and maxerr
(y, h), over the whole array for peak and env -- and ``alive``, ``diverge_step`` exactly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfid.config import CHANNELS, METRIC_OMEGA, table3_config
from jaxfid.discrete import OUT_SIGNALS, cue_record_signals, prepare
from jaxfid.kernel import reference as R
from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs
from jaxfid.model import visual_cue as vc

TOL = 1e-12
#: per-quantity axes the scale is taken over (the others: one scale per index)
_SCALE_AXES = {"dft": (0, 1, 3, 4), "sse": (0, 1), "maxerr": (0, 1), "peak": None, "env": None}


def _problem(cfg, n_seeds, *, records=False, tile=None):
    prob = prepare([cfg])
    sys = jax.tree_util.tree_map(jnp.asarray, prob.system)
    inp = shared_inputs(prob.commands, cfg.dt, prob.layout.period)
    keys = seed_keys(np.arange(n_seeds), prob.layout.hold_channels)[None]
    st = kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip,
                       records=records, cue_records=records, tile=tile)
    return prob, st, sys, keys, inp


def _mismatch(fast, ref) -> dict:
    """Largest difference of each float reduction relative to its scale (module docstring)."""
    out = {}
    for f, axes in _SCALE_AXES.items():
        a, b = np.asarray(getattr(fast, f)), np.asarray(getattr(ref, f))
        assert a.shape == b.shape, (f, a.shape, b.shape)
        scale = np.max(np.abs(b), axis=axes, keepdims=axes is not None)
        d = np.abs(a - b)
        out[f] = float(np.max(np.where(scale > 0, d / np.where(scale > 0, scale, 1.0), np.where(d > 0, np.inf, 0.0))))
    return out


def _assert_agree(fast, ref):
    assert np.array_equal(np.asarray(fast.alive), np.asarray(ref.alive))
    assert np.array_equal(np.asarray(fast.diverge_step), np.asarray(ref.diverge_step))
    rel = _mismatch(fast, ref)
    assert max(rel.values()) < TOL, rel
    return rel


CASES = {
    # large motion, every delay 10 steps; tiles of 2 seeds (the fast kernel's tiled path)
    "1": (table3_config("1", duration=3.0), 2),
    # static motion (another motion system, 0-step motion lines), unstable in Table 3 but
    # slowly: its bound is lowered between the seeds' peaks (101-107 over 25 s) to have
    # some seeds diverge, in different periods, and some not
    "13": (table3_config("13", duration=25.0, bound=103.0), None),
    # del_v = 0.3 s: grows until it leaves the default bound (1e4), at 24-28 s (the loop
    # of tests/test_rollout.py::test_diverging_configuration_is_flagged_and_isolated)
    "1, del_v 0.3": (table3_config("1", duration=28.0, del_v=0.3, name="diverging"), None),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fast_kernel_equals_reference(case):
    """The blocked fast kernel (step blocks, group windows, factored DFT, tiles) and the
    per-step reference give the same reductions (the module docstring's tolerance) for
    Table 3 configurations 1 (4 seeds in tiles of 2) and 13 and a diverging variant (6
    seeds); for 13 and the variant the divergence flags and steps are exercised (seeds
    diverge in different periods; for 13 some do not)."""
    cfg, tile = CASES[case]
    _, st, sys, keys, inp = _problem(cfg, 6 if tile is None else 4, tile=tile)
    fast, _ = rollout(st, sys, keys, inp)
    ref, _ = R.rollout_reference(st, sys, keys, inp)
    _assert_agree(fast, ref)
    alive = np.asarray(ref.alive)
    if case == "1":
        assert alive.all()
    else:
        assert not alive.all(), case
        dstep = np.asarray(ref.diverge_step)[~alive]
        assert np.all(dstep % cfg.n_hold == 0) and np.all(dstep > 0)
        assert np.all(np.asarray(ref.dft)[~alive] == 0) and np.all(np.asarray(ref.sse)[~alive] == 0)
        if case == "13":
            assert alive.any() and len(set(dstep.tolist())) > 1, (alive, dstep)


def test_records_and_cue_records_equal_reference():
    """With records (and the record-only cue signals) the fast kernel's reductions are
    bit-identical to those without, and every recorded signal, held value, cued error and
    cue output equals the reference's, step by step (1e-12 of each column's largest
    |value|, configuration 1, 3 s, 3 seeds)."""
    cfg = table3_config("1", duration=3.0)
    prob, st, sys, keys, inp = _problem(cfg, 3, records=True)
    plain = kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip)
    bare, none = rollout(plain, sys, keys, inp)
    fast, rf = rollout(st, sys, keys, inp)
    ref, rr = R.rollout_reference(st, sys, keys, inp)
    assert none is None
    for f in bare._fields:
        assert np.array_equal(np.asarray(getattr(bare, f)), np.asarray(getattr(fast, f))), f
    _assert_agree(fast, ref)
    lay = prob.layout
    k = lay.n_out + lay.n_hold + 2 * lay.n_hold
    steps = cfg.steps
    rf, rr = np.asarray(rf)[0, :steps], np.asarray(rr)[0, :steps]
    assert rf.shape == rr.shape == (steps, 3, k)
    names = OUT_SIGNALS + tuple(f"held {CHANNELS[c]}" for c in lay.hold_channels) + cue_record_signals(lay)
    scale = np.max(np.abs(rr), axis=(0, 1))
    assert np.all(scale > 0)
    rel = np.max(np.abs(rf - rr), axis=(0, 1)) / scale
    assert rel.max() < TOL, dict(zip(names, rel))


def test_reference_catches_a_hold_one_step_late():
    """The comparison can fail: a reference whose cues sample one step late (the second
    step of each hold period instead of the first) differs from the fast kernel by far
    more than the tolerance, in the DFTs and the tracking errors."""

    def late(carry, x, *, static, sys):
        return R.step(carry, x._replace(first=x.k % static.lay.period == 1), static=static, sys=sys)

    cfg = table3_config("1", duration=3.0)
    _, st, sys, keys, inp = _problem(cfg, 3)
    fast, _ = rollout(st, sys, keys, inp)
    bad, _ = R.rollout_reference(st, sys, keys, inp, step_fn=late)
    rel = _mismatch(fast, bad)
    assert rel["dft"] > 1e-6 and rel["sse"] > 1e-6, rel
    with pytest.raises(AssertionError):
        _assert_agree(fast, bad)


def test_cue_outputs_are_visual_cue_run():
    """Issue "the NumPy reference is not independent of the model": inside the multiaxis
    loop each cue channel's output x_hat equals ``jaxfid.model.visual_cue.run`` -- the
    standalone cue model (sample-and-hold every ts, clipped multiplier from
    ``noise_key(seed, channel)`` folded with the hold index, exact ZOH of F(s) = w_f/(s+w_f))
    -- applied to that channel's recorded cued error with the configuration's dvar, to
    1e-12 of its largest |value| (configuration 1, all five channels, seeds 3 and 7; as
    tests/test_remnant.py::test_scan_cue_is_visual_cue_run does for one axis).  The cued
    errors phi_e, hdot_e also equal the loop's own outputs of those names, and the check
    fails for another seed's key."""
    cfg = table3_config("1", duration=3.0)
    prob = prepare([cfg])
    lay = prob.layout
    sys = jax.tree_util.tree_map(jnp.asarray, prob.system)
    inp = shared_inputs(prob.commands, cfg.dt, lay.period)
    seeds = (3, 7)
    keys = seed_keys(np.array(seeds), lay.hold_channels)[None]
    st = kernel_static(lay, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip, records=True,
                       cue_records=True)
    _, rec = rollout(st, sys, keys, inp)
    rec = np.asarray(rec)[0, :cfg.steps]  # (steps, seeds, n_out + 3 n_hold)
    no, nh = lay.n_out, lay.n_hold
    assert lay.hold_channels == tuple(range(len(CHANNELS)))
    dvar = cfg.effective_dvar()
    run = jax.jit(lambda dv, key, e: vc.run(vc.CueParams(dv, jnp.asarray(cfg.w_f), cfg.dt, cfg.n_hold, cfg.clip), key, e))
    for b, seed in enumerate(seeds):
        for h, c in enumerate(lay.hold_channels):
            e = rec[:, b, no + nh + h]
            x_hat = rec[:, b, no + 2 * nh + h]
            if CHANNELS[c] in OUT_SIGNALS:
                sig = rec[:, b, OUT_SIGNALS.index(CHANNELS[c])]
                assert np.max(np.abs(e - sig)) <= TOL * np.max(np.abs(sig)), CHANNELS[c]
            got, _ = run(jnp.asarray(dvar[c]), vc.noise_key(seed, c), jnp.asarray(e))
            scale = np.max(np.abs(x_hat))
            assert np.max(np.abs(np.asarray(got) - x_hat)) <= TOL * scale, (seed, CHANNELS[c])
            other, _ = run(jnp.asarray(dvar[c]), vc.noise_key(seed + 1, c), jnp.asarray(e))
            assert np.max(np.abs(np.asarray(other) - x_hat)) > 1e-4 * scale, (seed, CHANNELS[c])


def test_cue_records_need_records():
    """Bad input names the parameter: cue records without records is refused."""
    cfg = table3_config("1", duration=1.0)
    prob = prepare([cfg])
    with pytest.raises(ValueError, match="cue_records"):
        kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip,
                      cue_records=True)
