"""What every inference method returns, and the one writer of its run-folder files.

Every result (:class:`~mergeirl.inference.lw.LWResult`,
:class:`~mergeirl.inference.thesis.mcmc.MCMCResult`, ...) has the small interface of
:class:`Posterior`: the point policy used for scoring and prediction, the posterior mean
policy and reward (tasks x states x actions), ``summary()`` (the JSON of ``summary.json``:
``model``, ``method``, ``seed``, ``seconds``, ``settings`` and the method's own figures) and
``arrays()`` (the arrays of ``posterior.npz``).  Samplers also carry ``policy_draws``
(chains, draws, M, S, A).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Posterior(Protocol):
    @property
    def model(self) -> str: ...

    @property
    def method(self) -> str: ...

    @property
    def policy(self) -> np.ndarray: ...

    @property
    def policy_mean(self) -> np.ndarray: ...

    @property
    def reward_mean(self) -> np.ndarray: ...

    def summary(self) -> dict[str, Any]: ...

    def arrays(self) -> dict[str, np.ndarray]: ...


def write_posterior(run: Path | str, result: Posterior, *, bounds: np.ndarray, N: np.ndarray,
                    n_traj: np.ndarray, extra: dict[str, Any] | None = None,
                    vehicles: Any = None) -> dict[str, Any]:
    """Write ``posterior.npz`` and ``summary.json`` of ``result`` (atomically), and, for a
    sampler, ``posterior.nc`` (:mod:`mergeirl.inference.netcdf`; each vehicle's
    log-likelihood when ``vehicles``, a :class:`~mergeirl.inference.netcdf.VehicleCounts`,
    is given); returns the summary written, with ``posterior`` (its path) added.

    Both files record the sections and counts the fit used, so that later stages can tell
    whether they still match the run.
    """
    from mergeirl import runfolder as rf
    from mergeirl.io import save_npz, write_json

    run = Path(run)
    summary = result.summary()
    summary.update({"bounds": np.asarray(bounds).tolist(),
                    "n_traj": np.asarray(n_traj).tolist(),
                    "frames_per_task": np.asarray(N).sum(axis=(1, 2)).astype(int).tolist()})
    summary.update(extra or {})
    save_npz(run / rf.POSTERIOR_NPZ, method=np.array(result.method),
             model=np.array(result.model), **result.arrays(), bounds=np.asarray(bounds),
             counts=np.asarray(N))
    draws = getattr(result, "draws", None)
    nc = run / rf.POSTERIOR_NC
    if draws is not None:
        from mergeirl.inference import netcdf

        tree = netcdf.datatree(draws.values, draws.stats, counts=N, vehicles=vehicles,
                               attrs={"model": result.model, "method": result.method,
                                      "seed": int(summary.get("seed", 0))})
        netcdf.write(nc, tree)
    elif nc.exists():
        nc.unlink()  # a sampler's file would not describe this result
    write_json(run / rf.SUMMARY_JSON, summary)
    return {**summary, "posterior": str(run / rf.POSTERIOR_NPZ)}
