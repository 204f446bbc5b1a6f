"""The house (issue 12, ../shared/STYLE.md "The house"): imports go one way through the
layers, importing jaxfid changes nothing, :func:`jaxfid.runtime.configure` does and says
what it did, and the front door gives a configuration's metrics."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hang import HANG_S

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxfid"

#: the layer order of STYLE.md: a module may import only from its own layer or above.  The
#: model blocks come first, then the task that assembles them (issue 17), then the
#: configuration that names a task and its simulator settings
LAYERS = ("model", "task", "config", "runtime", "discrete", "kernel", "estimate", "studies", "plots", "cli")


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "jaxfid" or len(parts) == 1:
        return None  # the front door (jaxfid/__init__.py) or outside the package
    return LAYERS.index(parts[1])


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path):
    """Every jaxfid module ``path`` imports, at module level or inside functions."""
    name = _module_name(path)
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jaxfid"):
                    yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[:len(pkg) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("jaxfid"):
                continue
            if mod == "jaxfid" or _layer(mod) is None:
                for a in node.names:  # `from . import x` / `from .. import x`
                    yield f"{mod}.{a.name}" if a.name in LAYERS else mod, node.lineno
            else:
                yield mod, node.lineno


def _violations(files):
    bad = []
    for f in files:
        me = _layer(_module_name(f))
        if me is None:
            continue
        for mod, line in _imports(f):
            them = _layer(mod)
            if them is not None and them > me:
                bad.append(f"{f.relative_to(ROOT)}:{line} ({LAYERS[me]}) imports {mod} ({LAYERS[them]})")
    return bad


def test_every_module_is_in_a_layer():
    """Every module of the package sits in one of STYLE.md's layers (a new top-level
    module must be placed in the order before it can land)."""
    for f in PKG.rglob("*.py"):
        name = _module_name(f)
        if name != "jaxfid":
            assert name.split(".")[1] in LAYERS, name


def test_no_import_from_a_higher_layer():
    """No module imports from a layer below it in the data flow (model -> task -> config ->
    runtime -> discrete -> kernel -> estimate -> studies -> plots -> cli)."""
    assert _violations(sorted(PKG.rglob("*.py"))) == []


def test_layer_check_catches_an_upward_import(tmp_path):
    """The check can fail: a kernel module importing the study engine is reported."""
    d = tmp_path / "jaxfid" / "kernel"
    d.mkdir(parents=True)
    f = d / "bad.py"
    f.write_text("from ..studies.engine import simulate\n\n\ndef g():\n    from jaxfid.plots import sweep\n")
    global ROOT
    old, ROOT = ROOT, tmp_path
    try:
        bad = _violations([f])
    finally:
        ROOT = old
    assert len(bad) == 2 and "jaxfid.studies.engine" in bad[0] and "jaxfid.plots" in bad[1]


_SNAPSHOT = """
import json, os, sys
import jax
from jax._src.interpreters import mlir
def snap():
    cfg = {k: repr(v) for k, v in sorted(jax.config.values.items())}
    lr = {p: {repr(prim): repr(rule) for prim, rule in rules.items()} for p, rules in mlir._platform_specific_lowerings.items()}
    return {"env": dict(os.environ), "config": cfg, "lowerings": lr}
before = snap()
import jaxfid
%s
after = snap()
print(json.dumps({"same": before == after,
                  "env": sorted(set(after["env"].items()) ^ set(before["env"].items())),
                  "config": sorted(k for k in after["config"] if after["config"][k] != before["config"].get(k)),
                  "lowerings": sorted(p for p in after["lowerings"] if after["lowerings"][p] != before["lowerings"].get(p))}))
"""


def _snapshot(extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_", "JAXFID_"))}
    out = subprocess.run([sys.executable, "-c", _SNAPSHOT % extra], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=HANG_S)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_changes_nothing():
    """`import jaxfid` (and importing every layer's modules) leaves os.environ, jax's
    config and jax's lowering registry exactly as they were (a fresh interpreter,
    compared before and after)."""
    mods = ("jaxfid.config", "jaxfid.runtime", "jaxfid.model.loop", "jaxfid.discrete", "jaxfid.kernel.rollout",
            "jaxfid.estimate.summary", "jaxfid.studies.study", "jaxfid.studies.table3", "jaxfid.plots.sweep",
            "jaxfid.plots.table3", "jaxfid.cli")
    r = _snapshot("import importlib\n" + "\n".join(f"importlib.import_module({m!r})" for m in mods))
    assert r["same"], r


def test_configure_changes_and_reports():
    """`jaxfid.runtime.configure()` is what changes process-wide state, and its record
    says what: x64 on, the XLA CPU flags added to XLA_FLAGS, the threefry lowering
    registered for the CPU, host devices set (the snapshot test above is the control)."""
    r = _snapshot("import jaxfid.runtime\ndid = jaxfid.runtime.configure(devices=2)")
    assert not r["same"]
    assert "jax_enable_x64" in r["config"]
    assert "cpu" in r["lowerings"]
    env = dict((k, v) for k, v in r["env"])
    assert "--xla_force_host_platform_device_count=2" in env.get("XLA_FLAGS", "")


def test_configure_record_and_float64_guard():
    """configure() returns what it did; a float64 run with x64 off raises instead of
    running in float32 (a fresh interpreter)."""
    code = """
import json
import jaxfid.runtime as rt
did = rt.configure(devices=1, x64=False)
try:
    rt.require_x64("float64")
    raised = False
except ValueError as e:
    raised = "x64" in str(e)
print(json.dumps({"did": did, "raised": raised}))
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_", "JAXFID_"))}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=HANG_S)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout.strip().splitlines()[-1])
    assert d["raised"] and d["did"]["x64"] is False and d["did"]["compile_listener"] is True
    assert set(d["did"]) >= {"xla_flags_added", "host_devices", "threefry_unrolled", "x64"}


def test_configure_refuses_bad_devices():
    from jaxfid.runtime import configure

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="devices"):
            configure(devices=bad)


def test_front_door_evaluate_matches_table3(tmp_path):
    """`jaxfid.evaluate(cfg, seeds)` (a one-point study in memory) gives configuration
    2's every summary column as Table 3 does on the same seeds (the same nominal
    ensembles by construction: the reference is the Table 3 route, run here)."""
    import jaxfid

    res = jaxfid.reproduce(tmp_path / "t3", 4, duration=4.0)
    row = next(r for r in res["rows"] if r["config"] == "2")
    s, _ = jaxfid.evaluate(jaxfid.table3_config("2", duration=4.0), seeds=4)
    for k, v in s.row().items():
        assert row[k] == v, k
    assert set(jaxfid.__all__) >= {"load_config", "table3_config", "simulate", "run_study", "load_study", "reproduce",
                                   "evaluate", "ConfigSummary", "RolloutResult"}
