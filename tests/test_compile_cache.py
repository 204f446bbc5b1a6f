"""The persistent compilation cache (issue 27 item 3, ``jaxfid.runtime``).

References: a run with the cache switched off (no cached executable involved) is the
reference every cached run must equal bit for bit -- a cold run that writes the entries,
a warm run that loads them (at least one cache hit, counted by jax's own monitoring
event, so the comparison exercises a loaded executable), and runs after every entry was
corrupted (bytes flipped, truncated) or replaced by another program's entry (foreign):
those must recompile (no hit on a rejected entry), warn, finish and still equal the
reference.  The compile seconds jaxfid reports are checked against jax's own trace,
lowering and backend-compile events summed independently in the child, and must not
include jax's ``compile_time_saved`` (which is positive on a warm run).  Each run is a
fresh interpreter: the cache is process-wide and jax's in-memory cache would hide it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxfid import runtime

CHILD = r"""
import json, sys
import numpy as np
import jaxfid.runtime as R
from jaxfid.runtime import configure, compile_seconds, cache_hits
R.CACHE_MIN_COMPILE_S = 0.0  # every program written, the small ones too (several entries, whatever the load)
cache = sys.argv[2]
did = configure(devices=1, cache=False if cache == "off" else cache)
import jax
ev = {"core": 0.0, "saved": 0.0}
def dur(e, s, **kw):
    if e.startswith("/jax/core/compile/"):
        ev["core"] += s
    elif e == "/jax/compilation_cache/compile_time_saved_sec":
        ev["saved"] += s
jax.monitoring.register_event_duration_secs_listener(dur)
from jaxfid.config import table3_config
from jaxfid.studies import engine
c0 = compile_seconds()
r = engine.simulate([table3_config("1", duration=6.0), table3_config("nominal", duration=6.0)], np.arange(8),
                    welch=2.0)
np.savez(sys.argv[1], C=r.C, U=r.U, rms=r.rms_err, mx=r.max_err, env=r.env, alive=r.alive, wcu=r.welch_cu,
         wcc=r.welch_cc)
print("CHILD " + json.dumps({"dir": did["compilation_cache"], "hits": cache_hits(), "compile_s": compile_seconds() - c0,
                             "core_s": ev["core"], "saved_s": ev["saved"]}))
"""


def _run(tmp: Path, name: str, cache) -> tuple[dict, dict, str]:
    out = tmp / f"{name}.npz"
    env = dict(os.environ)
    env.pop(runtime.CACHE_ENV, None)
    p = subprocess.run([sys.executable, "-c", CHILD, str(out), str(cache)], capture_output=True, text=True, env=env,
                       cwd=tmp)
    assert p.returncode == 0, p.stderr[-3000:]
    meta = json.loads([x for x in p.stdout.splitlines() if x.startswith("CHILD ")][-1][6:])
    with np.load(out) as z:
        arrays = {k: z[k] for k in z.files}
    return meta, arrays, p.stderr


def _same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _entries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*-cache") if p.is_file())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cc")
    cache = tmp / "cache"
    ref = _run(tmp, "off", "off")
    cold = _run(tmp, "cold", cache)
    warm = _run(tmp, "warm", cache)
    return tmp, cache, ref, cold, warm


def test_results_identical_with_and_without_the_cache(runs):
    _, cache, ref, cold, warm = runs
    assert ref[0]["dir"] is None and ref[0]["hits"] == 0
    assert cold[0]["dir"] is not None and Path(cold[0]["dir"]).parent == cache
    assert _entries(cache), "the cold run wrote no cache entry"
    assert warm[0]["hits"] >= 1, warm[0]  # the rollout came from the cache
    _same(ref[1], cold[1])
    _same(ref[1], warm[1])


def test_cached_run_does_not_report_saved_time_as_compile_time(runs):
    _, _, _, _, warm = runs
    m = warm[0]
    assert m["saved_s"] != 0  # jax says it saved time (the trap: counting it as compile time)
    assert m["compile_s"] == pytest.approx(m["core_s"], rel=1e-9, abs=1e-9)


DAMAGES = ("flip", "truncate", "foreign")


def test_damaged_entries_cost_a_recompile_not_a_wrong_number(runs):
    """Every entry of a copy of the warm cache damaged, one of the three kinds per entry in
    turn (so each kind is met, in one child run instead of three): bytes flipped in the
    middle of the compressed executable, the entry truncated to a third, or another
    program's valid entry under this key (the foreign ones rotated among themselves)."""
    tmp, cache, ref, _, _ = runs
    folder = tmp / "cache_damaged"
    import shutil

    shutil.copytree(cache, folder)
    files = _entries(folder)
    assert len(files) >= 2 * len(DAMAGES), len(files)  # each kind at least twice: a rotation needs two
    kinds = {d: [f for i, f in enumerate(files) if DAMAGES[i % len(DAMAGES)] == d] for d in DAMAGES}
    blobs = {f: f.read_bytes() for f in files}
    for damage, group in kinds.items():
        for i, f in enumerate(group):
            b = bytearray(blobs[f])
            if damage == "flip":
                for j in range(len(b) // 2, len(b) // 2 + 64):
                    b[j] ^= 0xA5
            elif damage == "truncate":
                b = b[: len(b) // 3]
            else:  # a valid entry, the wrong program
                b = bytearray(blobs[group[(i + 1) % len(group)]])
            f.write_bytes(bytes(b))
    meta, arrays, err = _run(tmp, "damaged", folder)
    assert meta["hits"] == 0, meta  # nothing damaged was loaded
    assert "corrupt or not this program's" in err
    _same(ref[1], arrays)
    again = _run(tmp, "again", folder)  # the entries were rewritten by the recompile
    assert again[0]["hits"] >= 1
    _same(ref[1], again[1])


def test_cache_folder_names_what_the_code_depends_on(monkeypatch, tmp_path):
    from importlib.metadata import version

    tag = runtime.cache_tag()
    assert f"jax{version('jax')}" in tag and f"jaxlib{version('jaxlib')}" in tag
    monkeypatch.setattr(runtime, "_cpu_features", lambda: "fpu sse2")
    a = runtime.cache_tag()
    monkeypatch.setattr(runtime, "_cpu_features", lambda: "fpu sse2 avx512f")
    assert runtime.cache_tag() != a  # another instruction set, another folder
    monkeypatch.setenv(runtime.CACHE_ENV, str(tmp_path / "c"))
    assert runtime.cache_dir() == tmp_path / "c" / runtime.cache_tag()
    for off in ("off", "0", "none"):
        monkeypatch.setenv(runtime.CACHE_ENV, off)
        assert runtime.cache_dir() is None
    assert runtime.cache_dir(True).parent.name == "jaxfid"  # True: on even where the variable says off
    monkeypatch.delenv(runtime.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert runtime.cache_dir() == tmp_path / "xdg" / "jaxfid" / runtime.cache_tag()
    assert runtime.cache_dir(False) is None
    with pytest.raises(ValueError, match="cache"):
        runtime.cache_dir(3)


def test_nothing_set_at_import():
    code = ("import jaxfid, jaxfid.runtime, jaxfid.cli, jax; "
            "assert jax.config.jax_compilation_cache_dir is None, jax.config.jax_compilation_cache_dir; print('ok')")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr[-2000:]


BLAS_CHILD = r"""
import ctypes, re, sys
import numpy as np
from jaxfid.runtime import configure
did = configure(devices=1, cache=False)
libs = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", open("/proc/self/maps").read())))
n = []
for lib in libs:
    d = ctypes.CDLL(lib)
    f = getattr(d, "scipy_openblas_get_num_threads64_", None) or getattr(d, "scipy_openblas_get_num_threads", None)
    if f is not None:
        n.append(f())
print("CHILD", did.get("blas_threads"), n)
"""


@pytest.mark.parametrize("user", [None, "2"])
def test_blas_threads_set_unless_the_user_chose(user):
    """Issue 27 item 9: one host BLAS thread by default (OpenBLAS's own count, read back from
    the library numpy loaded before configure(), is the reference); the user's own
    OPENBLAS_NUM_THREADS wins."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                                           "OMP_NUM_THREADS", "JAXFID_BLAS_THREADS")}
    if user:
        env["OPENBLAS_NUM_THREADS"] = user
    p = subprocess.run([sys.executable, "-c", BLAS_CHILD], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    line = [x for x in p.stdout.splitlines() if x.startswith("CHILD ")][-1]
    did, counts = line.split(" ", 2)[1:]
    counts = json.loads(counts)
    if not counts:
        pytest.skip("numpy's BLAS is not a bundled OpenBLAS here")
    if user:
        assert did == "None" and counts == [int(user)]
    else:
        assert did == "1" and counts == [1]
