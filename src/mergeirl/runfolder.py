"""File names of a run folder and the loaders every stage uses (docs/design.md, "Stages").

| file | written by |
| --- | --- |
| trajectories.parquet | extract |
| mdp.npz + mdp.json | extract |
| extract.json | extract |
| sections.json | sections |
| posterior.npz + summary.json | infer |
| evaluation.json | evaluate |
| report.html + *.png + report.json | report |

Every loader here turns a missing, truncated, garbled or incomplete file into one
:class:`~mergeirl.errors.InputError` line naming it and the stage that writes it; each
reads the active stage's own staged copy of a file it wrote (:func:`mergeirl.io.current`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mergeirl.errors import InputError
from mergeirl.io import current, read_json
from mergeirl.mdp import MDP
from mergeirl.statespace import StateSpace
from mergeirl.tasks import ROAD, check_bounds, parse_road, whole_road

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


#: The stage that writes each file (for the messages of the loaders).
WRITER = {TRAJECTORIES: "extract", MDP_NPZ: "extract", MDP_JSON: "extract",
          EXTRACT_JSON: "extract", SECTIONS_JSON: "sections", POSTERIOR_NPZ: "infer",
          SUMMARY_JSON: "infer", EVALUATION_JSON: "evaluate"}


def _need(run: Path, name: str, stage: str) -> Path:
    path = run / name
    if not current(path).exists():
        raise InputError(f"{path}: not found (run `mergeirl {stage}` first)")
    return path


def _rerun(path: Path) -> str:
    stage = WRITER.get(path.name)
    return f" (re-run `mergeirl {stage}`)" if stage else ""


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200] or type(exc).__name__


def load_npz(path: Path | str, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (no pickles); a truncated or garbled file, or one
    without the ``required`` arrays, raises InputError naming it."""
    path = Path(path)
    src = current(path)
    if not src.is_file():
        raise InputError(f"{path}: not found{_rerun(path).replace('re-run', 'run')}")
    try:
        with np.load(src, allow_pickle=False) as f:
            out = {k: np.array(f[k]) for k in f.files}
    except Exception as exc:  # zipfile, zlib, ValueError, OSError, EOFError: a damaged file
        raise InputError(f"{path}: cannot read ({_short(exc)}){_rerun(path)}") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"{path}: no {', '.join(map(repr, missing))}{_rerun(path)}")
    return out


def read_record(path: Path | str, keys: Sequence[str] = (),
                types: dict[str, type | tuple[type, ...]] | None = None) -> dict[str, Any]:
    """A run-folder JSON object with ``keys`` present (and of ``types``, where given);
    anything else raises InputError naming the file and the stage that writes it."""
    path = Path(path)
    data = read_json(path)
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(f"{path}: no {', '.join(map(repr, missing))}{_rerun(path)}")
    for k, tp in (types or {}).items():
        if k in data and data[k] is not None and not isinstance(data[k], tp):
            raise InputError(f"{path}: {k!r} has the wrong type "
                             f"({type(data[k]).__name__}){_rerun(path)}")
    return data


def read_summary(run: Path | str) -> dict[str, Any]:
    """``summary.json`` (infer): model, method and the fit's ``settings`` table."""
    return read_record(Path(run) / SUMMARY_JSON, ("method", "settings"),
                       {"method": str, "model": str, "settings": dict, "bounds": list,
                        "diagnostics": dict, "model_comparison": dict})


def read_sections(run: Path | str) -> dict[str, Any]:
    """``sections.json`` (sections): its ``bounds`` checked to tile the road."""
    path = Path(run) / SECTIONS_JSON
    data = read_record(path, ("bounds",), {"config": dict, "raw_bounds": list,
                                           "road_profile": dict, "scores": dict,
                                           "method": str})
    try:
        b = check_bounds(data["bounds"])
    except (InputError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: {_short(exc)}{_rerun(path)}") from None
    if not np.all(np.isfinite(b)):
        raise InputError(f"{path}: section bounds must be finite numbers{_rerun(path)}")
    return data


def read_evaluation(run: Path | str) -> dict[str, Any]:
    """``evaluation.json`` (evaluate): the held-out scores."""
    return read_record(Path(run) / EVALUATION_JSON, ("heldout",), {"heldout": dict,
                                                                   "config": dict})


def load_statespace(run: Path | str) -> StateSpace:
    """The state space recorded in ``mdp.json``."""
    path = _need(require_run(run), MDP_JSON, "extract")
    meta = read_record(path, ("statespace",), {"statespace": dict})
    try:
        return StateSpace.from_dict(meta["statespace"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}{_rerun(path)}") from None


def load_trajectories(run: Path | str) -> pd.DataFrame:
    run = require_run(run)
    path = _need(run, TRAJECTORIES, "extract")
    try:
        df = pd.read_parquet(current(path))
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise InputError(f"{path}: cannot read parquet ({_short(exc)}){_rerun(path)}") from None
    missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"{path}: missing columns {missing}{_rerun(path)}")
    for c in ("vehicle", "trajectory", "frame", "state", "action"):
        if not pd.api.types.is_integer_dtype(df[c]):
            raise InputError(f"{path}: column {c!r} is {df[c].dtype}, not integers{_rerun(path)}")
    for c in ("y", "vel", "gap", "relvel", "accel"):
        if not pd.api.types.is_numeric_dtype(df[c]) or pd.api.types.is_bool_dtype(df[c]):
            raise InputError(f"{path}: column {c!r} is {df[c].dtype}, not numbers{_rerun(path)}")
    return df


def load_mdp(run: Path | str) -> MDP:
    run = require_run(run)
    npz = _need(run, MDP_NPZ, "extract")
    meta_path = _need(run, MDP_JSON, "extract")
    meta = read_record(meta_path, ("statespace",), {"statespace": dict})
    T = load_npz(npz, ("T",))["T"]
    ss = load_statespace(run)
    if T.shape != (ss.n_states, ss.n_actions, ss.n_states):
        raise InputError(f"{npz}: T has shape {T.shape}, expected "
                         f"{(ss.n_states, ss.n_actions, ss.n_states)}{_rerun(npz)}")
    if not np.issubdtype(T.dtype, np.floating) or not np.all(np.isfinite(T)) or np.any(T < 0) \
            or not np.allclose(T.sum(axis=-1), 1.0, atol=1e-6):
        raise InputError(f"{npz}: T is not a transition model (rows of probabilities "
                         f"summing to 1){_rerun(npz)}")
    try:
        gamma, dt = float(meta.get("gamma", 0.99)), float(meta.get("dt", 0.1))
    except (TypeError, ValueError):
        raise InputError(f"{meta_path}: 'gamma' and 'dt' must be numbers{_rerun(meta_path)}") from None
    if not (0 < gamma < 1 and dt > 0):
        raise InputError(f"{meta_path}: gamma {gamma} must be in (0, 1) and dt {dt} positive"
                         f"{_rerun(meta_path)}")
    return MDP(T=T, statespace=ss, gamma=gamma, dt=dt)


def load_road(run: Path | str) -> tuple[float, float]:
    """The road window (ft) the run was extracted with (``mdp.json``'s ``road``); runs
    extracted before the window was an option have the thesis's 0-1200 ft."""
    run = require_run(run)
    path = run / MDP_JSON
    road = read_json(path).get("road") if current(path).exists() else None
    if road is None:
        return ROAD
    try:
        return parse_road(road)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def load_bounds(run: Path | str) -> np.ndarray:
    """Section bounds from ``sections.json``, or the whole road window as one task when
    there is none."""
    run = require_run(run)
    path = run / SECTIONS_JSON
    if not current(path).exists():
        return whole_road(load_road(run))
    return check_bounds(read_sections(run)["bounds"])
