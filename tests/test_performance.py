"""The fast rollout (issue 6): same numbers as an independent NumPy loop, one compile per
shape, identical sharded and unsharded runs, memory bounded by chunking, and the factored
DFT against the direct one (float32 against float64: tests/test_float32.py; the XLA CPU
code-generation flags: tests/test_codegen.py)."""

import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfid import runtime
from jaxfid.config import TABLE3, table3_config
from jaxfid.discrete import build_discrete
from jaxfid.kernel import sharding
from jaxfid.kernel.rollout import dft_basis, rollout
from jaxfid.studies.engine import CHUNK_BUDGET_BYTES, auto_chunk, dft_store_dtype, memory_estimate, memory_note, simulate
from hang import HANG_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_benchmark_reference():
    """benchmarks/reference.py (a script folder, not a package), loaded by path."""
    spec = importlib.util.spec_from_file_location("jaxfid_benchmarks_reference",
                                                  os.path.join(ROOT, "benchmarks", "reference.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


numpy_rollout = _load_benchmark_reference().numpy_rollout


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.fixture
def small_tiles(monkeypatch):
    """Tiles of 4 seeds, so that a few seeds exercise the tiled path (several tiles)."""
    monkeypatch.setattr(sharding, "CPU_TILE", 4)


@pytest.mark.parametrize("name,kw", [
    ("1", {}),  # every delay 10 steps (longer than a 4-step block)
    ("8", {}),  # visual 5 steps, motion 15
    ("nominal", {}),  # perfect motion: 0-step write-first lines, folded into the block map
    ("1", {"del_v": 0.005, "del_m": 0.01, "name": "short"}),  # 1 and 2 steps: resolved inside a block
    ("1", {"del_v": 0.3, "name": "diverging"}),  # leaves the bound: alive and divergence step
])
def test_rollout_equals_numpy_reference(name, kw, small_tiles):
    """The JAX rollout (step blocks, group windows, factored DFT, tiles) gives the numbers
    of benchmarks/reference.py -- a plain NumPy loop over steps with one fused [x, u] @ M
    per step, ring buffers, holds in their levels and the same clipped multipliers; it
    takes the step matrices, layout, holds and commands from jaxfid, so it checks the
    scan machinery, not the model's wiring (tests/test_kernel_reference.py) -- to
    1e-12 relative in the DFTs, tracking errors and envelope, and exactly in the
    divergence flags and steps."""
    cfg = table3_config(name, duration=4.0, **kw)
    seeds = np.arange(10)
    ref = numpy_rollout(build_discrete(cfg), seeds)
    got = simulate([cfg], seeds)
    assert np.array_equal(got.alive[0], ref["alive"])
    assert np.array_equal(got.diverge_step[0], ref["diverge_step"])
    for k, a in (("C", got.C[0]), ("U", got.U[0]), ("rms_err", got.rms_err[0]), ("max_err", got.max_err[0]),
                 ("env", got.env[0]), ("peak", got.peak[0])):
        if np.max(np.abs(ref[k])) > 0:
            assert _rel(a, ref[k]) < 1e-12, (k, _rel(a, ref[k]))
        else:
            assert np.max(np.abs(a)) == 0, k


def test_no_recompile_across_configurations_and_delays(small_tiles):
    """Configurations of one shape (states padded to a multiple of 2: here 26 and 25
    states) share one executable whatever their matrices, delays (0 steps, shorter than a
    block, longer) or dvar: the jit cache does not grow (tiled path, 8 seeds in 2 tiles)."""
    seeds = np.arange(8)
    simulate([table3_config("2", duration=1.0)], seeds)
    n0 = rollout._cache_size()
    for name, kw in (("8", {}), ("12", {"dvar": (0.2,) * 5}), ("1", {"del_v": 0.01, "del_m": 0.005}),
                     ("1", {"del_v": 0.0, "del_m": 0.0, "name": "no delays"}), ("4", {})):
        simulate([table3_config(name, duration=1.0, **kw)], seeds)
    assert rollout._cache_size() == n0


SHARD_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from jaxfid.runtime import configure
    assert configure(devices=2)["host_devices"] == 2
    import jax
    import jaxfid.kernel.sharding as S
    import jaxfid.studies.engine as E
    S.CPU_TILE = 3  # equal tiles either way: 2 x 2 per device, or 4 on one
    from jaxfid.config import table3_config
    assert jax.device_count() == 2, jax.devices()
    cfgs = [table3_config("1", duration=3.0), table3_config("11", duration=3.0)]
    seeds = np.arange(12)
    fields = ("C", "U", "rms_err", "max_err", "peak", "env", "alive", "diverge_step")
    seen = []
    orig = E.rollout
    class Spy:
        def __call__(self, *a, **k):
            out = orig(*a, **k)
            seen.append(len(out[0].alive.sharding.device_set))
            return out
        def __getattr__(self, n):
            return getattr(orig, n)
    E.rollout = Spy()
    a = E.simulate(cfgs, seeds)
    E.seed_mesh = lambda *a, **k: None  # the same run on one device
    b = E.simulate(cfgs, seeds)
    E.rollout = orig
    diff = {f: float(np.max(np.abs(np.asarray(getattr(a, f), float) - np.asarray(getattr(b, f), float)))) for f in fields}
    print(json.dumps({"devices": seen, "diff": diff, "timing": [a.timing["devices"], b.timing["devices"]]}))
""")


def test_sharded_equals_unsharded():
    """In a fresh interpreter with two host devices (set before jax starts), the seed
    axis is split over both devices and the results equal the single-device run's
    bit for bit (seeds are independent, no communication; with equal tiles each tile's
    products are the same)."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT, timeout=HANG_S)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["devices"] == [2, 1], out
    assert out["timing"] == [2, 1]
    assert all(v == 0.0 for v in out["diff"].values()), out["diff"]


def test_memory_estimate_and_chunking_for_8192_seeds():
    """8192 seeds x (14 + 1) configurations at 60 s: the automatic chunk keeps the working
    set under its budget and the whole estimate (results included) under 2 GB; results
    grow with seeds, not with steps; the line reproduce prints names both parts."""
    steps = table3_config("nominal").steps
    n_cfg = len(TABLE3) + 1
    ch = auto_chunk(n_cfg, 8192, steps)
    m = memory_estimate(n_cfg, 8192, steps, chunk=ch)
    assert 64 <= ch < 8192 and m["chunk_bytes"] <= CHUNK_BUDGET_BYTES
    assert m["total_bytes"] < 2 * 2**30
    assert memory_estimate(n_cfg, 8192, 10 * steps, chunk=ch)["result_bytes"] == m["result_bytes"]
    note = memory_note(n_cfg, 8192, steps)
    assert "memory estimate" in note and "results" in note and f"chunks of {ch} seeds" in note


def test_dft_store_complex64_keeps_the_metric():
    """Large float64 runs keep the per-seed DFTs as complex64 (DFT_STORE_BUDGET_BYTES):
    the stored values are the complex128 ones rounded (relative 2**-24 per component), and
    both metric versions move by less than 1e-5 (reference: the same run stored as
    complex128); the choice is automatic above the budget and explicit on request."""
    from jaxfid.estimate.metric import ensemble_metric, per_record_metric

    cfgs = [table3_config("nominal", duration=3.0), table3_config("1", duration=3.0)]
    seeds = np.arange(12)
    a = simulate(cfgs, seeds, dft_store="complex128")
    b = simulate(cfgs, seeds, dft_store="complex64")
    assert a.C.dtype == np.complex128 and b.C.dtype == np.complex64 and b.timing["dft_store"] == "complex64"
    for x, y in ((a.C, b.C), (a.U, b.U)):
        assert np.all(np.abs(y.real - x.real) <= 2.0**-24 * np.abs(x.real) + 1e-300)
        assert np.all(np.abs(y.imag - x.imag) <= 2.0**-24 * np.abs(x.imag) + 1e-300)
    om = a.omega
    em = lambda r: ensemble_metric(r.C[1], r.U[1], r.alive[1], r.C[0], r.U[0], r.alive[0], om)["metric"]
    pm = lambda r: per_record_metric(r.C[1], r.U[1], r.alive[1], r.C[0], r.U[0], r.alive[0], om)
    assert abs(em(a) - em(b)) <= 1e-5 * em(a)
    assert np.nanmax(np.abs(pm(a) - pm(b)) / pm(a)) <= 1e-5
    assert dft_store_dtype(15, 1000) == np.complex128  # Table 3 at 1000 seeds: unchanged
    assert dft_store_dtype(15, 8192) == np.complex64  # 1.5 GB at complex128: over the budget
    assert dft_store_dtype(15, 8192, dft_store="complex128") == np.complex128
    assert dft_store_dtype(1, 8, dtype="float32") == np.complex64
    with pytest.raises(ValueError, match="dft_store"):
        dft_store_dtype(1, 8, dft_store="complex32")


def test_factored_dft_equals_direct():
    """The factored DFT basis (exact DFT at Chebyshev node frequencies, interpolated in
    frequency) equals exp(-j w t) to 1e-14 on the metric grid and on an irregular grid."""
    from jaxfid.config import METRIC_OMEGA

    for om, K in ((METRIC_OMEGA, 300), (METRIC_OMEGA, 36), (2 * np.pi * np.arange(3, 120, 7) / 100.0, 300)):
        W1r, W2 = dft_basis(om, 0.005, K)
        r = W2.shape[0]
        W1 = W1r[:, :r] + 1j * W1r[:, r:]
        direct = np.exp(-1j * np.outer(np.arange(K) * 0.005, om))
        assert np.max(np.abs(np.einsum("kr,rf->kf", W1, W2) - direct)) <= 1e-14
        if len(om) == len(METRIC_OMEGA) and K == 300:
            assert r <= 40  # a fifth of the direct DFT's work


def test_unrolled_threefry_gives_the_same_bits():
    """jaxfid lowers jax's threefry2x32 hash unrolled on the CPU (as jax does on other
    platforms; ``jaxfid.runtime.unrolled_threefry_on_cpu``, about 2x faster noise).
    References: the Random123 known-answer vectors of threefry2x32-20 (Salmon et al. 2011,
    the ones jax's own tests use), and the rolled CPU lowering, which must give the
    rollout's noise bit for bit."""
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32 as tf

    from jaxfid.runtime import unrolled_threefry_on_cpu
    from jaxfid.kernel.rollout import _draw, seed_keys

    assert unrolled_threefry_on_cpu()
    kat = [((0, 0), (0, 0), (0x6B200159, 0x99BA4EFE)),
           ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
           ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]
    hash_ = jax.jit(lambda k, c: tf.threefry_2x32(k, c))
    for key, count, want in kat:
        got = hash_(np.array(key, np.uint32), np.array(count, np.uint32))
        assert tuple(int(v) for v in got) == want, (key, [hex(int(v)) for v in got])
    keys = jnp.swapaxes(seed_keys(np.arange(16), (0, 1, 2, 3, 4))[None], 1, 2)
    js = jnp.arange(40, dtype=jnp.int32)
    unrolled = np.asarray(jax.jit(lambda k: _draw(k, js, 3.0))(keys))
    mlir.register_lowering(tf.threefry2x32_p, tf._threefry2x32_cpu_lowering_rule, platform="cpu")  # jax's default
    try:
        rolled = np.asarray(jax.jit(lambda k: _draw(k, js, 3.0))(keys))
    finally:
        unrolled_threefry_on_cpu()
    assert np.array_equal(unrolled, rolled)
    assert np.all(np.abs(unrolled) <= 3.0) and 0.5 < unrolled.std() < 1.5
