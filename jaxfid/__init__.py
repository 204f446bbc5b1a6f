"""jaxfid: analytical flight-simulator fidelity assessment at Monte Carlo scale.

The method is Hess & Siwakosit, "Assessment of Flight Simulator Fidelity in Multiaxis
Tasks Including Visual Cue Quality", J. Aircraft 38(4), 2001.  Modules follow the
paper's blocks: :mod:`notation`, :mod:`vehicle`, :mod:`motion`, :mod:`pilot`,
:mod:`network`/:mod:`loop` (assembly), :mod:`hqsf`, :mod:`inverse`, :mod:`configs`,
:mod:`discrete`, :mod:`visual_cue`, :mod:`rollout`, :mod:`metric`, :mod:`stability`,
:mod:`remnant`, :mod:`calibrate`, :mod:`cli`.
"""

__version__ = "0.1.0"

from .devices import set_cpu_codegen as _set_cpu_codegen

_set_cpu_codegen()  # before jax starts its backend: XLA reads XLA_FLAGS once (jaxfid.devices.CPU_XLA_FLAGS)

import jax as _jax  # noqa: E402

from .devices import unrolled_threefry_on_cpu as _unrolled_threefry  # noqa: E402

_unrolled_threefry()  # the noise's hash, 2x faster on a CPU (same bits: jaxfid.devices)

# float64 is the reference precision of jaxfid (SPEC 11); float32 is a per-run option.
_jax.config.update("jax_enable_x64", True)
