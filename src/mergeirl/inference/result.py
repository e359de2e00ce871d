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

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

#: the derived per-draw policies of a Rao-Blackwellised posterior predictive: not posterior
#: draws, so neither posterior.nc nor the draws of posterior.npz hold them
PREDICTIVE = "policy_predictive"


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


def write_model_posterior(run: Path | str, result: Posterior, *, bounds: np.ndarray,
                          N: np.ndarray) -> Path:
    """Write only ``posterior_model-NAME.npz`` of ``result`` (a model fitted beside the main
    one: the report draws it side by side, nothing else reads it)."""
    from mergeirl import runfolder as rf
    from mergeirl.io import save_npz_uncompressed

    light = _light(_arrays(result, bounds, N))
    return save_npz_uncompressed(Path(run) / f"{rf.MODEL_POSTERIOR_PREFIX}{result.model}.npz",
                                 **light)


def _arrays(result: Posterior, bounds: np.ndarray, N: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of ``posterior.npz``: the result's, its model and method, bounds, counts."""
    return {"method": np.array(result.method), "model": np.array(result.model),
            **result.arrays(), "bounds": np.asarray(bounds), "counts": np.asarray(N)}


def _light(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays of ``posterior_model-NAME.npz``: all but the draws."""
    return {k: v for k, v in arrays.items() if not k.endswith("_draws")}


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
    from mergeirl.io import remove, save_npz_uncompressed, write_json

    run = Path(run)
    summary = result.summary()
    summary.update({"bounds": np.asarray(bounds).tolist(),
                    "n_traj": np.asarray(n_traj).tolist(),
                    "frames_per_task": np.asarray(N).sum(axis=(1, 2)).astype(int).tolist()})
    summary.update(extra or {})
    arrays = _arrays(result, bounds, N)
    # draws are incompressible: zlib took 6 s of the demo's infer for a tenth of the size
    save_npz_uncompressed(run / rf.POSTERIOR_NPZ, **arrays)
    # the latest fit of each model stays beside it, for the report's side-by-side figures
    save_npz_uncompressed(run / f"{rf.MODEL_POSTERIOR_PREFIX}{result.model}.npz",
                          **_light(arrays))
    draws = getattr(result, "draws", None)
    nc = run / rf.POSTERIOR_NC
    if draws is not None:
        from mergeirl.inference import netcdf

        values = {k: v for k, v in draws.values.items() if k != PREDICTIVE}
        tree = netcdf.datatree(values, draws.stats, counts=N, vehicles=vehicles,
                               attrs={"model": result.model, "method": result.method,
                                      "seed": int(summary.get("seed", 0))})
        netcdf.write(nc, tree)
    elif nc.exists():
        remove(nc)  # a sampler's file would not describe this result (staged)
    write_json(run / rf.SUMMARY_JSON, summary)
    return {**summary, "posterior": str(run / rf.POSTERIOR_NPZ)}


@dataclass(frozen=True)
class SamplerResult:
    """The result of any model sampled by the shared NUTS driver
    (:mod:`mergeirl.inference.nuts`): the posterior mean policy and reward, every draw, and
    the diagnostics of :func:`mergeirl.inference.diagnostics.nuts_convergence` over the
    policy entries of every visited state and every sampled scale."""

    model: str
    draws: Any  # nuts.Draws
    policy_mean: np.ndarray
    reward_mean: np.ndarray
    policy_chains: np.ndarray
    monitored: np.ndarray  # (K, 3) section, state, action
    diagnostics: dict[str, Any]
    settings: dict[str, Any]
    extra: dict[str, Any]

    method = "mcmc"

    @property
    def policy(self) -> np.ndarray:
        """The policy predictions use: the posterior mean (the posterior predictive)."""
        return self.policy_mean

    @property
    def policy_draws(self) -> np.ndarray:
        return np.asarray(self.draws.values["policy"])

    @property
    def seconds(self) -> float:
        return float(self.draws.seconds)

    def summary(self) -> dict[str, Any]:
        from mergeirl.inference import diagnostics as dg

        st = self.draws.settings
        n = int(st.chains * st.draws)
        out: dict[str, Any] = {
            "model": self.model, "method": self.method, "sampler": "nuts",
            "seed": int(self.draws.seed), "chains": int(st.chains), "warmup": int(st.warmup),
            "draws": int(st.draws), "samples": n, "max_tree_depth": int(st.max_tree_depth),
            "ess": self.diagnostics.get("policy_ess_min"), "max_weight": None,
            "log_evidence": None, "seconds": self.seconds,
            "samples_per_second": n / max(self.seconds, 1e-9),
            "sampler_stats": dg.sampler_stats(self.draws.stats, st.max_tree_depth),
            "diagnostics": self.diagnostics,
            "settings": self.settings, **self.extra,
        }
        if (w := dg.strict_warning(self.diagnostics)) is not None:
            out["warning"] = w
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``posterior.npz``: means, per-chain means, every policy and reward
        draw (float32), the monitored entries' traces."""
        pi = self.policy_draws
        mon = self.monitored
        out = {"reward_mean": self.reward_mean, "policy": self.policy,
               "policy_mean": self.policy_mean, "policy_chains": self.policy_chains,
               "policy_draws": pi.astype(np.float32),
               "reward_draws": np.asarray(self.draws.values["reward"], dtype=np.float32),
               "policy_trace": pi[:, :, mon[:, 0], mon[:, 1], mon[:, 2]].astype(np.float32),
               "monitored": mon}
        for name in self.draws.scale_names:
            out[f"{name}_trace"] = np.asarray(self.draws.values[name])
        return out


def sampler_result(model: str, draws: Any, N: np.ndarray, *, settings: dict[str, Any],
                   extra: dict[str, Any] | None = None) -> SamplerResult:
    """Assemble a :class:`SamplerResult` from the driver's draws and the counts fitted."""
    from mergeirl.inference import diagnostics as dg

    mon = dg.monitored_entries(np.asarray(N), min_visits=1)
    pi = np.asarray(draws.values["policy"])
    scales = {name: np.asarray(draws.values[name]) for name in draws.scale_names}
    diag = dg.nuts_convergence(pi[:, :, mon[:, 0], mon[:, 1], mon[:, 2]], scales, draws.stats,
                               draws.settings.max_tree_depth)
    diag["monitor_min_visits"] = 1
    # the posterior predictive: Rao-Blackwellised at unvisited cells where the model can
    pred = PREDICTIVE if PREDICTIVE in draws.values else "policy"
    chains = draws.chain_means(pred)
    return SamplerResult(model=model, draws=draws, policy_mean=chains.mean(axis=0),
                         reward_mean=draws.mean("reward"), policy_chains=chains,
                         monitored=mon, diagnostics=diag, settings=settings, extra=extra or {})
