"""Posterior inference for the hierarchical multitask IRL model (thesis Ch. 4 and beyond).

Two methods share one interface:

* ``"lw"`` -- the thesis's likelihood weighting from the prior (Figs 4.4-4.6), streamed
  (:mod:`mergeirl.inference.lw`);
* ``"mcmc"`` -- a sampler whose chains mix on what the data identify
  (:mod:`mergeirl.inference.mcmc`), the default.

``fit`` works on arrays (a notebook user, or ``evaluate`` refitting on training vehicles);
``infer_run`` reads and writes a run folder.  Both results expose ``policy``,
``policy_mean``, ``reward_mean`` (tasks x states x actions), ``c_mean`` (tasks) and
``summary()``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.mdp import MDP

METHODS = ("mcmc", "lw")
DEFAULT_METHOD = "mcmc"


def fit(method: str, N: np.ndarray, n_traj: np.ndarray, mdp: MDP, **options: Any) -> Any:
    """Fit the model to per-task counts ``N`` (M, S, A) with ``method`` in :data:`METHODS`."""
    if method == "lw":
        from mergeirl.inference import lw

        return lw.fit(N, n_traj, mdp, **options)
    if method == "mcmc":
        from mergeirl.inference import mcmc

        return mcmc.fit(N, n_traj, mdp, **options)
    raise InputError(f"unknown inference method {method!r} (choose {', '.join(METHODS)})")


def infer_run(run: Path | str, method: str = DEFAULT_METHOD, **options: Any) -> dict[str, Any]:
    """Run inference on a run folder; writes ``posterior.npz`` and ``summary.json``."""
    if method == "lw":
        from mergeirl.inference import lw

        return lw.lw_run(run, **options)
    if method == "mcmc":
        from mergeirl.inference import mcmc

        return mcmc.mcmc_run(run, **options)
    raise InputError(f"unknown inference method {method!r} (choose {', '.join(METHODS)})")
