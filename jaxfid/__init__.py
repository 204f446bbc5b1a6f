"""jaxfid: analytical flight-simulator fidelity assessment at Monte Carlo scale.

The method is Hess & Siwakosit, "Assessment of Flight Simulator Fidelity in Multiaxis
Tasks Including Visual Cue Quality", J. Aircraft 38(4), 2001.

Layers, data flowing one way (``README.md``, Layout): :mod:`jaxfid.config` (configurations,
shared constants, validators) -> :mod:`jaxfid.model` (the paper's blocks) ->
:mod:`jaxfid.discrete` -> :mod:`jaxfid.kernel` (the scan) -> :mod:`jaxfid.estimate`
(HQSF, metric, stability) -> :mod:`jaxfid.studies` (engine, store, Table 3, sweeps,
remnant, calibration) -> :mod:`jaxfid.plots` -> :mod:`jaxfid.cli`.

Importing jaxfid changes nothing outside it: no environment variable, no jax setting,
no lowering.  :func:`jaxfid.runtime.configure` does that, when asked (the CLI and the
front door's functions call it with its defaults).
"""

__version__ = "0.1.0"
