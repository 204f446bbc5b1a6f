"""Test setup (STYLE 8, diffrax's test conftest): jaxfid's runtime configured here, once --
float64 JAX, the CPU code-generation choices, one device (tests that need several run a
subprocess) -- headless matplotlib, tests/ importable."""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

from jaxfid.runtime import configure  # noqa: E402

RUNTIME = configure(devices=1)

# the shared independent reference model (tests/reference_loop.py) is imported by name
sys.path.insert(0, os.path.dirname(__file__))
