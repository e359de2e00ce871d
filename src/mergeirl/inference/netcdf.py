"""An ArviZ-readable posterior: ``posterior.nc`` (netCDF4 groups, written with arviz-base).

Groups (ArviZ's InferenceData schema, Kumar et al. 2019): ``posterior`` (every derived
quantity per chain and draw: ``policy`` and ``reward`` (section, state, action), the
model's scales), ``sample_stats`` (NUTS: ``acceptance_rate``, ``diverging``, ``energy``,
``n_steps``, ``tree_depth``, ``step_size``), ``log_likelihood`` (``vehicle``: each held
vehicle's log-likelihood per draw, for PSIS-LOO by vehicle) and ``observed_data``
(``frames``: each vehicle's number of frames on the road, and ``counts`` (section, state,
action)).  Read it with ``xarray.open_datatree(path)`` (or ``arviz.from_netcdf``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mergeirl.tasks import section_of

NETCDF_ENGINE = "h5netcdf"


@dataclass(frozen=True)
class VehicleCounts:
    """Each vehicle's state-action counts per section, sparse: ``entry[e]`` indexes the
    flattened (section, state, action), ``count[e]`` how often, ``vehicle_index[e]`` whose."""

    vehicles: np.ndarray  # (V,) vehicle ids
    entry: np.ndarray  # (E,)
    count: np.ndarray  # (E,)
    vehicle_index: np.ndarray  # (E,)
    frames: np.ndarray  # (V,) frames on the road

    @classmethod
    def of(cls, traj: pd.DataFrame, bounds: np.ndarray, n_states: int, n_actions: int
           ) -> VehicleCounts:
        """From car-A frames (``vehicle``, ``y``, ``state``, ``action``) and section bounds;
        frames off the sections feed no one."""
        m = section_of(traj["y"].to_numpy(np.float64), np.asarray(bounds))
        keep = m >= 0
        veh = traj["vehicle"].to_numpy()[keep]
        flat = ((m[keep] * n_states + traj["state"].to_numpy()[keep]) * n_actions
                + traj["action"].to_numpy()[keep]).astype(np.int64)
        vehicles, vi = np.unique(veh, return_inverse=True)
        pair = vi.astype(np.int64) * (len(bounds) * n_states * n_actions) + flat
        uniq, count = np.unique(pair, return_counts=True)
        size = len(bounds) * n_states * n_actions
        return cls(vehicles=vehicles, entry=uniq % size, count=count.astype(np.float64),
                   vehicle_index=uniq // size,
                   frames=np.bincount(vi, minlength=vehicles.size).astype(np.int64))

    def loglik(self, policy_draws: np.ndarray, floor: float = 1e-300) -> np.ndarray:
        """Each vehicle's log-likelihood (chains, draws, V) under policy draws (chains,
        draws, M, S, A)."""
        from scipy import sparse

        C, D = policy_draws.shape[:2]
        flat = policy_draws.reshape(C * D, -1)
        # the log of each policy entry once (M S A of them), not of every (vehicle, entry)
        # pair: the counts matrix (vehicles x entries) then sums them per vehicle
        logp = np.log(np.maximum(flat, floor))
        owner = sparse.csr_matrix((self.count, (self.vehicle_index, self.entry)),
                                  shape=(self.vehicles.size, flat.shape[1]))
        return np.asarray(owner @ logp.T).T.reshape(C, D, self.vehicles.size)


def datatree(posterior: dict[str, np.ndarray], stats: dict[str, np.ndarray], *,
             counts: np.ndarray, vehicles: VehicleCounts | None = None,
             dims: dict[str, list[str]] | None = None, attrs: dict[str, Any] | None = None
             ) -> Any:
    """The DataTree of a sampler's draws (module doc); ``posterior`` maps names to (chains,
    draws, ...) arrays, ``stats`` numpyro's extra fields (chains, draws)."""
    import arviz_base as az

    names = {"accept_prob": "acceptance_rate", "diverging": "diverging", "energy": "energy",
             "num_steps": "n_steps", "adapt_state.step_size": "step_size"}
    sample_stats = {names[k]: np.asarray(v) for k, v in stats.items() if k in names}
    if "n_steps" in sample_stats:
        sample_stats["tree_depth"] = np.ceil(np.log2(sample_stats["n_steps"] + 1)).astype(np.int64)
    groups: dict[str, dict[str, np.ndarray]] = {
        "posterior": {k: np.asarray(v, dtype=np.float32) if np.asarray(v).ndim > 3 else v
                      for k, v in posterior.items()},
        "sample_stats": sample_stats,
        "observed_data": {"counts": np.asarray(counts)},
    }
    all_dims = {"policy": ["section", "state", "action"], "reward": ["section", "state", "action"],
                "counts": ["section", "state", "action"], **(dims or {})}
    coords: dict[str, Any] = {}
    if vehicles is not None and "policy" in posterior:
        groups["log_likelihood"] = {"vehicle_loglik": vehicles.loglik(np.asarray(posterior["policy"]))}
        groups["observed_data"]["frames"] = vehicles.frames
        all_dims.update(vehicle_loglik=["vehicle"], frames=["vehicle"])
        coords["vehicle"] = np.asarray(vehicles.vehicles)
    dt = az.from_dict(groups, dims=all_dims, coords=coords or None)
    for k, v in (attrs or {}).items():
        dt.attrs[k] = v
    return dt


def write(path: Path | str, tree: Any) -> Path:
    """Write a DataTree as netCDF4, atomically (a temporary file, then a rename)."""
    from mergeirl.io import write_with  # staged with the rest of the infer stage

    return write_with(Path(path), lambda tmp: tree.to_netcdf(tmp, engine=NETCDF_ENGINE))
