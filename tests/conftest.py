"""Shared test fixtures: the location of ``../shared/data`` and the persistent JAX compile cache."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

import sfs_jax  # noqa: F401  (sets the XLA:CPU workaround before any computation runs)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

# Compiled XLA programs are reused between test runs (``.jax_cache/`` is git-ignored).  Under
# pytest-xdist (``-n 2``) each worker keeps its own folder: JAX writes a cache entry in place,
# without a lock, so one worker could read another's half-written program.  ``sfs-jax`` run
# in-process by some tests keeps this setting (:func:`sfs_jax.apps.commands.setup_jax_cache`).
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
jax.config.update("jax_compilation_cache_dir", str(REPO / ".jax_cache" / (_WORKER or "main")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def shared_data_dir(*parts: str) -> Path:
    """``../shared/data[/parts...]`` beside the clone; skips the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data not found (CI places it beside the clone)")
    if not path.exists():
        pytest.skip(f"{path} not found in ../shared/data")
    return path


@pytest.fixture
def x64():
    """float64 for the test (gradient checks), and the setting as it was afterwards."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The ``../shared/data`` folder; tests using it skip when it is absent."""
    return shared_data_dir()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop each test module's compiled programs when it ends (the fitter's in-process cache and
    JAX's): one pytest process runs every module, and holding all their executables grew it
    until a persistent-cache write aborted late in a CI run.  Later modules reload what they
    share from the persistent cache on disk."""
    yield
    from sfs_jax.fitting.stages import clear_compiled

    clear_compiled()
    jax.clear_caches()
