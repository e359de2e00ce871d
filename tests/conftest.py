"""Shared fixtures. The plain helpers they wrap live in helpers.py."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from helpers import synthetic_run, tiny_counts, tiny_mdp
from mergeirl.mdp import MDP


@pytest.fixture
def make_synthetic_run() -> Callable[..., dict]:
    """``make_synthetic_run(path, **options)`` writes a valid synthetic run folder (see
    ``helpers.synthetic_run``) and returns what it drew (trajectories, truth, T)."""
    return synthetic_run


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A complete synthetic run folder (trajectories, MDP, sections, posterior, summary)."""
    run = tmp_path / "run"
    run.mkdir()
    synthetic_run(run)
    return run


@pytest.fixture
def mdp() -> MDP:
    """The small 3 x 3-state, 7-action MDP of ``helpers.tiny_mdp``."""
    return tiny_mdp()


@pytest.fixture
def counts(mdp: MDP):
    """Action counts ``(N, pi)`` drawn from two random per-section policies on ``mdp``."""
    return tiny_counts(mdp)


@pytest.fixture(scope="session")
def shared_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One complete synthetic run folder for the whole session, for tests that only read it
    (or stop before anything writes). Use ``run_dir`` for a folder of the test's own."""
    run = tmp_path_factory.mktemp("shared") / "run"
    run.mkdir()
    synthetic_run(run)
    return run
