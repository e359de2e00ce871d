"""Where IRL must beat counting: the models compared, learning curves, unseen cells, calibration.

A user fits an IRL model instead of counting actions per state because rewards generalise:
preferences learned where data are plentiful should predict what drivers do where data are
thin or absent, and the posterior should say how sure it is.  This module measures that,
every score on held-out *vehicles* with its standard error over vehicles
(:mod:`mergeirl.scoring`):

* the models (:data:`MODELS`): ``structured`` (the value-space model,
  :mod:`mergeirl.inference.structured`), ``smooth_bc`` (the same smooth pooled prior on the
  logits with the values switched off: what the IRL part adds), ``thesis`` (the thesis's
  model by NUTS, posterior mean) and ``thesis_lw`` (by likelihood weighting), ``bc``
  (behaviour cloning per section, its Dirichlet smoothing tuned by cross-validation on the
  training vehicles), ``bc_pooled`` (the same over the whole road), ``uniform``; and with
  a simulator's truth, ``truth``;
* :func:`learning_curve`: every model trained on 2, 5, 10, 25 and 100% of the training
  vehicles (nested, seeded subsets), scored on the same held-out vehicles;
* :func:`unseen_cells`: a seeded 10% of the visited (section, state) cells removed from
  training, the held-out frames in them scored;
* :func:`cross_validate`: K folds by vehicle;
* calibration (:mod:`mergeirl.calibration`) of every sampled model.

Every posterior predictive is the posterior mean policy (the MAP of the structured model
scores worse than behaviour cloning where data are thin; its posterior mean does not).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from mergeirl import calibration, scoring
from mergeirl.errors import InputError
from mergeirl.mdp import MDP
from mergeirl.tasks import check_bounds, section_of, task_counts, whole_road

if TYPE_CHECKING:
    from mergeirl.inference.backends import SideProcess

#: every model the comparison can fit, in the order of evaluation.json
MODELS = ("structured", "smooth_bc", "thesis", "thesis_lw", "bc", "bc_pooled", "uniform")
#: the default set (likelihood weighting is the reference for speed, not for prediction)
DEFAULT_MODELS = ("structured", "smooth_bc", "thesis", "bc", "bc_pooled", "uniform")
BASELINES = ("bc", "bc_pooled")
CURVE_FRACTIONS = (0.02, 0.05, 0.1, 0.25, 1.0)
UNSEEN_SHARE = 0.1
# (model, method, fixed options) of the IRL entries
IRL = {"structured": ("structured", "mcmc", {}),
       "smooth_bc": ("structured", "mcmc", {"values": False}),
       "thesis": ("thesis", "mcmc", {}),
       "thesis_lw": ("thesis", "lw", {})}
LOO_DRAWS = 250  # per chain, for PSIS-LOO by vehicle
#: the entries a side process fits (:func:`submit_side`): the thesis's NUTS, single-threaded
SIDE_ENTRIES = tuple(name for name, (model, method, _) in IRL.items()
                     if (model, method) == ("thesis", "mcmc"))


def parse_models(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"structured,bc"`` -> ('structured', 'bc'); unknown names raise InputError."""
    names = [p.strip() for p in text.split(",")] if isinstance(text, str) else list(text)
    names = [n for n in names if n]
    bad = [n for n in names if n not in MODELS]
    if bad or not names:
        raise InputError(f"models: must be a comma-separated list of {', '.join(MODELS)}, "
                         f"got {text!r}")
    return tuple(dict.fromkeys(names))


@dataclass(frozen=True)
class Fitted:
    """One model fitted on training vehicles: its predictive policy (M, S, A) on ``bounds``,
    its posterior draws of the policy (chains, draws, M, S, A) where sampled, and notes."""

    policy: np.ndarray
    bounds: np.ndarray
    draws: np.ndarray | None = None
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    #: per-draw policies whose mean is ``policy`` (Rao-Blackwellised at unvisited cells for
    #: the structured model), for the Monte Carlo error; None: ``draws``
    mean_draws: np.ndarray | None = None


Fitter = Callable[..., Any]


def _say(progress: bool, msg: str) -> None:
    if progress:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()


NUTS_KEYS = ("chains", "warmup", "draws")


def irl_options(name: str, settings: dict[str, dict[str, Any]],
                nuts: Mapping[str, int] | None = None) -> tuple[str, str, dict[str, Any]]:
    """(model, method, fit options) of IRL entry ``name``: ``settings[name]`` (e.g. the run's
    recorded settings), the entry's fixed options, and ``nuts`` (chains, warmup, draws
    per chain) for a NUTS fit."""
    model, method, fixed = IRL[name]
    opts = {**settings.get(name, {}), **fixed}
    if method == "mcmc":
        opts.update(nuts_overrides(nuts))
    return model, method, opts


def nuts_overrides(nuts: Mapping[str, int] | None) -> dict[str, int]:
    """The positive entries of ``nuts`` among chains, warmup and draws (0 keeps a model's own);
    other keys raise ValueError."""
    nuts = dict(nuts or {})
    bad = sorted(set(nuts) - set(NUTS_KEYS))
    if bad:
        raise ValueError(f"nuts overrides: unknown {bad}, expected {NUTS_KEYS}")
    return {k: int(v) for k, v in nuts.items() if v and int(v) > 0}


def fit_irl(fitter: Fitter, model: str, method: str, train: pd.DataFrame, mdp: MDP,
            bounds: np.ndarray, options: dict[str, Any], *, seed: int, progress: bool
            ) -> tuple[Any, dict[str, Any]]:
    """Fit an IRL model to the training frames, applying the structured model's estimated
    overdispersion (``dispersion = "estimate"``: temper / phi, phi from these frames).
    Returns (the fit, ``{"dispersion", "power"}`` where it was estimated, else {})."""
    S, A = mdp.n_states, mdp.n_actions
    N, n_traj = task_counts(train, bounds, S, A)
    opts = dict(options)
    note: dict[str, Any] = {}
    if model == "structured" and opts.get("dispersion", "estimate") == "estimate":
        disp = calibration.dispersion(train, bounds, S, A)
        opts["phi"] = disp["phi"]
        note = {"dispersion": disp, "power": float(opts.get("temper", 1.0)) / disp["phi"]}
    return fit_counts(fitter, model, method, N, n_traj, mdp, opts, seed=seed,
                      progress=progress), note


def fit_counts(fitter: Fitter, model: str, method: str, N: np.ndarray, n_traj: np.ndarray,
               mdp: MDP, options: dict[str, Any], *, seed: int, progress: bool) -> Any:
    """``fitter`` on the counts (M, S, A) and trajectory pieces (M,) with ``options`` (their
    ``seed`` and ``progress`` give way to the arguments)."""
    opts = {k: v for k, v in options.items() if k not in ("seed", "progress")}
    return fitter(method, N, n_traj, mdp, model=model, seed=seed, progress=progress, **opts)


def _draws_of(result: Any) -> np.ndarray | None:
    d = getattr(result, "policy_draws", None)
    if d is None:
        return None
    d = np.asarray(d)
    return d if d.ndim == 5 else None


def _predictive_of(result: Any) -> np.ndarray | None:
    """A sampler result's Rao-Blackwellised per-draw policies (chains, draws, M, S, A);
    None where its model derives none (the posterior draws then serve)."""
    from mergeirl.inference.result import PREDICTIVE

    values = getattr(getattr(result, "draws", None), "values", None)
    if not isinstance(values, Mapping) or PREDICTIVE not in values:
        return None
    d = np.asarray(values[PREDICTIVE])
    return d if d.ndim == 5 else None


def fit_models(train: pd.DataFrame, mdp: MDP, bounds: Any, names: Sequence[str], *,
               fitter: Fitter, settings: dict[str, dict[str, Any]], seed: int = 0,
               nuts: Mapping[str, int] | None = None, progress: bool = False,
               reuse: dict[str, Fitted] | None = None, side: SideProcess | None = None,
               pending: dict[str, Pending] | None = None) -> dict[str, Fitted]:
    """Fit each model of ``names`` on ``train`` (frames with y, state, action, vehicle,
    trajectory); ``reuse`` supplies fits already made on the same frames.  With ``side``
    (a :class:`mergeirl.inference.backends.SideProcess`; ``fitter`` must then be picklable)
    the thesis's NUTS fits run there while this process fits the others: the same numbers,
    in about the time of the longer of the two.  ``pending``: fits on the same frames already
    submitted (:func:`submit_side`)."""
    b = check_bounds(bounds)
    S, A = mdp.n_states, mdp.n_actions
    road = whole_road((float(b[0, 0]), float(b[-1, 1])))
    out: dict[str, Fitted] = {}
    N, _ = task_counts(train, b, S, A)
    n_vehicles = train["vehicle"].nunique()
    pending = dict(pending or {})
    if side is not None:
        pending.update(submit_side(side, train, mdp, b, [n for n in names if n not in pending],
                                   fitter=fitter, settings=settings, seed=seed, nuts=nuts,
                                   progress=progress, reuse=reuse))
    for name in names:
        if reuse and name in reuse:
            out[name] = reuse[name]
            continue
        if name in pending:
            continue
        t0 = time.perf_counter()
        if name == "uniform":
            out[name] = Fitted(np.full((b.shape[0], S, A), 1.0 / A), b)
        elif name in ("bc", "bc_pooled"):
            bb = b if name == "bc" else road
            tuned = scoring.tune_smoothing(train, bb, S, A, seed=seed)
            Nb = N if name == "bc" else task_counts(train, bb, S, A)[0]
            out[name] = Fitted(scoring.bc_policy(Nb, tuned["smoothing"]), bb,
                               seconds=time.perf_counter() - t0, info=tuned)
        else:
            model, method, opts = irl_options(name, settings, nuts)
            _say(progress, f"evaluate: fitting {name} ({model}, {method}) on {n_vehicles} vehicles")
            out[name] = _fitted(*fit_irl(fitter, model, method, train, mdp, b, opts, seed=seed,
                                         progress=progress), b, t0)
    for name in names:
        if name not in out:
            handle, t0 = pending[name]
            out[name] = _fitted(handle.result(), {}, b, t0)
    return {name: out[name] for name in names}


#: a fit submitted to a side process and the time it was submitted
Pending = tuple[Any, float]


def submit_side(side: SideProcess | None, train: pd.DataFrame, mdp: MDP, bounds: Any,
                names: Sequence[str], *, fitter: Fitter, settings: dict[str, dict[str, Any]],
                seed: int = 0, nuts: Mapping[str, int] | None = None, progress: bool = False,
                reuse: dict[str, Fitted] | None = None) -> dict[str, Pending]:
    """Start the thesis's NUTS fits among ``names`` on ``train`` in ``side`` (none without
    one), for :func:`fit_models`'s ``pending``: they run while this process works on."""
    names = [n for n in names if n in SIDE_ENTRIES and not (reuse and n in reuse)]
    if side is None or not names:
        return {}
    N, n_traj = task_counts(train, check_bounds(bounds), mdp.n_states, mdp.n_actions)
    out: dict[str, Pending] = {}
    for name in names:
        model, method, opts = irl_options(name, settings, nuts)
        _say(progress, f"evaluate: fitting {name} ({model}, {method}) on "
                       f"{train['vehicle'].nunique()} vehicles, in a second process")
        out[name] = (side.submit(fit_counts, fitter, model, method, N, n_traj, mdp, opts,
                                 seed=seed, progress=False), time.perf_counter())
    return out


def _fitted(res: Any, info: dict[str, Any], b: np.ndarray, t0: float) -> Fitted:
    """A fit's :class:`Fitted`, with its diagnostics and scales in ``info``."""
    summary = getattr(res, "summary", None)
    if callable(summary):
        s = summary()
        info["diagnostics"] = s.get("diagnostics")
        if "scales" in s:
            info["scales"] = s["scales"]
    return Fitted(np.asarray(res.policy_mean), b, _draws_of(res), time.perf_counter() - t0,
                  info, _predictive_of(res))


def per_vehicle(fits: dict[str, Fitted], test: pd.DataFrame, vehicles: np.ndarray,
                truth: dict[str, np.ndarray] | None = None
                ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each model's per-vehicle (summed log-likelihood, frames) on ``test``."""
    out = {name: scoring.by_vehicle(f.policy, test, f.bounds, vehicles) for name, f in fits.items()}
    if truth is not None:
        out["truth"] = scoring.by_vehicle(truth["policies"], test, truth["bounds"], vehicles)
    return out


def _frames_on(frames: pd.DataFrame, bounds: np.ndarray) -> pd.DataFrame:
    """The frames inside the span of ``bounds`` (so that every model scores the same ones)."""
    y = frames["y"].to_numpy()
    return frames.loc[(y >= bounds[0, 0]) & (y < bounds[-1, 1])]


def policy_errors(fits: dict[str, Fitted], truth: dict[str, np.ndarray], frames: pd.DataFrame
                  ) -> dict[str, float]:
    """Visit-weighted Hellinger distance of each model's policy from the truth's (Eq 3.1)."""
    return {name: scoring.policy_error(f.policy, f.bounds, truth["policies"], truth["bounds"], frames)
            for name, f in fits.items()}


def learning_curve(train: pd.DataFrame, test: pd.DataFrame, mdp: MDP, bounds: Any,
                   names: Sequence[str], *, fitter: Fitter, settings: dict[str, dict[str, Any]],
                   seed: int = 0, nuts: Mapping[str, int] | None = None,
                   fractions: Sequence[float] = CURVE_FRACTIONS,
                   truth: dict[str, np.ndarray] | None = None,
                   full: dict[str, Fitted] | None = None, progress: bool = False,
                   design_seed: int | None = None, side: SideProcess | None = None
                   ) -> list[dict[str, Any]]:
    """Scores of every model trained on nested, seeded fractions of the training vehicles,
    all on the same held-out vehicles; ``full`` are the fits on every training vehicle.
    ``design_seed`` (default ``seed``) draws the subsets, ``seed`` seeds the fits; ``side``:
    as in :func:`fit_models`."""
    b = check_bounds(bounds)
    test = _frames_on(test, b)
    vehicles = np.unique(test["vehicle"].to_numpy())
    train_ids = np.unique(train["vehicle"].to_numpy())
    order = np.random.default_rng([seed if design_seed is None else design_seed, 15]
                                  ).permutation(train_ids)
    out = []
    for frac in fractions:
        if not 0 < frac <= 1:
            raise InputError(f"curve fractions must be in (0, 1], got {frac}")
        n = int(np.clip(np.ceil(frac * train_ids.size), 2, train_ids.size))
        sub = train.loc[np.isin(train["vehicle"].to_numpy(), order[:n])]
        _say(progress, f"evaluate: learning curve at {frac:g} ({n} training vehicles)")
        fits = fit_models(sub, mdp, b, names, fitter=fitter, settings=settings, seed=seed,
                          nuts=nuts, progress=progress,
                          reuse=full if n == train_ids.size else None, side=side)
        pv = per_vehicle(fits, test, vehicles, truth)
        table = scoring.score_table(pv, BASELINES)
        row: dict[str, Any] = {"fraction": float(frac), "vehicles": n,
                               "frames": int(len(sub)), **table}
        if truth is not None:
            row["policy_error"] = policy_errors(fits, truth, sub)
            if "bc" in pv:
                row["gap_closed"] = gap_closed_table(pv)
        out.append(row)
    return out


def gap_closed_table(pv: dict[str, tuple[np.ndarray, np.ndarray]], base: str = "bc"
                     ) -> dict[str, Any]:
    """``{"vs": base, "scores": {MODEL: {"share", "se"}}}``: the share of ``base``'s gap to
    the true policies that each other model closes, with its standard error over held-out
    vehicles (:func:`mergeirl.scoring.gap_closed`); ``pv`` is :func:`per_vehicle`'s, with the
    truth."""
    ll_b, ll_t = pv[base][0], pv["truth"][0]
    return {"vs": base, "scores": {name: scoring.gap_closed(ll, ll_b, ll_t)
                                   for name, (ll, _) in pv.items() if name not in (base, "truth")}}


@dataclass(frozen=True)
class UnseenDesign:
    """The cells removed from training (``m * S + s``), the training frames kept, the held-out
    frames in the removed cells and the number of visited cells."""

    removed: np.ndarray
    kept: pd.DataFrame
    scored: pd.DataFrame
    visited: int


def unseen_design(train: pd.DataFrame, test: pd.DataFrame, mdp: MDP, bounds: Any, *,
                  seed: int = 0, share: float = UNSEEN_SHARE) -> UnseenDesign:
    """A seeded ``share`` of the visited (section, state) cells of ``train`` removed."""
    b = check_bounds(bounds)
    S = mdp.n_states

    def cells(frames: pd.DataFrame) -> np.ndarray:  # m * S + s, -1 off the road
        m = section_of(frames["y"].to_numpy(), b)
        return np.where(m >= 0, m * S + frames["state"].to_numpy(), -1)

    cell_tr = cells(train)
    visited = np.unique(cell_tr[cell_tr >= 0])
    k = max(1, int(round(share * visited.size)))
    rng = np.random.default_rng([seed, 16])
    removed = np.sort(rng.choice(visited, size=k, replace=False))
    return UnseenDesign(removed, train.loc[~np.isin(cell_tr, removed)],
                        test.loc[np.isin(cells(test), removed)], int(visited.size))


def unseen_cells(train: pd.DataFrame, test: pd.DataFrame, mdp: MDP, bounds: Any,
                 names: Sequence[str], *, fitter: Fitter, settings: dict[str, dict[str, Any]],
                 seed: int = 0, nuts: Mapping[str, int] | None = None,
                 share: float = UNSEEN_SHARE,
                 truth: dict[str, np.ndarray] | None = None, progress: bool = False,
                 design_seed: int | None = None, design: UnseenDesign | None = None,
                 side: SideProcess | None = None,
                 pending: dict[str, Pending] | None = None) -> dict[str, Any]:
    """Remove a seeded ``share`` of the visited (section, state) cells from training, fit
    every model, and score the held-out frames in the removed cells.  ``design_seed``
    (default ``seed``) draws the cells (:func:`unseen_design`; ``design``: drawn already),
    ``seed`` seeds the fits: refits with another ``seed`` on the same cells measure the
    fits' Monte Carlo spread.  ``side``, ``pending``: as in :func:`fit_models`."""
    b = check_bounds(bounds)
    S = mdp.n_states
    if design is None:
        design = unseen_design(train, test, mdp, b, share=share,
                               seed=seed if design_seed is None else design_seed)
    k = design.removed.size
    scored = design.scored
    vehicles = np.unique(scored["vehicle"].to_numpy())
    _say(progress, f"evaluate: unseen cells ({k} of {design.visited} removed)")
    fits = fit_models(design.kept, mdp, b, names, fitter=fitter, settings=settings, seed=seed,
                      nuts=nuts, progress=progress, side=side, pending=pending)
    table = scoring.score_table(per_vehicle(fits, scored, vehicles, truth), BASELINES)
    return {"cells_removed": int(k), "cells_visited": design.visited,
            "removed": [[int(c // S), int(c % S)] for c in design.removed],
            "heldout_frames": int(len(scored)), "share": share, **table,
            "mcse": mcse_table(fits, scored, mdp, table.get("focus"))}


def mcse_table(fits: dict[str, Fitted], frames: pd.DataFrame, mdp: MDP,
               focus: dict[str, Any] | None = None) -> dict[str, Any]:
    """``{"scores": {MODEL: MCSE}, "focus": {OTHER: MCSE of the difference}}``: the Monte
    Carlo standard error of each sampled model's score on ``frames``
    (:func:`mergeirl.scoring.predictive_mcse` over the per-draw policies whose mean was
    scored, ``Fitted.mean_draws`` where the model Rao-Blackwellises; 0 for a model without
    draws) and of the focus model's paired differences (independent fits: the root sum of
    squares)."""
    S, A = mdp.n_states, mdp.n_actions
    out: dict[str, float] = {}
    for name, f in fits.items():
        draws = f.draws if f.mean_draws is None else f.mean_draws
        if draws is None:
            out[name] = 0.0
            continue
        counts, _ = task_counts(frames, f.bounds, S, A)
        out[name] = scoring.predictive_mcse(draws, counts)
    table: dict[str, Any] = {"scores": out}
    if focus is not None and focus.get("model") in out:
        m0 = out[focus["model"]]
        table["focus"] = {name: float(np.hypot(m0, out[name])) for name in focus["vs"]
                          if name in out}
    return table


def cross_validate(traj: pd.DataFrame, mdp: MDP, bounds: Any, names: Sequence[str], *,
                   folds: int, fitter: Fitter, settings: dict[str, dict[str, Any]], seed: int = 0,
                   nuts: Mapping[str, int] | None = None,
                   truth: dict[str, np.ndarray] | None = None,
                   progress: bool = False, design_seed: int | None = None,
                   side: SideProcess | None = None) -> dict[str, Any]:
    """K-fold cross-validation by vehicle: every vehicle is held out once, and the scores
    pool every vehicle's held-out log-likelihood.  ``design_seed`` (default ``seed``) draws
    the folds, ``seed`` seeds the fits; ``side``: as in :func:`fit_models`."""
    b = check_bounds(bounds)
    frames = _frames_on(traj, b)
    vehicles = np.unique(frames["vehicle"].to_numpy())
    fold_of = scoring.vehicle_folds(vehicles, folds, seed if design_seed is None else design_seed)
    fold = fold_of[np.searchsorted(vehicles, frames["vehicle"].to_numpy())]
    # every vehicle is scored in one fold only, so the folds' per-vehicle arrays add up
    table: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for f in range(folds):
        _say(progress, f"evaluate: fold {f + 1} of {folds}")
        fits = fit_models(frames.loc[fold != f], mdp, b, names, fitter=fitter,
                          settings=settings, seed=seed, nuts=nuts, progress=progress, side=side)
        for name, (ll, n) in per_vehicle(fits, frames.loc[fold == f], vehicles, truth).items():
            ll0, n0 = table.get(name, (0.0, 0.0))
            table[name] = (ll0 + ll, n0 + n)
    return {"folds": folds, **scoring.score_table(table, BASELINES)}


def brake_actions(mdp: MDP) -> np.ndarray:
    """The actions whose acceleration interval lies below zero (car A brakes)."""
    ss = mdp.statespace
    return np.nonzero(ss.action_center(np.arange(ss.n_actions)) < 0)[0]


def vehicle_loglik_draws(draws: np.ndarray, bounds: np.ndarray, frames: pd.DataFrame,
                         max_draws: int = LOO_DRAWS) -> np.ndarray:
    """Per-draw, per-vehicle log-likelihood (chains, draws, V) of ``frames`` under policy
    draws (chains, draws, M, S, A); at most ``max_draws`` evenly spaced draws per chain."""
    from mergeirl.inference.netcdf import VehicleCounts

    D, S, A = draws.shape[1], draws.shape[3], draws.shape[4]
    keep_d = np.unique(np.linspace(0, D - 1, min(D, max_draws)).astype(np.int64))
    return VehicleCounts.of(frames, bounds, S, A).loglik(draws[:, keep_d])


def calibrate(fits: dict[str, Fitted], train: pd.DataFrame, test: pd.DataFrame, mdp: MDP, *,
              seed: int = 0, loo: bool = True) -> dict[str, Any]:
    """Coverage, persistence and (for the structured model) PSIS-LOO of every sampled model
    on the held-out vehicles; the first of structured, thesis, smooth_bc leads the block."""
    brake = brake_actions(mdp)
    by_model: dict[str, Any] = {}
    for name, f in fits.items():
        entry: dict[str, Any] = {"persistence": calibration.persistence(f.policy, f.bounds, test)}
        if f.draws is not None:
            phi = float(f.info.get("dispersion", {}).get("phi", 1.0))
            D = f.draws.shape[0] * f.draws.shape[1]
            entry.update(calibration.coverage(f.draws.reshape(D, *f.draws.shape[2:]), f.bounds,
                                              test, phi=phi, brake_actions=brake, seed=seed))
            if loo and name == "structured":
                entry["loo"] = calibration.loo(vehicle_loglik_draws(f.draws, f.bounds, train))
        by_model[name] = entry
    lead = next((n for n in ("structured", "thesis", "smooth_bc")
                 if n in by_model and "coverage_90" in by_model[n]), None)
    out: dict[str, Any] = {"model": lead, "by_model": by_model}
    if lead is not None:
        e = by_model[lead]
        out.update({k: e.get(k) for k in ("coverage_50", "coverage_90", "brake_coverage_50",
                                          "brake_coverage_90", "cells", "phi")})
    return out
