"""Posterior inference: reward models and the algorithms that fit them (thesis Ch. 4 and beyond).

Models and methods (``model``/``method`` of :class:`~mergeirl.inference.options.InferOptions`):

* the thesis's model (:mod:`mergeirl.inference.thesis`) by likelihood weighting from the
  prior (``method="lw"``, Figs 4.4-4.6; :mod:`mergeirl.inference.lw`) or by NUTS
  (``method="mcmc"``; :mod:`mergeirl.inference.thesis.mcmc` over the shared driver
  :mod:`mergeirl.inference.nuts`);
* the structured value-space model (``model="structured"``, beyond the thesis;
  :mod:`mergeirl.inference.structured`) by NUTS over the same driver.

The algorithms: :mod:`.lw` (likelihood weighting, streamed and checkpointed), :mod:`.nuts`
(one NUTS driver for every model), :mod:`.diagnostics` (R-hat, ESS, E-BFMI, face pattern),
:mod:`.compare` (held-out comparison of numbers of sections), :mod:`.hold_frames` (the
structured model's decision step chosen by leaving cells out), :mod:`.backends` (where work
runs).  :func:`fit` works on arrays (a notebook user, or ``evaluate`` refitting on training
vehicles); :func:`infer_run` reads and writes a run folder (the ``infer`` command, ``run``
and ``demo``).  Every result has the interface of :class:`~.result.Posterior`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import provenance
from mergeirl.errors import InputError
from mergeirl.inference.backends import side_process
from mergeirl.inference.options import (
    DEFAULT_METHOD,
    DEFAULT_MODEL,
    METHODS,
    MODELS,
    InferOptions,
)
from mergeirl.inference.result import Posterior, write_model_posterior, write_posterior
from mergeirl.mdp import MDP

__all__ = ["DEFAULT_METHOD", "DEFAULT_MODEL", "METHODS", "MODELS", "InferOptions", "Posterior",
           "fit", "infer_run", "resolve"]


def resolve(options: InferOptions | None = None, **overrides: Any) -> InferOptions:
    """``options`` (default: the defaults) with ``overrides``: ``model``, ``method``,
    ``seed`` or any option of the chosen method's record; an option of another method, or
    no option at all, raises InputError naming it."""
    base = options or InferOptions()
    top: dict[str, Any] = {k: overrides.pop(k)
                           for k in ("model", "method", "seed", "beside", "second_process")
                           if k in overrides}
    opts = InferOptions.make(top, base=base)
    if overrides:
        record = opts.method_options()
        sub = type(record).make(overrides, base=record,  # type: ignore[attr-defined]
                                label=lambda name: f"infer.{opts.table}.{name}")
        opts = dataclasses.replace(opts, **{opts.table: sub})  # type: ignore[arg-type]
    return opts


def _fit_lw(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, opts: InferOptions, *,
            progress: bool, checkpoint: Path | None, restart: bool) -> Posterior:
    from mergeirl.inference import lw

    o = opts.lw
    return lw.fit(N, n_traj, mdp, samples=o.samples, seed=opts.seed, proposal=o.proposal,
                  divide=o.divide, c_free=o.c_free, eta_alpha=o.eta_alpha, eta_beta=o.eta_beta,
                  block_size=o.block_size, threads=o.threads,
                  checkpoint_every=o.checkpoint_every, workers=o.workers,
                  scheduler=o.scheduler, checkpoint=checkpoint, restart=restart,
                  progress=progress)


def _fit_thesis_mcmc(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, opts: InferOptions, *,
                     progress: bool, checkpoint: Path | None, restart: bool) -> Posterior:
    from mergeirl.inference.thesis import mcmc

    return mcmc.fit(N, n_traj, mdp, opts.mcmc, seed=opts.seed, progress=progress)


def _fit_structured(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, opts: InferOptions, *,
                    progress: bool, checkpoint: Path | None, restart: bool) -> Posterior:
    from mergeirl.inference import structured

    return structured.fit(N, n_traj, mdp, opts.structured, seed=opts.seed,  # type: ignore[no-any-return]
                          progress=progress)


# (model, method) -> the function that fits it
FITTERS: dict[tuple[str, str], Callable[..., Posterior]] = {
    ("thesis", "lw"): _fit_lw,
    ("thesis", "mcmc"): _fit_thesis_mcmc,
    ("structured", "mcmc"): _fit_structured,
}


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: InferOptions | None = None, *,
        progress: bool = True, checkpoint: Path | str | None = None, restart: bool = False,
        **overrides: Any) -> Posterior:
    """Fit ``options.model`` by ``options.method`` to per-task counts ``N`` (M, S, A) and
    trajectory pieces ``n_traj`` (M,); ``overrides`` as in :func:`resolve`
    (``fit(N, n_traj, mdp, method="lw", samples=10_000)``).  ``checkpoint``/``restart``:
    likelihood weighting's resumable state (:func:`mergeirl.inference.lw.fit`)."""
    opts = resolve(options, **overrides)
    fitter = FITTERS[(opts.model, opts.method)]
    return fitter(N, n_traj, mdp, opts, progress=progress,
                  checkpoint=Path(checkpoint) if checkpoint is not None else None,
                  restart=restart)


def compare_options(opts: InferOptions) -> InferOptions | None:
    """The cheaper fits of the model comparison (None: the method has none)."""
    # the thesis's NUTS only (the structured model's comparison is a longer fit per K)
    if (opts.model, opts.method) != ("thesis", "mcmc") or not opts.mcmc.compare:
        return None
    m = opts.mcmc
    # never longer than the main fit: a quick run (--warmup/--draws) compares quickly too
    return dataclasses.replace(opts, mcmc=dataclasses.replace(
        m, chains=1, warmup=min(m.compare_warmup, m.warmup), draws=min(m.compare_draws, m.draws),
        compare=False, workers=None, scheduler=None))


@provenance.stage("infer", resolve)
def infer_run(run: Path | str, options: InferOptions | None = None, *, progress: bool = True,
              restart: bool = False, **overrides: Any) -> dict[str, Any]:
    """The ``infer`` stage on a run folder: fit the model to the run's sections, compare
    numbers of sections (samplers), write ``posterior.npz`` and ``summary.json``; returns the
    summary (with ``posterior``, the file's path).

    Reads the trajectories, the MDP and the section bounds (the whole road as one task when
    there is no sections.json).  Likelihood weighting checkpoints to ``RUN/lw_checkpoint.npz``
    and resumes from it (``restart`` discards it).
    """
    from mergeirl import runfolder as rf
    from mergeirl.inference.compare import compare_sections
    from mergeirl.inference.lw import CHECKPOINT_NAME
    from mergeirl.tasks import task_counts

    opts = resolve(options, **overrides)
    run = rf.require_run(run)
    traj = rf.load_trajectories(run)
    mdp = rf.load_mdp(run)
    if opts.model != "thesis" and not (run / rf.SECTIONS_JSON).exists():
        # the thesis's model keeps its whole-road fallback; the others need the sections
        raise InputError(f"{run / rf.SECTIONS_JSON}: not found (run `mergeirl sections` "
                         f"first: model {opts.model!r} is fitted per section)")
    bounds = rf.load_bounds(run)
    N, n_traj = task_counts(traj, bounds, mdp.n_states, mdp.n_actions)
    if N.sum() == 0:
        raise InputError(f"{run}: no car-A frames inside the sections {bounds.tolist()}")
    extra: dict[str, Any] = {}
    if opts.model == "structured" and opts.structured.dispersion == "estimate":
        # frames held for many steps are not independent: the likelihood's power is divided
        # by their overdispersion (mergeirl.calibration)
        from mergeirl.calibration import dispersion

        disp = dispersion(traj, bounds, mdp.n_states, mdp.n_actions)
        opts = dataclasses.replace(opts, structured=dataclasses.replace(
            opts.structured, phi=disp["phi"]))
        extra["dispersion"] = disp
    beside: dict[str, Any] = {}

    def keep(name: str, b_res: Posterior) -> None:
        write_model_posterior(run, b_res, bounds=bounds, N=N)
        b_sum = b_res.summary()
        beside[name] = {k: b_sum.get(k) for k in ("method", "seconds", "warning", "diagnostics")}

    b_opts: dict[str, InferOptions] = {}
    for name in opts.beside_models():
        o = dataclasses.replace(opts, model=name, method="mcmc", beside="")
        if name == "thesis":
            o = dataclasses.replace(o, mcmc=dataclasses.replace(o.mcmc, compare=False))
        b_opts[name] = o
    # likelihood weighting's threads take every core: the beside fits wait for it
    side = side_process(opts.second_process and bool(b_opts) and opts.method == "mcmc")
    with side or contextlib.nullcontext():
        pending: dict[str, Any] = {}
        for name, o in b_opts.items():
            if side is not None:
                if progress:
                    sys.stderr.write(f"infer: fitting {name} beside, in a second process\n")
                pending[name] = side.submit(fit, N, n_traj, mdp, o, progress=False)
            else:  # fitted first, so that the main model's posterior is the one written last
                keep(name, fit(N, n_traj, mdp, o, progress=progress))
        result = fit(N, n_traj, mdp, opts, progress=progress, restart=restart,
                     checkpoint=run / CHECKPOINT_NAME if opts.method == "lw" else None)
        for name, handle in pending.items():
            keep(name, handle.result())
    if beside:
        extra["beside"] = {name: beside[name] for name in b_opts}
    cheap = compare_options(opts)
    if cheap is not None:
        t0 = time.perf_counter()

        def fit_policy(Nk: np.ndarray, nk: np.ndarray) -> np.ndarray:
            return np.asarray(fit(Nk, nk, mdp, cheap, progress=progress).policy_mean)

        mc = compare_sections(traj, mdp, fit_policy, extra={len(bounds): bounds},
                              seed=opts.seed, road=rf.load_road(run))
        mc["sampler"] = {"chains": cheap.mcmc.chains, "warmup": cheap.mcmc.warmup,
                         "draws": cheap.mcmc.draws}
        mc["seconds"] = time.perf_counter() - t0
        extra["model_comparison"] = mc
    if opts.model == "structured" and opts.structured.compare:
        fitted = result.summary().get("scales", {})
        extra["model_comparison"] = _compare_structured(
            traj, mdp, bounds, opts, rf.load_road(run), fitted.get("values"),
            (fitted.get("anisotropy") or {}).get("value"))
    from mergeirl.inference.netcdf import VehicleCounts

    # each vehicle's counts feed posterior.nc's log-likelihood, which only samplers write
    vehicles = (VehicleCounts.of(traj, bounds, mdp.n_states, mdp.n_actions)
                if getattr(result, "draws", None) is not None else None)
    return write_posterior(run, result, bounds=bounds, N=N, n_traj=n_traj, extra=extra,
                           vehicles=vehicles)


def _compare_structured(traj: Any, mdp: MDP, bounds: np.ndarray, opts: InferOptions,
                        road: tuple[float, float], scales: dict[str, float] | None,
                        anisotropy: float | None = None) -> dict[str, Any]:
    """The thesis's hypothesis in the structured model: held-out scores for 1-4 sections
    (and the run's), each fitted at its Laplace mode with the main fit's scales and grid
    anisotropy (no sampling, no second empirical-Bayes search).  The scales' posterior is
    the main fit's (``tau`` against ``sigma``: how much the sections differ)."""
    from mergeirl.inference import structured
    from mergeirl.inference.compare import compare_sections

    t0 = time.perf_counter()
    so = opts.structured
    if scales is not None and so.scale_values is None:
        values = [float(v) for v in scales.values()]  # in structured.scale_names's order
        # a scale of 0 (values off) stays off: prepare drops its patterns
        so = dataclasses.replace(so, scale_values=tuple(max(v, 1e-6) for v in values))
    if anisotropy is not None and so.anisotropy is None:
        so = dataclasses.replace(so, anisotropy=float(anisotropy))

    def fit_policy(Nk: np.ndarray, nk: np.ndarray) -> np.ndarray:
        return structured.laplace_policy(structured.prepare(Nk, nk, mdp, so), so.soft)

    mc = compare_sections(traj, mdp, fit_policy, extra={len(bounds): bounds}, seed=opts.seed,
                          road=road)
    mc["fit"] = "Laplace mode at the main fit's scales"
    mc["scales"] = scales
    mc["anisotropy"] = so.anisotropy
    mc["seconds"] = time.perf_counter() - t0
    return mc
