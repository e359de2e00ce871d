"""File names of a run folder and the loaders every stage uses (docs/design.md, "Stages").

| file | written by |
| --- | --- |
| trajectories.parquet | extract |
| mdp.npz + mdp.json | extract |
| extract.json | extract |
| sections.json | sections |
| posterior.npz + summary.json | infer |
| evaluation.json | evaluate |
| report.html + *.png | report |
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mergeirl.errors import InputError
from mergeirl.io import read_json
from mergeirl.mdp import MDP
from mergeirl.statespace import StateSpace
from mergeirl.tasks import check_bounds, whole_road

TRAJECTORIES = "trajectories.parquet"
MDP_NPZ = "mdp.npz"
MDP_JSON = "mdp.json"
EXTRACT_JSON = "extract.json"
SECTIONS_JSON = "sections.json"
POSTERIOR_NPZ = "posterior.npz"
POSTERIOR_NC = "posterior.nc"
# posterior_model-NAME.npz: the latest posterior of each model (the report compares them)
MODEL_POSTERIOR_PREFIX = "posterior_model-"
SUMMARY_JSON = "summary.json"
EVALUATION_JSON = "evaluation.json"
REPORT_HTML = "report.html"
CONFIG_TOML = "config.toml"

TRAJECTORY_COLUMNS = ("vehicle", "trajectory", "frame", "y", "vel", "gap", "relvel", "accel",
                      "state", "action")


def require_run(run: Path | str) -> Path:
    run = Path(run)
    if not run.is_dir():
        raise InputError(f"{run}: run folder not found")
    return run


def _need(run: Path, name: str, stage: str) -> Path:
    path = run / name
    if not path.exists():
        raise InputError(f"{path}: not found (run `mergeirl {stage}` first)")
    return path


def load_trajectories(run: Path | str) -> pd.DataFrame:
    run = require_run(run)
    path = _need(run, TRAJECTORIES, "extract")
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise InputError(f"{path}: cannot read parquet ({exc})") from None
    missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"{path}: missing columns {missing}")
    return df


def load_mdp(run: Path | str) -> MDP:
    run = require_run(run)
    npz = _need(run, MDP_NPZ, "extract")
    meta = read_json(_need(run, MDP_JSON, "extract"))
    with np.load(npz) as f:
        if "T" not in f:
            raise InputError(f"{npz}: no transition model T")
        T = np.array(f["T"])
    ss = StateSpace.from_dict(meta["statespace"])
    if T.shape != (ss.n_states, ss.n_actions, ss.n_states):
        raise InputError(f"{npz}: T has shape {T.shape}, expected {(ss.n_states, ss.n_actions, ss.n_states)}")
    return MDP(T=T, statespace=ss, gamma=float(meta.get("gamma", 0.99)), dt=float(meta.get("dt", 0.1)))


def load_bounds(run: Path | str) -> np.ndarray:
    """Section bounds from ``sections.json``, or the whole road as one task when there is none."""
    run = require_run(run)
    path = run / SECTIONS_JSON
    if not path.exists():
        return whole_road()
    data = read_json(path)
    if "bounds" not in data:
        raise InputError(f"{path}: no 'bounds'")
    try:
        return check_bounds(data["bounds"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
