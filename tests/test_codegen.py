"""XLA CPU code-generation choices change no number (jaxfid.runtime; issue 15 item 7)."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxfid import runtime
from jaxfid.config import table3_config
from jaxfid.studies.engine import simulate
from hang import HANG_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CODEGEN_SCRIPT = textwrap.dedent("""
    import os, sys
    import numpy as np
    from jaxfid.runtime import configure
    did = configure(devices=1)
    assert did["xla_flags_added"] == [], did
    assert "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""), os.environ.get("XLA_FLAGS")
    from jaxfid.config import table3_config
    from jaxfid.studies.engine import simulate
    r = simulate([table3_config("1", duration=3.0)], np.arange(8), welch=1.0)
    np.savez(sys.argv[1], C=r.C, U=r.U, rms_err=r.rms_err, env=r.env, alive=r.alive, welch_cu=r.welch_cu,
             welch_cc=r.welch_cc)
""")


def _flags_apply() -> bool:
    lo, hi = runtime.CPU_XLA_FLAGS_JAXLIB
    return lo <= runtime._jaxlib_version() < hi


@pytest.mark.skipif(not _flags_apply(), reason="jaxfid.runtime.CPU_XLA_FLAGS apply only on the jaxlib versions "
                    "CPU_XLA_FLAGS_JAXLIB they were measured on; on this one both runs would use XLA's defaults")
def test_cpu_codegen_flags_change_no_number(tmp_path):
    """This process runs with XLA CPU's loop emitters (``jaxfid.runtime.CPU_XLA_FLAGS``,
    added by ``configure`` in tests/conftest.py: checked, not assumed); XLA's default
    emitters, in a fresh interpreter with ``JAXFID_XLA_FLAGS=0`` (checked there to have
    added nothing), give the same results bit for bit, Welch spectra included (reference:
    that run).  (This test also refused LLVM optimisation level 1 for the test session, a
    25% faster compile: its rms_err differed in the last bits.)"""
    did = runtime.configured() or {}
    in_env = all(f in os.environ.get("XLA_FLAGS", "").split() for f in runtime.CPU_XLA_FLAGS)
    # added here, or inherited from the process that started this one (pytest-xdist's workers)
    if not (set(runtime.CPU_XLA_FLAGS) <= set(did.get("xla_flags_added", ())) or in_env):
        pytest.skip("the flags are not in effect in this process (XLA_FLAGS chose otherwise, or jax started "
                    "before configure): nothing to compare")
    assert in_env
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["JAXFID_XLA_FLAGS"] = "0"
    out = tmp_path / "default_emitters.npz"
    p = subprocess.run([sys.executable, "-c", CODEGEN_SCRIPT, str(out)], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=HANG_S)
    assert p.returncode == 0, p.stderr[-3000:]
    ref = np.load(out)
    r = simulate([table3_config("1", duration=3.0)], np.arange(8), welch=1.0)
    for f in ref.files:
        assert np.array_equal(np.asarray(getattr(r, f)), ref[f]), f


def test_cpu_codegen_respects_the_user(monkeypatch):
    """The user's own setting of the flag is kept, ``JAXFID_XLA_FLAGS=0`` adds nothing,
    and otherwise the flags are added after the user's flags -- on the measured jaxlib
    only (reference: the documented behaviour of ``set_cpu_codegen``)."""
    monkeypatch.setattr(runtime, "backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert runtime.set_cpu_codegen() == [] and os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    monkeypatch.setenv("JAXFID_XLA_FLAGS", "0")
    assert runtime.set_cpu_codegen() == []
    monkeypatch.setenv("JAXFID_XLA_FLAGS", "1")
    if _flags_apply():
        assert runtime.set_cpu_codegen() == list(runtime.CPU_XLA_FLAGS)
        assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_enable_fast_math=false", *runtime.CPU_XLA_FLAGS]
    else:
        assert runtime.set_cpu_codegen() == [] and os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
