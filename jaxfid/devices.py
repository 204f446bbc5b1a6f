"""Every core and device: the seed axis sharded over ``jax.devices()`` (issue 6).

On a CPU, XLA runs this engine's scan on about one core per device, so a 2-core machine
needs two *host devices*; ``--xla_force_host_platform_device_count=N`` must be in
``XLA_FLAGS`` before jax starts its backend (importing jax does not start it, the first
computation does): :func:`set_host_devices` does that for ``--devices N`` (``jaxfid
simulate`` and ``reproduce`` default to one per core).  On a GPU, or
across hosts after ``jax.distributed.initialize()``, the same code shards the seeds over
whatever ``jax.devices()`` lists.

Seeds are independent, so the rollout runs under ``jax.shard_map`` with no communication;
results are gathered back to the host (``process_allgather`` when some shards live on
other hosts).
"""

from __future__ import annotations

import functools
import os
import sys
import warnings

import numpy as np

__all__ = ["set_host_devices", "set_cpu_codegen", "backend_started", "seed_mesh", "n_devices", "put_seeds",
           "to_host", "default_tile", "unrolled_threefry_on_cpu", "SEED_AXIS", "CPU_TILE", "CPU_XLA_FLAGS"]

SEED_AXIS = "seeds"
#: seeds per tile on a CPU (measured fastest, benchmarks/README.md): a tile's working set (state, step terms, delay history) stays
#: in the core's cache for the whole run; a GPU takes every seed of a device at once
CPU_TILE = 64
#: XLA CPU flags jaxfid adds to ``XLA_FLAGS`` when it is imported before jax starts (an
#: engine setting that changes no number; README, ``benchmarks/README.md``): XLA's LLVM
#: loop emitters instead of its newer fusion emitters.  The rollout's many small
#: elementwise fusions (a step block's inputs from the delay history, the per-period
#: statistics) run faster so: 1024 seeds x 30 s 0.57-0.59 -> 0.45-0.53 s, compilation
#: 3.5 -> 2.1 s, results bit-identical (jaxlib 0.10.2).  Not set when ``XLA_FLAGS``
#: already names the flag (the user's choice wins), when ``JAXFID_XLA_FLAGS=0``, or for a
#: jaxlib outside ``CPU_XLA_FLAGS_JAXLIB`` (an unknown flag aborts XLA at start-up).
CPU_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
#: jaxlib versions [low, high) on which ``CPU_XLA_FLAGS`` were measured
CPU_XLA_FLAGS_JAXLIB = ((0, 10), (0, 11))


def backend_started() -> bool:
    """Whether jax has started a backend (after which XLA_FLAGS are ignored)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # noqa: BLE001 - private API: assume the worst
        return True


def _jaxlib_version() -> tuple:
    try:
        from importlib.metadata import version

        return tuple(int(p) for p in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: apply nothing
        return ()


def set_cpu_codegen() -> list:
    """Add :data:`CPU_XLA_FLAGS` to ``XLA_FLAGS`` if jax's backend has not started;
    returns the flags added (none when it has started, the user opted out or already
    chose, or the jaxlib is not one they were measured on)."""
    if os.environ.get("JAXFID_XLA_FLAGS", "1").strip().lower() in ("0", "off", "false", "no") or backend_started():
        return []
    lo, hi = CPU_XLA_FLAGS_JAXLIB
    if not lo <= _jaxlib_version() < hi:
        return []
    have = os.environ.get("XLA_FLAGS", "").split()
    add = [f for f in CPU_XLA_FLAGS if not any(h.split("=")[0] == f.split("=")[0] for h in have)]
    if add:
        os.environ["XLA_FLAGS"] = " ".join(have + add)
    return add


def unrolled_threefry_on_cpu() -> bool:
    """Lower jax's threefry2x32 hash on the CPU as jax lowers it on every other platform:
    its 20 rounds unrolled, instead of a 5-trip XLA loop (jax's CPU default, for shorter
    compilation).  The same hash, so the same bits and noise (checked against the
    Random123 known-answer vectors and the rolled lowering, ``tests/test_performance.py``),
    drawn about 2x faster: 6.0 -> 3.0 ms for a tile's 165 000 normals, about 6% of the
    rollout benchmark.  Uses jax internals: when they are not where jax 0.10 has them, or
    ``JAXFID_THREEFRY_UNROLLED=0``, nothing changes.  Returns whether it applies."""
    if os.environ.get("JAXFID_THREEFRY_UNROLLED", "1").strip().lower() in ("0", "off", "false", "no"):
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        mlir.register_lowering(tf.threefry2x32_p, tf._threefry2x32_lowering_rule, platform="cpu")
        return True
    except (ImportError, AttributeError):
        return False


def set_host_devices(n: int | None) -> bool:
    """Ask XLA for ``n`` CPU host devices (no-op for n <= 1).  Returns whether it applies:
    False (with a warning) when jax's backend has already started."""
    if not n or int(n) <= 1:
        return True
    if backend_started():
        warnings.warn("jaxfid: host devices must be set before jax starts; --devices ignored", stacklevel=2)
        return False
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={int(n)}"])
    if "jax" in sys.modules:  # the same through jax's own option (which wins over the flag when set)
        try:
            sys.modules["jax"].config.update("jax_num_cpu_devices", int(n))
        except Exception:  # noqa: BLE001 - older jax: the flag alone does it
            pass
    return True


@functools.lru_cache(maxsize=4)
def _mesh(ids: tuple):
    import jax
    from jax.sharding import Mesh

    by_id = {d.id: d for d in jax.devices()}
    return Mesh(np.array([by_id[i] for i in ids]), (SEED_AXIS,))


def seed_mesh():
    """A one-axis mesh over every device, or None when there is only one or when the
    caller has pinned the work to one device (``with jax.default_device(d)``, as a
    chunk-parallel sweep does: it then runs there, unsharded)."""
    import jax

    devs = jax.devices()
    if len(devs) < 2 or getattr(jax.config, "jax_default_device", None) is not None:
        return None
    return _mesh(tuple(d.id for d in devs))


def n_devices() -> int:
    import jax

    return len(jax.devices())


def default_tile() -> int | None:
    """Seeds per tile for the default backend (None: no tiling)."""
    import jax

    return CPU_TILE if jax.default_backend() == "cpu" else None


def put_seeds(x: np.ndarray, mesh, axis: int = 1):
    """``x`` (numpy, identical on every process) as a global array sharded on ``axis``."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    if mesh is None:
        return jax.numpy.asarray(x)
    spec = [None] * x.ndim
    spec[axis] = SEED_AXIS
    sh = NamedSharding(mesh, PartitionSpec(*spec))
    return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])


def to_host(a) -> np.ndarray:
    """A (possibly sharded, possibly multi-host) array as one numpy array."""
    if a is None:
        return None
    if getattr(a, "is_fully_addressable", True):
        return np.asarray(a)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))
