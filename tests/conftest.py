"""Strict test settings (STYLE.md habit 7): rank promotion raises; float64 per module on demand."""

import os

# The suite's time is mostly XLA:CPU compiling the implicit steps' derivative graphs (tens of
# seconds each) that then run for a fraction of a second. LLVM's backend optimisation level
# changes how fast that code runs, not what it computes (XLA's HLO passes still run), so tests
# compile at level 0: about a third less compile time. Set before JAX creates its CPU client;
# subprocesses started by tests inherit it (they append their own flags).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import numpy as np
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Enable float64 for one test and restore the previous setting afterwards."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def pytest_collection_modifyitems(config, items):
    """Run the ``slow``-marked tests first (a stable sort): with ``pytest -n 2`` the longest jobs
    then start at once on both workers instead of one of them landing last (the suite's wall time
    on CI is the longer worker's)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
