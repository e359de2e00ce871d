"""The extract stage: NGSIM files -> car A's trajectories and the tabular MDP (thesis Ch. 2).

:func:`extract_run` reads the files (:func:`mergeirl.ngsim.read_frames`), builds car A's
frames with their leader (:func:`mergeirl.features.car_a_frames`), discretises them with a
:class:`~mergeirl.statespace.StateSpace` (Tables 2.1/2.2), samples the transition model
(Fig 2.5, :func:`mergeirl.dynamics.transition_model`) and writes a run folder:

* ``trajectories.parquet`` -- one row per car-A frame, columns
  :data:`mergeirl.runfolder.TRAJECTORY_COLUMNS`;
* ``mdp.npz`` (T, gamma, dt, bin edges) and ``mdp.json`` (state space, provenance);
* ``extract.json`` -- what was read and dropped, and the frames per state (coverage).

Everything is read and computed before the first file is written, so a failure leaves
the run folder as it was.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mergeirl import __version__, provenance, runfolder
from mergeirl.errors import InputError
from mergeirl.features import car_a_frames
from mergeirl.io import save_npz, write_json, write_parquet
from mergeirl.mdp import DT
from mergeirl.ngsim import read_frames
from mergeirl.options import Options, option
from mergeirl.statespace import StateSpace
from mergeirl.statespace import get as get_statespace
from mergeirl.tasks import ROAD, format_road, parse_road

#: The frames-table columns the extract stage needs.
READ_COLUMNS = ("vehicle", "frame", "local_y", "length", "vel", "acc", "lane", "preceding",
                "space_headway")


@dataclass(frozen=True)
class ExtractOptions(Options):
    """``[extract]``: which frames are car A's and how the MDP is built (thesis Ch. 2)."""

    TABLE = "extract"

    lane: int = option(6, ge=1, help="car A's lane")
    location: str = option("i-80", help="Location kept from a combined csv")
    statespace: str = option("thesis", metavar="NAME|FILE.toml",
                             help="state space: thesis, fine, or a TOML file of bin edges")
    default_length: float = option(14.0, gt=0, metavar="FT",
                                   help="leader length in ft used where NGSIM gives 0")
    n_samples: int = option(1000, ge=1, flag="--samples", metavar="N",
                            help="transition-model samples per state and action (Fig 2.5)")
    seed: int = option(0, ge=0, help="seed of the transition model")
    gamma: float = option(0.99, gt=0, lt=1, cli=False, help="discount factor of the MDP")
    road: str = option(format_road(ROAD), metavar="LO,HI",
                       help="car A's road window in ft (Local_Y), read by every later stage; "
                            "frames outside it feed no task")

    def check(self) -> None:
        parse_road(self.road)  # an OptionError naming the option as the user wrote it


def _statespace(spec: str | StateSpace | None) -> StateSpace:
    return spec if isinstance(spec, StateSpace) else get_statespace(spec)


def label(car: pd.DataFrame, ss: StateSpace) -> pd.DataFrame:
    """Car-A frames with their discrete ``state`` and ``action`` (Tables 2.1/2.2) added,
    columns in :data:`~mergeirl.runfolder.TRAJECTORY_COLUMNS` order."""
    out = car.copy()
    out["state"] = ss.state_of(out["gap"].to_numpy(), out["relvel"].to_numpy())
    out["action"] = ss.action_of(out["accel"].to_numpy())
    return out[list(runfolder.TRAJECTORY_COLUMNS)]


@provenance.stage("extract", ExtractOptions)
def extract_run(inputs: Sequence[Path | str], run: Path | str, *,
                options: ExtractOptions | None = None, progress: bool = True,
                **overrides: Any) -> dict[str, Any]:
    """Extract car A's trajectories and the MDP from NGSIM files into the run folder ``run``.

    The settings are ``options`` (default :class:`ExtractOptions`'s) with ``overrides``
    (its field names: ``lane``, ``location``, ``statespace`` -- a name, a TOML file or a
    :class:`~mergeirl.statespace.StateSpace` --, ``default_length``, ``n_samples``, ``seed``,
    ``gamma``) replacing them; a bad value raises InputError naming the option.
    ``inputs`` are native or combined-csv NGSIM files (see :mod:`mergeirl.ngsim`; csv rows
    are kept for ``location``); car A is every vehicle in ``lane`` with a leader
    (:mod:`mergeirl.features`, gap with ``default_length`` for zero lengths).  The transition
    model takes ``n_samples`` samples per (state, action) with ``seed`` (Fig 2.5, dt = 0.1 s).
    Returns the content written to ``extract.json``: rows_read, lane_rows,
    duplicates_dropped, rows_dropped (rows left out by the reader, by reason: exact and
    differing duplicates, other locations), own_leader_rows, dropped (car-A frames, by
    reason), vehicles, trajectories, frames,
    frames_per_state, states_visited, config.
    """
    t_start = time.perf_counter()
    files = [Path(inputs)] if isinstance(inputs, str | Path) else [Path(p) for p in inputs]
    if not files:
        raise InputError("extract: give at least one input file")
    for p in files:
        if not p.exists():
            raise InputError(f"{p}: file not found")
        if not p.is_file():
            raise InputError(f"{p}: not a file")
    run = Path(run)
    if run.exists() and not run.is_dir():
        raise InputError(f"{run}: exists and is not a folder")
    space = overrides.pop("statespace", None) if isinstance(overrides.get("statespace"),
                                                             StateSpace) else None
    if isinstance(overrides.get("statespace"), Path):  # a TOML file of bin edges
        overrides["statespace"] = str(overrides["statespace"])
    opts = ExtractOptions.make(overrides, label=str, base=options or ExtractOptions())
    ss = space if space is not None else _statespace(opts.statespace)
    lane, location, default_length = opts.lane, opts.location, opts.default_length
    n_samples, seed, gamma = opts.n_samples, opts.seed, opts.gamma

    frames, stats = read_frames(files, location=location, columns=READ_COLUMNS,
                                progress=progress)
    t_read = time.perf_counter()
    lane_rows = int((frames["lane"].to_numpy() == lane).sum())
    if lane_rows == 0:
        lanes = np.unique(frames["lane"].to_numpy())
        raise InputError(f"{files[0]}: no rows in lane {lane} (lanes found: "
                         f"{', '.join(map(str, lanes[:20]))})")
    car, dropped = car_a_frames(frames, lane=lane, default_length=default_length)
    del frames
    if car.empty:
        raise InputError(f"{files[0]}: no lane-{lane} frame has a leader in the same frame "
                         f"(dropped: {dropped})")
    traj = label(car, ss)
    road = parse_road(opts.road)
    y = traj["y"].to_numpy()
    if not np.any((y >= road[0]) & (y < road[1])):
        raise InputError(f"road: no car-A frame lies in the road window {opts.road} ft (car A's "
                         f"frames lie at {np.nanmin(y):.1f}-{np.nanmax(y):.1f} ft)")
    t_features = time.perf_counter()

    from mergeirl.dynamics import transition_model  # imported late: a heavy, separate stage

    T = transition_model(ss, traj["gap"].to_numpy(), traj["relvel"].to_numpy(),
                         n_samples=n_samples, seed=seed, dt=DT)
    t_dynamics = time.perf_counter()

    # A native file has no Location column: record that the option did not apply (None).
    config = {"inputs": [str(p) for p in files], "lane": lane, "location": stats.location,
              "statespace": ss.name, "default_length": float(default_length), "road": list(road),
              "n_samples": n_samples, "seed": seed, "gamma": float(gamma), "dt": DT}
    per_state = np.bincount(traj["state"].to_numpy(), minlength=ss.n_states)
    summary: dict[str, Any] = {
        "rows_read": stats.rows_read,
        "rows_scanned": stats.rows_scanned,
        "lane_rows": lane_rows,
        "duplicates_dropped": stats.duplicates_dropped,
        "duplicates_differing": stats.duplicates_differing,
        "rows_dropped": stats.dropped,
        "own_leader_rows": stats.own_leader,
        "dropped": dropped,
        "vehicles": int(traj["vehicle"].nunique()),
        "trajectories": int(traj["trajectory"].nunique()),
        "frames": int(len(traj)),
        "frames_per_state": per_state.tolist(),
        "states_visited": int((per_state > 0).sum()),
        "frames_per_action": np.bincount(traj["action"].to_numpy(),
                                         minlength=ss.n_actions).tolist(),
        "formats": list(stats.formats),
        "periods": list(stats.periods),
        "periods_by": list(stats.periods_by),
        "id_stride": stats.id_stride,
        "config": config,
    }
    mdp_meta = {"statespace": ss.to_dict(), "gamma": float(gamma), "dt": DT,
                "n_samples": n_samples, "seed": seed, "inputs": config["inputs"], "lane": lane,
                "location": stats.location, "default_length": float(default_length),
                "road": list(road),
                "frames": int(len(traj))}

    run.mkdir(parents=True, exist_ok=True)
    write_parquet(run / runfolder.TRAJECTORIES, traj,
                  metadata={"mergeirl_config": _json(config)})
    save_npz(run / runfolder.MDP_NPZ, T=T, gamma=np.float64(gamma), dt=np.float64(DT),
             gap_edges=ss.gap_edges, relvel_edges=ss.relvel_edges, accel_edges=ss.accel_edges,
             frames_per_state=per_state)
    write_json(run / runfolder.MDP_JSON, mdp_meta)
    summary["seconds"] = {"read": round(t_read - t_start, 3),
                          "features": round(t_features - t_read, 3),
                          "dynamics": round(t_dynamics - t_features, 3),
                          "total": round(time.perf_counter() - t_start, 3)}
    write_json(run / runfolder.EXTRACT_JSON, summary)
    return {**summary, "mergeirl_version": __version__}


def _json(obj: Any) -> str:
    import json

    return json.dumps(obj, sort_keys=True)
