"""Memory against run length and seeds, measured (issue 15 item 4, issue 14 item 2).

``jaxfid simulate`` runs in fresh subprocesses at two run lengths and two seed counts (8:
every seed at once; 136: tiles of seeds on each of the two host devices); each reports
its own peak RSS (``VmHWM`` of ``/proc/self/status``: ``ru_maxrss`` will not do, Linux
folds the parent's high-water mark into it when the child execs, so inside a 1.4 GB
pytest process every child reported 1460 MB) and the
:func:`jaxfid.studies.engine.memory_estimate` of its job.  Reference: the estimate, whose
run-length part is the per-step bound the hardening issue sets (the commands on the host,
the kernel's inputs on each device; the Welch spectra's running DFTs and the rest of the
kernel's scan state flat).  Before this test the kernel kept per-step arrays of about 4.4
KB per step (0.49 GB at 60 s, 0.98 GB at 600 s): the growth from 60 to 240 s would have
been about 150 MB against an allowed 6-20 MB.
"""

import json
import os
import subprocess
import sys
from hang import HANG_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: RSS differences between two processes of the same job beyond the estimate: allocator
#: and compiler noise (measured: up to 7 MB), the two programs' compiled sizes
SLACK_MB = 16.0
#: the interpreter with jax, numpy, scipy and python-control loaded, which the printed
#: estimate names as "about 0.5 GB" and does not count (measured: 0.35-0.45 GB)
BASE_MB = 512.0

CHILD = """
import json, resource, sys
from jaxfid.cli import main
cfg, seeds, out = sys.argv[1:4]
rc = main(["simulate", "--config", cfg, "--seeds", seeds, "--out", out])
from jaxfid.config import load_config
from jaxfid.studies.engine import memory_estimate
m = memory_estimate(3, int(seeds), load_config(cfg).steps)
try:  # this process's own high-water mark (Linux)
    peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
except (OSError, IndexError):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"rc": rc, "steps": load_config(cfg).steps, "rss_mb": peak / 1024,
                  **{k: v for k, v in m.items() if k.endswith("bytes") or k == "devices"}}))
"""


def _run(tmp_path, duration: float, seeds: int) -> dict:
    cfg = tmp_path / f"d{duration:g}.toml"
    cfg.write_text(f'base = "1"\nduration = {duration}\n')
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, "-c", CHILD, str(cfg), str(seeds), str(tmp_path / f"o{duration:g}_{seeds}")],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=HANG_S)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["rc"] == 0
    return out


def test_peak_rss_flat_in_run_length_and_within_the_estimate(tmp_path):
    """From 60 s to 240 s (36000 more steps) the peak RSS grows by no more than the
    estimate's run-length part plus SLACK_MB, at 136 seeds (the estimate: 40 B per step of
    commands on the host, 32 B per step on each device: 4 MB; at 136 seeds also the tile
    noise predrawn, up to 16 MB per device: the tiled case, which holds the 8-seed one's
    parts); from 8 to 136 seeds (at 240 s) by no more than the estimate's growth plus
    SLACK_MB; and every run stays below its estimate plus BASE_MB.  Three runs, not four
    (issue 27 item 8: each is a fresh interpreter and a compile, about 11 s)."""
    runs = {(d, b): _run(tmp_path, d, b) for d, b in ((60.0, 136), (240.0, 136), (240.0, 8))}
    mb = lambda r, k="total_bytes": r[k] / 2**20
    a, z = runs[(60.0, 136)], runs[(240.0, 136)]
    grow, allowed = z["rss_mb"] - a["rss_mb"], mb(z) - mb(a)
    assert grow <= allowed + SLACK_MB, (grow, allowed, runs)
    lo, hi = runs[(240.0, 8)], runs[(240.0, 136)]
    assert hi["rss_mb"] - lo["rss_mb"] <= mb(hi) - mb(lo) + SLACK_MB, runs
    for r in runs.values():
        assert r["rss_mb"] <= mb(r) + BASE_MB, runs


def test_in_scan_welch_basis_equals_the_direct_phasors():
    """The Welch basis built inside the scan from a one-segment table
    (``rollout._welch_block_basis``) equals, bit for bit, cos/sin of 2 pi ((n - t0) k mod
    M) / M computed directly for every step of every block (the formula the kernel used
    to precompute for the whole run), including blocks before t0 and a record that is not
    a whole number of blocks; the boundary masks are the steps before each boundary."""
    import jax.numpy as jnp
    import numpy as np

    from jaxfid.kernel import rollout as ro

    for M, start, K, steps in ((2000, 24, 600, 12000), (1000, 7, 588, 4100), (333, 600, 600, 2400)):
        sp = ro.welch_spec(M, M // 2, "hann", start=start, steps=steps, dt=0.005, top=10.0)
        nblk = -(-(start + steps) // K)
        wp = ro._welch_plan(sp, nblk, K)
        wb = (sp, jnp.asarray(wp["cos"]), jnp.asarray(wp["sin"]))
        k = np.arange(1, sp.n_rect + 1)
        for b in sorted({0, 1, nblk // 2, nblk - 1}):
            E, bm = ro._welch_block_basis(wb, jnp.int32(b), jnp.asarray(wp["bp"][b]), K, jnp.float64)
            n = b * K + np.arange(K) - start
            ph = 2 * np.pi * ((k[:, None] * n[None, :]) % M) / M
            direct = np.concatenate([np.cos(ph), -np.sin(ph)], axis=0)
            assert np.asarray(E).tobytes() == direct.tobytes(), (M, b)
            masks = np.arange(K)[None, :] < wp["bp"][b][:, None]
            assert np.array_equal(np.asarray(bm), masks.astype(float))
        # every boundary sits in the block and at the position the plan says
        bnd = sp.boundaries()
        for q, nq in enumerate(bnd):
            b = nq // K
            if b < nblk:
                j = list(wp["bq"][b]).index(q)
                assert wp["bp"][b][j] == nq - b * K


def test_noise_drawn_in_the_scan_equals_the_predrawn(monkeypatch):
    """A long run's tiles draw their noise per DFT block inside the scan
    (``rollout.NOISE_PREDRAW_BYTES`` exceeded); the same seeds with it drawn once for the
    whole run give the same bits in every reduction, Welch spectra included (1 s segments; 72 seeds on
    one device: tiles of 40)."""
    from dataclasses import replace

    import jax
    import numpy as np

    from jaxfid.config import table3_config
    from jaxfid.kernel import rollout as ro
    from jaxfid.studies.engine import simulate

    cfgs = [table3_config("1", duration=4.0), replace(table3_config("nominal", duration=4.0), name="nominal")]
    seeds = [np.arange(72), np.arange(72) + 10**6]
    fields = ("C", "U", "rms_err", "max_err", "peak", "env", "alive", "diverge_step", "welch_cu", "welch_cc")
    jax.clear_caches()
    a = simulate(cfgs, seeds, welch=1.0)
    monkeypatch.setattr(ro, "NOISE_PREDRAW_BYTES", 0)
    jax.clear_caches()
    b = simulate(cfgs, seeds, welch=1.0)
    jax.clear_caches()
    for f in fields:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.tobytes() == y.tobytes(), f
    assert np.std(a.rms_err) > 0  # the seeds' noise differs: the check sees it


def test_welch_state_flat_in_run_length():
    """The compiled kernel's temporaries with the Welch spectra on do not grow with the run
    (issue 14 item 2): at 64 seeds, 20 s and 120 s (20000 more steps, 200 more boundaries
    of 1 s segments at 50% overlap; both runs have DFT blocks of the same length) they
    differ by less than 64 KB (measured: 256 B).  Reference: the
    all-boundaries form it replaced kept one running DFT per boundary (3 bins x 4 signals
    x [Re, Im] x 64 seeds, float64: 12 KB): 2.28 MB more at 120 s, measured on the main
    before, where this test fails.  XLA's
    ``Compiled.memory_analysis`` reports the sizes; nothing is run."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxfid.config import METRIC_OMEGA, WelchOptions, table3_config
    from jaxfid.discrete import prepare
    from jaxfid.kernel import rollout as ro
    from jaxfid.studies.engine import kernel_welch

    temps = {}
    for d in (20.0, 120.0):
        cfg = table3_config("1", duration=d)
        prob = prepare([cfg])
        sys_ = jax.tree_util.tree_map(jnp.asarray, prob.system)
        st = ro.kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip,
                              welch=kernel_welch(WelchOptions(segment=1.0), cfg))
        keys = ro.seed_keys(np.arange(64), prob.layout.hold_channels)[None]
        inp = ro.shared_inputs(prob.commands, cfg.dt, prob.layout.period)
        temps[d] = ro.rollout.lower(st, sys_, keys, inp).compile().memory_analysis().temp_size_in_bytes
    assert temps[20.0] > 0
    assert abs(temps[120.0] - temps[20.0]) < 64 * 1024, temps
