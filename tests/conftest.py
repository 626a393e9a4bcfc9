"""Fixtures shared by the test files: the quick session, validated and rendered once, and
what a test that starts nodes needs (``tests/nodes.py``): its own session name, an
environment for its child processes, and the stopping of any node it left running."""

from __future__ import annotations

import os
from pathlib import Path

# Where no NVIDIA device is, the cuda backend's kernels run in numba's CUDA simulator, so
# the GPU code is tested here too (issue 15). Set before numba is first imported; `auto`
# never picks the simulator, and a test environment's own setting wins.
if not any(Path("/dev").glob("nvidia[0-9]*")):
    os.environ.setdefault("NUMBA_ENABLE_CUDASIM", "1")

import pytest  # noqa: E402

from acquisition.config import SessionConfig, builtin_config_path, load_config
from acquisition.session.simulation import session_physics
from drivers.sim.cache import RenderedSession, render_session
from tests.nodes import REPO, reap_nodes, session_name


@pytest.fixture(scope="session")
def quick_config() -> SessionConfig:
    """``acquisition/configs/quick.toml``: 6 volumes of 5 transmits, unit B offset and drifting."""
    return load_config(builtin_config_path("quick"))


@pytest.fixture(scope="session")
def quick_rendered(quick_config, tmp_path_factory) -> RenderedSession:
    """The quick session's channel data and truth, rendered once into a private cache."""
    return render_session(session_physics(quick_config), root=tmp_path_factory.mktemp("ulaop-cache"))


@pytest.fixture
def session(request) -> str:
    """This test's own session name (zenoh-legal, unique per test and run)."""
    return session_name(request.node.nodeid)


@pytest.fixture
def env(tmp_path) -> dict:
    """The environment of a test's child nodes: the source tree, a private render cache."""
    return {**os.environ, "ULAOP_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(REPO)}


@pytest.fixture(autouse=True)
def _stop_leftover_nodes():
    yield
    reap_nodes()
