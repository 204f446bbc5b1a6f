"""Test setup (STYLE 8): float64 JAX, headless matplotlib, tests/ importable."""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# the shared independent reference model (tests/reference_loop.py) is imported by name
sys.path.insert(0, os.path.dirname(__file__))
