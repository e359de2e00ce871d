"""Why the values add nothing on the planning truth's unseen cells: where the loss sits, and V's scale.

Research diagnostic for issue 15 (not part of the package's API).  For one truth and seed:
simulate the demo's traffic (1,500 vehicles), hold out a fifth of the vehicles and remove
the unseen-cell design's cells from training (``mergeirl.generalise.unseen_design``, as
``mergeirl evaluate`` draws them), fit each variant of ``--variants`` on the true sections
(2 chains x (100 + 200) NUTS draws each) and score the held-out frames in the removed cells:

* ``structured``: the default model (scales and anisotropy by empirical Bayes);
* ``smooth_bc``: the same with the values switched off;
* ``reward_units``: V's prior covariance multiplied by ``1 / (1 - gamma)^2``, so that empirical
  Bayes measures sigma_V and tau_V in reward units over the discount horizon (a value is a
  discounted sum of rewards) instead of logit units; the model is otherwise the default;
* ``large_v``: the default model's empirical-Bayes scales and anisotropy with V's pair set by
  hand to ``--large-v`` (the truth's values need them: see ``truth`` below);
* ``sim_T``: the default model given the transition model the true drivers planned with
  (the simulator's, from uniform-in-cell starts; with ``--plan-T observed`` the first
  simulation's) instead of the run's, which no user has: does the look-ahead help when
  its dynamics are the drivers' own?
* ``hold``: the default model given a transition model built as the run's (Fig 2.5, start
  points drawn from the observed points in each cell) but with the action held for
  ``--hold-frames`` frames (one constant-acceleration step of k * 0.1 s), one variant
  ``hold_k`` per k: does a decision step that moves a car across cells carry the drivers'
  look-ahead where the one-frame step cannot?  (The true drivers still plan one frame at a
  time, so this T is misspecified.)
* ``power``: the same hold built from the run's one-frame T alone, the model's
  ``hold_frames = k`` (``mergeirl.mdp.held``: ``T_a^k`` and ``gamma^k``, the position inside
  a cell forgotten after each frame): what a model that sees only ``mdp.T`` can build.

``--plan-T observed`` makes drivers who know their world's dynamics: a first simulation
gives the T of its observed points (Fig 2.5's construction, as a run builds it), the true
policies are planned with it, and the traffic is simulated again with them (same seed).
The run's T then comes from the second simulation's points: close to the drivers' own.

Prints one JSON object: each variant's score per step on the removed cells, its paired
difference from ``smooth_bc`` (se over held-out vehicles), the Laplace evidence of its
empirical-Bayes scales on the kept frames (``laplace_evidence``, nats), V's scales, and the cells that
carry most of its loss to the true policies; and, of the truth, the spread of ``c V*`` over
states (logit units, what the model's V must reach), its mean step between neighbouring
cells, and the policy error (visit-weighted Hellinger, on the training frames) of the true
rewards' policy planned with the run's transition model instead of the simulator's.

    .venv/bin/python benchmarks/research/diag_unseen_values.py --truth planning --seed 1
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from action_prior_thin_data import _fitter, simulated_split  # this folder: the same split

from mergeirl import generalise as gen
from mergeirl import scoring, solve
from mergeirl import simulate as sim
from mergeirl.dynamics import transition_model
from mergeirl.inference import structured
from mergeirl.simulate import section_styles
from mergeirl.tasks import task_counts

VARIANTS = ("structured", "smooth_bc", "reward_units", "large_v", "sim_T", "hold", "power")


@contextlib.contextmanager
def value_prior_times(factor: float) -> Iterator[None]:
    """Inside the block, the structured model's V prior covariance is ``factor^2`` times the
    default (its blocks KV, KhV, KhhV of ``structured.base_blocks``)."""
    original = structured.base_blocks

    def scaled(*args: Any, **kwargs: Any) -> dict[str, np.ndarray]:
        blocks = dict(original(*args, **kwargs))
        for key in ("KV", "KhV", "KhhV"):
            blocks[key] = blocks[key] * factor**2
        return blocks

    structured.base_blocks = scaled
    try:
        yield
    finally:
        structured.base_blocks = original


def the_truth(mdp: Any, tj: dict[str, Any]) -> dict[str, Any]:
    """The simulator's true model (rewards, c, Q, policies and its T) of ``truth.json``."""
    return sim.true_model(mdp.statespace, section_styles(len(tj["bounds"]), tj["truth"]),
                          seed=tj["seed"])


@contextlib.contextmanager
def laplace_evidence(seen: list[float]) -> Iterator[None]:
    """Inside the block, every value of the Laplace log marginal (posterior of the
    log-variances) that the structured model's empirical Bayes computes is appended to
    ``seen``; its largest is the evidence at the empirical-Bayes scales (fits run in this
    process)."""
    original = structured._eb_terms

    def recorded(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        seen.append(float(out[0]))
        return out

    structured._eb_terms = recorded
    try:
        yield
    finally:
        structured._eb_terms = original


@contextlib.contextmanager
def drivers_plan_with(T: np.ndarray) -> Iterator[None]:
    """Inside the block, the simulator's true drivers plan with ``T`` (their rewards and c
    unchanged; ``Q* = solve.q_exact(T, R)``) instead of the uniform-in-cell T."""
    original = sim.true_model

    def planned(ss: Any, styles: Any, *, seed: int = 0, gamma: float = sim.GAMMA
                ) -> dict[str, Any]:
        tm = dict(original(ss, styles, seed=seed, gamma=gamma))
        Q = np.stack([np.asarray(solve.q_exact(T, R, gamma)) for R in tm["rewards"]])
        tm.update(T=T, Q=Q, policies=np.stack([solve.softmax_policy(Q[m], tm["c"][m])
                                               for m in range(len(tm["c"]))]))
        return tm

    sim.true_model = planned
    try:
        yield
    finally:
        sim.true_model = original


def truth_scales(mdp: Any, tm: dict[str, Any], tj: dict[str, Any], train: Any
                 ) -> dict[str, Any]:
    """The truth's ``c V*`` spread and steps, and its rewards planned with the run's T."""
    ss = mdp.statespace
    bounds = np.asarray(tj["bounds"])
    out: dict[str, Any] = {"sections": []}
    planned = []
    for m in range(len(tm["c"])):
        cv = tm["c"][m] * tm["Q"][m].max(axis=1)
        grid = cv.reshape(ss.n_gap, ss.n_relvel)
        out["sections"].append({
            "c": float(tm["c"][m]), "cV_sd": float(cv.std()),
            "cV_step_gap": float(np.abs(np.diff(grid, axis=0)).mean()),
            "cV_step_relvel": float(np.abs(np.diff(grid, axis=1)).mean())})
        Q = np.asarray(solve.q_exact(np.asarray(mdp.T), tm["rewards"][m], float(mdp.gamma)))
        planned.append(solve.softmax_policy(Q, tm["c"][m]))
    out["policy_error_planned_with_run_T"] = scoring.policy_error(
        np.stack(planned), bounds, tm["policies"], bounds, train)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", default="planning", choices=("planning", "myopic"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--large-v", default="100,50", help="sigma_V,tau_V for large_v")
    ap.add_argument("--hold-frames", default="10", help="comma-separated k for hold")
    ap.add_argument("--cells", type=int, default=5, help="cells listed per variant")
    ap.add_argument("--plan-T", default="uniform", choices=("uniform", "observed"),
                    help="the T the true drivers plan with: the simulator's (uniform-in-cell "
                         "starts), or the one built from a first simulation's observed points "
                         "(drivers who know their world's dynamics; the traffic is simulated "
                         "again with the policies planned with it)")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        ap.error(f"unknown variants {sorted(unknown)}; choose from {', '.join(VARIANTS)}")
    plan = contextlib.ExitStack()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.plan_T == "observed":
            first = simulated_split(tmp / "first", args.truth, args.seed, args.vehicles)
            plan.enter_context(drivers_plan_with(np.asarray(first["mdp"].T)))
        run = simulated_split(tmp, args.truth, args.seed, args.vehicles)
    mdp, tj, truth = run["mdp"], run["truth_json"], run["truth"]
    train, test = run["train"], run["test"]
    b = truth["bounds"]
    design = gen.unseen_design(train, test, mdp, b, seed=args.seed)
    nuts = {"chains": 2, "warmup": 100, "draws": 200}
    tm = the_truth(mdp, tj)
    fits: dict[str, gen.Fitted] = {}
    seconds: dict[str, float] = {}

    evidence: dict[str, float] = {}

    def fit(name: str, model: str, on: Any = mdp, **opts: Any) -> None:
        t0 = time.perf_counter()
        seen: list[float] = []
        with laplace_evidence(seen):
            fits[name] = gen.fit_models(design.kept, on, b, [model], fitter=_fitter,
                                        seed=args.seed, settings={model: {**nuts, **opts}})[model]
        seconds[name] = time.perf_counter() - t0
        if seen:  # none where the scales are given with the anisotropy
            evidence[name] = max(seen)
        print(f"{name}: {seconds[name]:.0f} s", file=sys.stderr, flush=True)

    need_default = "structured" in variants or "large_v" in variants
    if need_default:
        fit("structured", "structured")
    fit("smooth_bc", "smooth_bc")
    if "reward_units" in variants:
        with value_prior_times(1.0 / (1.0 - float(mdp.gamma))):
            fit("reward_units", "structured")
    if "large_v" in variants:
        sc = fits["structured"].info["scales"]
        vals = [float(v) for v in sc["values"].values()]  # in the order of scale_names
        vals[:2] = [float(x) for x in args.large_v.split(",")]
        fit("large_v", "structured", scale_values=tuple(vals),
            anisotropy=float(sc["anisotropy"]["value"]))
    if "sim_T" in variants:
        fit("sim_T", "structured", on=dataclasses.replace(mdp, T=np.asarray(tm["T"])))
    if "hold" in variants:
        traj = run["traj"]
        for k in (int(x) for x in args.hold_frames.split(",")):
            T_k = transition_model(mdp.statespace, traj["gap"].to_numpy(),
                                   traj["relvel"].to_numpy(), seed=args.seed, dt=k * mdp.dt)
            fit(f"hold_{k}", "structured", on=dataclasses.replace(mdp, T=T_k))
    if "power" in variants:
        for k in (int(x) for x in args.hold_frames.split(",")):
            fit(f"power_{k}", "structured", hold_frames=k)

    S, A = mdp.n_states, mdp.n_actions
    scored = design.scored
    vehicles = np.unique(scored["vehicle"].to_numpy())
    pv = gen.per_vehicle(fits, scored, vehicles, truth)
    counts, _ = task_counts(scored, b, S, A)
    frames = int(counts.sum())
    cells = [(int(c // S), int(c % S)) for c in design.removed]

    def cell_ll(policy: np.ndarray, m: int, s: int) -> float:
        return float((counts[m, s] * np.log(policy[m, s])).sum())

    out: dict[str, Any] = {"truth": args.truth, "seed": args.seed, "plan_T": args.plan_T,
                           "cells_removed": len(cells), "frames": frames,
                           "truth_score": float(pv["truth"][0].sum() / pv["truth"][1].sum()),
                           "truth_model": truth_scales(mdp, tm, tj, design.kept), "variants": {}}
    for name, f in fits.items():
        loss = [(cell_ll(f.policy, m, s) - cell_ll(truth["policies"], m, s), m, s)
                for m, s in cells]
        loss.sort()
        total = sum(x[0] for x in loss)
        vs_sbc = scoring.paired(pv[name][0], pv["smooth_bc"][0], pv["smooth_bc"][1])
        row: dict[str, Any] = {"loglik": float(pv[name][0].sum() / pv[name][1].sum()),
                               "vs_smooth_bc": vs_sbc,
                               "seconds": seconds[name],
                               "loss_to_truth_nats": total,
                               "laplace_evidence": evidence.get(name)}
        sc = f.info.get("scales") or {}
        if sc:
            row["sigma_V"] = float(sc["values"].get("sigma_V", 0.0))
            row["tau_V"] = float(sc["values"].get("tau_V", 0.0))
            row["anisotropy"] = float(sc["anisotropy"]["value"])
        row["worst_cells"] = [
            {"section": m, "state": s, "gap_bin": s // mdp.statespace.n_relvel,
             "relvel_bin": s % mdp.statespace.n_relvel, "frames": int(counts[m, s].sum()),
             "loss_nats": x, "share_of_loss": x / total if total else float("nan")}
            for x, m, s in loss[:args.cells]]
        out["variants"][name] = row
    plan.close()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
