"""How well the fitted model predicts vehicles it never saw, against baselines and the truth.

The vehicles of a run are split, seeded, into training and held-out sets (by vehicle, so
no held-out car contributes a single frame to any fit).  Every model that is scored is
fitted on the training vehicles only:

* ``model`` -- the multitask IRL fit, one task per section (thesis Ch. 4), refitted with the
  run's method and options;
* ``pooled`` -- one shared IRL policy for the whole road (a single task over the span of the
  sections, the run's road window, by default 0-1200 ft): the
  "no tasks" hypothesis the thesis argues against;
* ``empirical`` -- per-section, per-state action frequencies with Dirichlet smoothing
  (behaviour cloning, no rewards);
* ``uniform`` -- every action 1/A.

Scores on the held-out frames that lie on the road: log-likelihood per step
(mean log pi_m(a|s)) and action accuracy (argmax_a pi_m(a|s) == observed a).  With a
simulator's ``truth.json``: the true policies' score on the same held-out frames, the
policy error (visit-weighted Hellinger distance, Eq 3.1, between fitted and true policies
at each visited state, matched by road position) and the section-bound error.
"""

from __future__ import annotations

import contextlib
import functools
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from mergeirl import provenance
from mergeirl.errors import InputError
from mergeirl.generalise import DEFAULT_MODELS, MODELS, parse_models
from mergeirl.io import read_json, write_json
from mergeirl.mdp import MDP
from mergeirl.options import OptionError, Options, option
from mergeirl.runfolder import (
    EVALUATION_JSON,
    SECTIONS_JSON,
    SUMMARY_JSON,
    load_bounds,
    load_mdp,
    load_trajectories,
    require_run,
)
from mergeirl.scoring import policy_error  # noqa: F401 (re-exported)
from mergeirl.sections import find_bounds

if TYPE_CHECKING:
    from mergeirl.inference.backends import SideProcess

# heldout_split and score_policy live in tasks (inference's model comparison uses them too)
from mergeirl.tasks import (  # noqa: F401
    PROB_FLOOR,
    check_bounds,
    heldout_split,
    score_policy,
    section_of,
    task_counts,
    whole_road,
)


def uniform_policy(n_tasks: int, n_states: int, n_actions: int) -> np.ndarray:
    """pi(a|s) = 1/A everywhere."""
    return np.full((n_tasks, n_states, n_actions), 1.0 / n_actions)


def empirical_policy(N: np.ndarray, smoothing: float = 1.0) -> np.ndarray:
    """Behaviour cloning: the posterior mean of pi_m(.|s) under a symmetric Dirichlet(smoothing)
    prior given the counts ``N`` (M, S, A), i.e. (N + smoothing) / (N_s + A smoothing)."""
    if smoothing <= 0:
        raise InputError(f"smoothing: must be positive, got {smoothing}")
    N = np.asarray(N, dtype=np.float64)
    return (N + smoothing) / (N.sum(axis=-1, keepdims=True) + N.shape[-1] * smoothing)


def bound_error(bounds: Any, true_bounds: Any) -> dict[str, Any]:
    """Section-bound error: max over fitted inner bounds of the distance (ft) to the nearest
    true inner bound (None when either side has no inner bound), and the count difference."""
    b, tb = check_bounds(bounds), check_bounds(true_bounds)
    inner, true_inner = b[1:, 0], tb[1:, 0]
    err = None
    if inner.size and true_inner.size:
        err = float(np.max(np.min(np.abs(inner[:, None] - true_inner[None, :]), axis=1)))
    elif not inner.size and not true_inner.size:
        err = 0.0
    return {"bound_error_ft": err, "count_difference": int(b.shape[0] - tb.shape[0]),
            "fitted_bounds": b.tolist(), "true_bounds": tb.tolist()}


def load_truth(path: Path | str) -> dict[str, np.ndarray]:
    """``bounds`` (M, 2) and ``policies`` (M, S, A) from a simulator's ``truth.json``."""
    path = Path(path)
    data = read_json(path)
    for key in ("bounds", "policies"):
        if key not in data:
            raise InputError(f"{path}: no '{key}'")
    try:
        bounds = check_bounds(data["bounds"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    policies = np.asarray(data["policies"], dtype=np.float64)
    if policies.ndim != 3 or policies.shape[0] != bounds.shape[0]:
        raise InputError(f"{path}: 'policies' must be sections x states x actions, got shape "
                         f"{policies.shape} for {bounds.shape[0]} sections")
    if not np.allclose(policies.sum(axis=-1), 1.0, atol=1e-6):
        raise InputError(f"{path}: 'policies' rows must sum to 1")
    return {"bounds": bounds, "policies": policies}


Fitter = Callable[..., Any]


def _default_fitter(method: str, N: np.ndarray, n_traj: np.ndarray, mdp: MDP, **options: Any) -> Any:
    from mergeirl.inference import fit

    return fit(N, n_traj, mdp, method=method, **options)


def _summary_of(result: Any) -> dict[str, Any]:
    summary = getattr(result, "summary", None)
    return dict(summary()) if callable(summary) else {}


def evaluate(traj: pd.DataFrame, mdp: MDP, bounds: Any, *, truth: dict[str, np.ndarray] | None = None,
             fraction: float = 0.2, split_seed: int = 0, method: str = "mcmc", smoothing: float = 1.0,
             fitter: Fitter | None = None, progress: bool = True,
             refind: Callable[[pd.DataFrame], Any] | None = None,
             compare_models: Sequence[str] = (), folds: int = 1, curve: bool = False,
             unseen: bool = True, calibrate: bool = True, refit_draws: int = 0,
             refit_chains: int = 0, refit_warmup: int = 0,
             settings: dict[str, dict[str, Any]] | None = None, second_process: bool = True,
             **fit_options: Any) -> dict[str, Any]:
    """Split ``traj`` by vehicle (``fraction`` held out, seeded by ``split_seed``), fit the
    model (per section) and the pooled model (whole road) on the training vehicles with
    ``method`` and ``fit_options`` (``seed`` among them seeds the fits), and score them, the
    empirical and uniform baselines (and, with ``truth``, the true policies) on the held-out
    vehicles.  ``fitter(method, N, n_traj, mdp, **options)`` defaults to
    :func:`mergeirl.inference.fit`.  With ``refind(train) -> bounds`` the sections are found
    again on the training vehicles alone (``bounds`` is then only reported, as
    ``bounds_all_vehicles``), so that held-out vehicles do not choose their own sections.
    ``compare_models`` names the models of :mod:`mergeirl.generalise` to fit and score on the same
    split (blocks ``cv``, ``unseen_cells``, ``calibration``, and with ``curve`` the learning
    curve; ``folds`` >= 2 makes ``cv`` K-fold by vehicle); ``settings[name]`` are an IRL
    entry's fit options (the run's model gets ``fit_options``); ``refit_draws``,
    ``refit_chains`` and ``refit_warmup`` > 0 set the draws per chain, the chains and the
    warm-up of every NUTS fit of the comparison and of the refits (0: each model's own).
    ``second_process``: the comparison's thesis NUTS fits run in a second process while this
    one fits the others (:class:`mergeirl.inference.backends.SideProcess`; the same numbers;
    only with the package's own ``fitter`` and two cores).  Returns the content of ``evaluation.json``.
    """
    fitter = fitter or _default_fitter
    # a fitter from outside the package may not pickle, or may keep state: it runs here
    second_process = second_process and getattr(fitter, "__module__", "") == __name__
    from mergeirl.generalise import nuts_overrides

    refit = nuts_overrides({"chains": refit_chains, "warmup": refit_warmup,
                            "draws": refit_draws})
    if method == "mcmc":
        fit_options = {**fit_options, **refit}
    b_all = check_bounds(bounds)
    b = b_all
    S, A = mdp.n_states, mdp.n_actions
    if truth is not None and truth["policies"].shape[1:] != (S, A):
        raise InputError(f"truth policies have {truth['policies'].shape[1:]} states x actions, "
                         f"the run's MDP has {(S, A)}")
    train, test = heldout_split(traj, fraction, split_seed)
    say = _say if progress else (lambda *_: None)
    if refind is not None:
        say(f"evaluate: finding the sections again on {train['vehicle'].nunique()} training vehicles")
        b = check_bounds(refind(train))

    N, n_traj = task_counts(train, b, S, A)
    say(f"evaluate: fitting {method} on {train['vehicle'].nunique()} training vehicles "
        f"({b.shape[0]} sections)")
    t0 = time.perf_counter()
    model, model_note = _fit(fitter, method, train, b, mdp, progress, fit_options)
    t_model = time.perf_counter() - t0

    road = whole_road((b[0, 0], b[-1, 1]))  # the sections tile the run's road window
    N1, n1 = task_counts(train, road, S, A)
    say(f"evaluate: fitting the pooled {method} model (one task, whole road)")
    t0 = time.perf_counter()
    pooled, _ = _fit(fitter, method, train, road, mdp, progress, fit_options)
    t_pooled = time.perf_counter() - t0

    policies: dict[str, tuple[np.ndarray, np.ndarray]] = {
        "model": (np.asarray(model.policy), b),
        "model_policy_mean": (np.asarray(model.policy_mean), b),
        "pooled": (np.asarray(pooled.policy), road),
        "empirical": (empirical_policy(N, smoothing), b),
        "uniform": (uniform_policy(b.shape[0], S, A), b),
    }
    if truth is not None:
        policies["truth"] = (truth["policies"], truth["bounds"])
    scores = {name: score_policy(pol, test, pb) for name, (pol, pb) in policies.items()}
    steps = {sc["steps"] for name, sc in scores.items() if name != "truth"}
    if steps == {0}:
        raise InputError("held-out vehicles have no frames on the road: nothing to score")

    out: dict[str, Any] = {
        "heldout": {name: sc["loglik_per_step"] for name, sc in scores.items()},
        "accuracy": {name: sc["accuracy"] for name, sc in scores.items()},
        "steps": {name: sc["steps"] for name, sc in scores.items()},
        "truth": None,
        "split": {
            "by": "vehicle",
            "fraction": fraction,
            "seed": split_seed,
            "train_vehicles": int(train["vehicle"].nunique()),
            "test_vehicles": int(test["vehicle"].nunique()),
            "train_frames": int(len(train)),
            "test_frames": int(len(test)),
            "test_vehicle_ids": np.unique(test["vehicle"].to_numpy()).tolist(),
        },
        "method": method,
        "fit_options": dict(fit_options),
        "smoothing": smoothing,
        "bounds": b.tolist(),
        "bounds_all_vehicles": b_all.tolist(),
        "bounds_from": "training vehicles" if refind is not None else "all vehicles (the run's)",
        "fits": {
            "model": {**_summary_of(model), "wall_seconds": t_model},
            "pooled": {**_summary_of(pooled), "wall_seconds": t_pooled},
        },
    }
    if truth is not None:
        errs = {name: policy_error(pol, pb, truth["policies"], truth["bounds"], traj)
                for name, (pol, pb) in policies.items() if name != "truth"}
        gap = None
        h = out["heldout"]
        if np.isfinite(h["truth"]) and h["truth"] != 0:
            gap = (h["truth"] - h["model"]) / abs(h["truth"])
        out["truth"] = {
            "policy_error": errs,
            "relative_gap_to_truth": gap,
            **bound_error(b, truth["bounds"]),
        }
    if compare_models:
        from mergeirl.generalise import SIDE_ENTRIES
        from mergeirl.inference.backends import side_process

        names = parse_models(compare_models)
        side = side_process(second_process and any(n in SIDE_ENTRIES for n in names))
        with side or contextlib.nullcontext():
            out.update(_comparison(train, test, traj, mdp, b, names, fitter=fitter,
                                   method=method, model=model, model_note=model_note,
                                   fit_options=fit_options,
                                   settings=settings or {}, truth=truth, folds=folds,
                                   curve=curve, unseen=unseen, calibrate=calibrate, nuts=refit,
                                   seed=int(fit_options.get("seed", 0)),
                                   split_seed=split_seed, progress=progress, side=side))
    return out


def _fit(fitter: Fitter, method: str, train: pd.DataFrame, bounds: np.ndarray, mdp: MDP,
         progress: bool, fit_options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The run's model refitted on the training frames, and its notes (the structured model
    with its estimated overdispersion, :func:`mergeirl.generalise.fit_irl`)."""
    if fit_options.get("model") == "structured":
        from mergeirl.generalise import fit_irl

        opts = {k: v for k, v in fit_options.items() if k not in ("model", "seed")}
        return fit_irl(fitter, "structured", method, train, mdp, bounds, opts,
                       seed=int(fit_options.get("seed", 0)), progress=progress)
    N, n_traj = task_counts(train, bounds, mdp.n_states, mdp.n_actions)
    return fitter(method, N, n_traj, mdp, progress=progress, **fit_options), {}


def _entry_of(fit_options: dict[str, Any], method: str) -> str | None:
    """The comparison's name for the run's (model, method), if it has one."""
    from mergeirl.generalise import IRL

    key = (fit_options.get("model", "thesis"), method)
    return next((n for n, (mo, me, fixed) in IRL.items() if (mo, me) == key and not fixed), None)


def _comparison(train: pd.DataFrame, test: pd.DataFrame, traj: pd.DataFrame, mdp: MDP,
                b: np.ndarray, names: Sequence[str], *, fitter: Fitter, method: str, model: Any,
                model_note: dict[str, Any],
                fit_options: dict[str, Any], settings: dict[str, dict[str, Any]],
                truth: dict[str, np.ndarray] | None, folds: int, curve: bool, unseen: bool,
                calibrate: bool, nuts: dict[str, int], seed: int, split_seed: int,
                progress: bool, side: SideProcess | None = None) -> dict[str, Any]:
    """The blocks ``cv``, ``curve``, ``unseen_cells`` and ``calibration`` (issue 15); the
    thesis's fits in ``side`` where given."""
    from mergeirl import generalise as gen
    from mergeirl import scoring

    names = gen.parse_models(names)
    settings = dict(settings)
    run_entry = _entry_of(fit_options, method)
    if run_entry is not None:
        settings[run_entry] = {k: v for k, v in fit_options.items() if k != "model"}
    reuse: dict[str, gen.Fitted] = {}
    if run_entry in names:
        reuse[run_entry] = gen.Fitted(np.asarray(model.policy_mean), b, gen._draws_of(model),
                                      0.0, model_note, gen._predictive_of(model))
    kw: dict[str, Any] = {"fitter": fitter, "settings": settings, "seed": seed, "nuts": nuts}
    t0 = time.perf_counter()
    # the thesis's fits on the training vehicles and on the unseen cells' frames start first,
    # in the second process, so that they run while this one fits the others
    early = gen.submit_side(side, train, mdp, b, names, reuse=reuse, progress=progress, **kw)
    design = gen.unseen_design(train, test, mdp, b, seed=split_seed) if unseen else None
    early_unseen = (gen.submit_side(side, design.kept, mdp, b, names, progress=progress, **kw)
                    if design is not None else {})
    fits = gen.fit_models(train, mdp, b, names, progress=progress, reuse=reuse, pending=early,
                          **kw)
    on = test.loc[(test["y"] >= b[0, 0]) & (test["y"] < b[-1, 1])]
    vehicles = np.unique(on["vehicle"].to_numpy())
    out: dict[str, Any] = {"models": list(names), "compare_draws": nuts.get("draws"),
                           "compare_nuts": dict(nuts) or None}
    if folds >= 2:
        out["cv"] = gen.cross_validate(traj, mdp, b, names, folds=folds, truth=truth,
                                       progress=progress, design_seed=split_seed, side=side,
                                       **kw)
    else:
        out["cv"] = {"folds": 1, "split_seed": split_seed,
                     **scoring.score_table(gen.per_vehicle(fits, on, vehicles, truth),
                                           gen.BASELINES)}
    out["fit_info"] = {name: {"seconds": f.seconds, **{k: v for k, v in f.info.items()
                                                        if k != "pareto_k"}}
                       for name, f in fits.items()}
    if truth is not None:
        out["policy_error"] = gen.policy_errors(fits, truth, traj)
    # what is held out (folds, curve subsets, removed cells) follows the split's seed, the
    # fits the run's: a refit with another seed scores the same design
    out["curve"] = (gen.learning_curve(train, test, mdp, b, names, truth=truth, full=fits,
                                       progress=progress, design_seed=split_seed, side=side,
                                       **kw)
                    if curve else None)
    out["unseen_cells"] = (gen.unseen_cells(train, test, mdp, b, names, truth=truth,
                                            progress=progress, design=design,
                                            pending=early_unseen, **kw)
                           if design is not None else None)
    out["calibration"] = (gen.calibrate(fits, train, on, mdp, seed=seed) if calibrate
                          else None)
    out["comparison_seconds"] = time.perf_counter() - t0
    return out


def _say(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def fit_settings_of(run: Path) -> tuple[str | None, dict[str, Any]]:
    """The method and fit settings recorded in the run's ``summary.json`` (its ``settings``
    key, written by :func:`mergeirl.inference.infer_run`); (None, {}) when absent."""
    path = run / SUMMARY_JSON
    if not path.exists():
        return None, {}
    summary = read_json(path)
    settings = summary.get("settings")
    if not isinstance(settings, dict):
        raise InputError(f"{path}: no 'settings' table (re-run `mergeirl infer`)")
    return summary.get("method"), dict(settings)


@dataclass(frozen=True)
class EvaluateOptions(Options):
    """``[evaluate]``: the held-out split and the simulator's truth to score against."""

    TABLE = "evaluate"

    fraction: float = option(0.2, gt=0, lt=1, help="fraction of vehicles held out")
    seed: int = option(0, ge=0, help="seed of the held-out split")
    truth: str | None = option(None, metavar="FILE",
                               help="truth.json of simulated data: adds policy and "
                                    "section-bound errors")
    models: str = option(",".join(DEFAULT_MODELS), metavar="M1,M2,...",
                         help=f"models compared on the same vehicles, among {', '.join(MODELS)} "
                              f"(none: only the run's model and the heldout baselines)")
    folds: int = option(1, ge=1, metavar="K",
                        help="K-fold cross-validation by vehicle (1: the one split)")
    curve: bool = option(False, help="add the learning curve: every model trained on 2, 5, "
                                     "10, 25 and 100%% of the training vehicles")
    unseen: bool = option(True, cli=False,
                          help="score a seeded 10% of the visited cells removed from training")
    calibrate: bool = option(True, cli=False,
                             help="posterior predictive coverage, persistence and PSIS-LOO")
    refit_draws: int = option(0, ge=0, metavar="N",
                              help="draws per chain of every NUTS refit (0: each model's own)")
    refit_chains: int = option(0, ge=0, metavar="N",
                               help="chains of every NUTS refit (0: each model's own)")
    refit_warmup: int = option(0, ge=0, metavar="N",
                               help="warm-up iterations of every NUTS refit (0: each model's own)")
    second_process: bool = option(True, help="fit the thesis's model in a second process while "
                                             "the others are fitted (the same numbers; needs "
                                             "two cores)")

    def check(self) -> None:
        if self.models.strip().lower() != "none":
            try:
                parse_models(self.models)
            except InputError as exc:
                raise OptionError("models", str(exc).split(": ", 1)[-1]) from None

    def compared(self) -> tuple[str, ...]:
        """The models of ``models`` (empty for ``none``)."""
        return () if self.models.strip().lower() == "none" else parse_models(self.models)


@provenance.stage("evaluate", EvaluateOptions)
def evaluate_run(run: Path | str, *, options: EvaluateOptions | None = None,
                 method: str | None = None, progress: bool = True, fit_seed: int | None = None,
                 keep_sections: bool = False, **overrides: Any) -> dict[str, Any]:
    """:func:`evaluate` on a run folder; writes ``evaluation.json`` and returns its content.

    The split is ``options`` (default :class:`EvaluateOptions`'s) with those of ``overrides``
    that are its fields (``fraction``, ``seed`` -- the held-out split's --, ``truth``)
    replacing them; a bad value raises InputError naming the option.  The other
    ``overrides`` are fit options.

    The sections are found again on the training vehicles with the settings recorded in
    ``sections.json`` (``keep_sections=True``, or a run without that file, uses the run's
    bounds as they are).

    ``fit_seed`` seeds the refits.  ``method``, ``fit_seed`` and the fit options default to
    those recorded in the run's ``summary.json`` (the ``infer`` stage's; for another
    method, that method's defaults), else ``mcmc`` with its defaults.
    """
    names = {f.name for f in fields(EvaluateOptions)}
    given = {k: v for k, v in overrides.items() if k in names}
    if isinstance(given.get("truth"), Path):
        given["truth"] = str(given["truth"])
    opts = EvaluateOptions.make(given, label=str, base=options or EvaluateOptions())
    fit_options = {k: v for k, v in overrides.items() if k not in names}
    fraction, seed, truth = opts.fraction, opts.seed, opts.truth
    if truth is not None and not Path(truth).is_file():
        raise InputError(f"{truth}: truth file not found")
    run = require_run(run)
    traj = load_trajectories(run)
    mdp = load_mdp(run)
    bounds = load_bounds(run)
    recorded_method, recorded = fit_settings_of(run)
    method = method or recorded_method or "mcmc"
    settings = {**(recorded if method == recorded_method else {}), **fit_options}
    settings.pop("progress", None)
    recorded_seed = settings.pop("seed", None)
    settings["seed"] = fit_seed if fit_seed is not None else (recorded_seed if recorded_seed is not None else 0)
    truth_arrays = load_truth(truth) if truth is not None else None
    refind = None
    sections_file = run / SECTIONS_JSON
    if not keep_sections and sections_file.exists():
        config = read_json(sections_file).get("config")
        if isinstance(config, dict) and config.get("method"):
            ss = mdp.statespace
            refind = functools.partial(find_bounds, n_states=ss.n_states, n_actions=ss.n_actions,
                                       config=config)
    out = evaluate(traj, mdp, bounds, truth=truth_arrays, fraction=fraction, split_seed=seed,
                   method=method, progress=progress, refind=refind, compare_models=opts.compared(),
                   folds=opts.folds, curve=opts.curve, unseen=opts.unseen,
                   calibrate=opts.calibrate, refit_draws=opts.refit_draws,
                   refit_chains=opts.refit_chains, refit_warmup=opts.refit_warmup,
                   second_process=opts.second_process, **settings)
    if truth is not None:
        out["truth"]["file"] = str(truth)
    out["config"] = {"fraction": fraction, "seed": seed, "method": method,
                     "models": list(opts.compared()), "folds": opts.folds, "curve": opts.curve,
                     "refit_draws": opts.refit_draws, "refit_chains": opts.refit_chains,
                     "refit_warmup": opts.refit_warmup,
                     "keep_sections": keep_sections,
                     "truth": str(truth) if truth is not None else None, "fit_options": settings}
    write_json(run / EVALUATION_JSON, _finite(out))
    return out


def _finite(obj: Any) -> Any:
    """NaN/inf -> None so that the JSON is valid (``write_json`` refuses NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    return obj
