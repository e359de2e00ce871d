"""Where IRL must beat counting (issue 15): learning curves, unseen cells, calibration, on both truths.

For each truth (myopic, planning) and seed: simulate the demo's traffic, extract it, and run
:func:`mergeirl.evaluate.evaluate` on the true sections with every model of
:mod:`mergeirl.generalise` (one 80/20 split by vehicle), the learning curve (2, 5, 10, 25,
100% of the training vehicles), the unseen cells and the calibration; then the structured
model once more with ``dispersion = "none"`` (frames treated as independent) for the
coverage before the overdispersion fix.  Prints one JSON object: per run the scores with
their paired standard errors, and the floors of issue 15 checked with the measured figures.

    .venv/bin/python benchmarks/bench_generalisation.py --seeds 0,1 --truths myopic,planning

NUTS settings (``--chains``, ``--warmup``, ``--draws``) apply to every sampled fit: the
posterior predictive needs the posterior mean and the draws, not the strict convergence
of the run's main fit.  The unseen-cell floors divide each difference by the paired se
over vehicles and the refits' Monte Carlo error together (``unseen_cells.mcse``);
``z_vehicles_only`` is the vehicles' part alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import generalise as gen
from mergeirl.evaluate import evaluate
from mergeirl.extract import extract_run
from mergeirl.inference.options import StructuredOptions
from mergeirl.runfolder import load_mdp, load_trajectories
from mergeirl.simulate import simulate_to_dir
from mergeirl.tasks import heldout_split


def _fitter(method: str, N: np.ndarray, n_traj: np.ndarray, mdp: Any, **options: Any) -> Any:
    from mergeirl.inference import fit

    return fit(N, n_traj, mdp, method=method, **options)


def one(truth: str, seed: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    data = simulate_to_dir(work / f"{truth}-{seed}" / "data", seed=seed, truth=truth,
                           n_vehicles=args.vehicles)
    run = work / f"{truth}-{seed}"
    extract_run([data["trajectories"]], run, progress=False)
    traj, mdp = load_trajectories(run), load_mdp(run)
    tj = json.loads(Path(data["truth"]).read_text())
    truth_arrays = {"bounds": np.asarray(tj["bounds"]), "policies": np.asarray(tj["policies"])}
    nuts = {"chains": args.chains, "warmup": args.warmup, "draws": args.draws}
    settings = {name: dict(nuts) for name in ("structured", "smooth_bc", "thesis")}
    for name in ("structured", "smooth_bc"):  # the ablation keeps the model's own prior
        settings[name]["action_prior"] = args.action_prior
        settings[name]["anisotropy"] = args.anisotropy
    settings["structured"]["hold_frames"] = args.hold_frames  # smooth_bc has no look-ahead
    # the run's model takes its options from the fit options, not from settings (evaluate
    # gives them to every refit of the run's entry): its prior options go there too
    own = {k: v for k, v in settings["structured"].items() if k not in nuts}
    out = evaluate(traj, mdp, truth_arrays["bounds"], truth=truth_arrays, fraction=0.2,
                   split_seed=seed, method="mcmc", progress=args.progress, fitter=_fitter,
                   compare_models=gen.DEFAULT_MODELS, curve=True, unseen=True, calibrate=True,
                   settings=settings, model="structured", seed=seed, **nuts, **own)
    # the coverage before the fix: the likelihood treats frames as independent
    train, test = heldout_split(traj, 0.2, seed)
    before = gen.fit_models(train, mdp, truth_arrays["bounds"], ["structured"], fitter=_fitter,
                            settings={"structured": {**settings["structured"],
                                                     "dispersion": "none"}}, seed=seed)
    on = test.loc[(test["y"] >= 0) & (test["y"] < truth_arrays["bounds"][-1, 1])]
    cal_before = gen.calibrate(before, train, on, mdp, seed=seed, loo=False)
    return {"truth": truth, "seed": seed, "seconds": time.perf_counter() - t0,
            "vehicles": int(traj["vehicle"].nunique()), "cv": out["cv"], "curve": out["curve"],
            "unseen_cells": out["unseen_cells"],
            "calibration": {k: v for k, v in out["calibration"].items() if k != "by_model"},
            "calibration_by_model": {m: {k: v for k, v in e.items() if k != "loo"}
                                     | ({"loo": {k: v for k, v in e["loo"].items()
                                                 if k != "pareto_k"}} if "loo" in e else {})
                                     for m, e in out["calibration"]["by_model"].items()},
            "calibration_before": {k: v for k, v in cal_before.items() if k != "by_model"},
            "policy_error": out.get("policy_error"),
            "fit_info": {m: {k: v for k, v in i.items() if k in ("seconds", "dispersion",
                                                                  "power", "smoothing")}
                         for m, i in out["fit_info"].items()}}


def floors(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Issue 15's floors, each with the measured figures behind it."""
    rows: dict[str, list[dict[str, Any]]] = {"thin_data": [], "full_data": [], "unseen": [],
                                             "calibration": [], "policy_error": []}
    for r in runs:
        tag = f"{r['truth']}-{r['seed']}"
        for row in r["curve"]:
            sc, fo = row["scores"], row["focus"]["vs"]
            bc, st, tr = sc["bc"]["loglik"], sc["structured"]["loglik"], sc["truth"]["loglik"]
            d = fo["bc"]
            entry = {"run": tag, "fraction": row["fraction"], "diff_vs_bc": d["diff"],
                     "se": d["se"], "z": d["diff"] / d["se"] if d["se"] else None,
                     "gap_closed": (st - bc) / (tr - bc) if tr != bc else None}
            gc = row.get("gap_closed", {}).get("scores", {}).get("structured")
            if gc is not None:  # its se over held-out vehicles, and how far from half in it
                entry["gap_closed_se"] = gc["se"]
                entry["gap_closed_z_vs_half"] = ((gc["share"] - 0.5) / gc["se"]
                                                 if gc["se"] else None)
            if row["fraction"] <= 0.1:
                entry["pass"] = bool(entry["z"] is not None and entry["z"] > 2
                                     and entry["gap_closed"] is not None
                                     and entry["gap_closed"] >= 0.5)
                rows["thin_data"].append(entry)
            if row["fraction"] == 1.0:
                entry["pass"] = bool(d["diff"] >= -d["se"])
                rows["full_data"].append(entry)
            if r["truth"] == "planning" and row["fraction"] <= 0.25:
                pe = row["policy_error"]
                rows["policy_error"].append({"run": tag, "fraction": row["fraction"],
                                             "structured": pe["structured"], "bc": pe["bc"],
                                             "pass": bool(pe["structured"] < pe["bc"])})
        fo = r["unseen_cells"]["focus"]["vs"]
        against = ["bc", "bc_pooled", "thesis"] + (["smooth_bc"] if r["truth"] == "planning"
                                                   else [])
        # the paired se is over held-out vehicles; in unseen cells the refits' Monte Carlo
        # error is of the same size or larger (unseen_cells.mcse), so z uses both
        mc = r["unseen_cells"].get("mcse", {}).get("focus", {})
        se = {m: float(np.hypot(fo[m]["se"], mc.get(m, 0.0))) for m in against}
        z = {m: fo[m]["diff"] / se[m] if se[m] else None for m in against}
        z_vehicles = {m: fo[m]["diff"] / fo[m]["se"] if fo[m]["se"] else None for m in against}
        rows["unseen"].append({"run": tag, "z": z, "z_vehicles_only": z_vehicles,
                               "mcse": {m: mc.get(m) for m in against},
                               "pass": all(v is not None and v > 2 for v in z.values())})
        c, cb = r["calibration"], r["calibration_before"]
        rows["calibration"].append({
            "run": tag, "coverage_90": c["coverage_90"], "coverage_50": c["coverage_50"],
            "before_90": cb["coverage_90"], "before_50": cb["coverage_50"],
            "brake_90": c["brake_coverage_90"], "brake_50": c["brake_coverage_50"],
            "phi": c.get("phi"),
            "pass": bool(0.85 <= c["coverage_90"] <= 0.95 and 0.40 <= c["coverage_50"] <= 0.60)})
    return {k: {"rows": v, "passed": sum(e["pass"] for e in v), "of": len(v)}
            for k, v in rows.items()}


def across_seeds(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per truth and curve fraction: the mean and the spread (sd over seeds) of the
    structured model's gain over tuned BC, its z (gain / paired se) and the share of BC's gap
    to the truth it closes; the same for smooth_bc on the unseen cells."""
    out: dict[str, Any] = {}
    for truth in sorted({r["truth"] for r in runs}):
        rs = [r for r in runs if r["truth"] == truth]
        rows = []
        for i, row in enumerate(rs[0]["curve"]):
            per = []
            for r in rs:
                c = r["curve"][i]
                sc, d = c["scores"], c["focus"]["vs"]["bc"]
                bc, tr = sc["bc"]["loglik"], sc["truth"]["loglik"]
                per.append((d["diff"], d["diff"] / d["se"] if d["se"] else np.nan,
                            (sc["structured"]["loglik"] - bc) / (tr - bc) if tr != bc else np.nan,
                            (sc["smooth_bc"]["loglik"] - bc) / (tr - bc)
                            if tr != bc and "smooth_bc" in sc else np.nan))
            a = np.asarray(per, dtype=np.float64)
            sd = a.std(axis=0, ddof=1) if len(a) > 1 else np.full(4, np.nan)
            rows.append({"fraction": row["fraction"], "seeds": len(a),
                         "diff_vs_bc": {"mean": a[:, 0].mean(), "sd": sd[0]},
                         "z": {"mean": a[:, 1].mean(), "sd": sd[1]},
                         "gap_closed": {"mean": a[:, 2].mean(), "sd": sd[2]},
                         "gap_closed_smooth_bc": {"mean": a[:, 3].mean(), "sd": sd[3]}})
        unseen = [r["unseen_cells"]["focus"]["vs"] for r in rs]
        out[truth] = {"curve": rows, "unseen_z": {
            m: [u[m]["diff"] / u[m]["se"] if u[m]["se"] else None for u in unseen]
            for m in unseen[0]}}
    return out


def _anisotropy(text: str) -> float | None:
    return None if text == "auto" else float(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--truths", default="myopic,planning")
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--action-prior", choices=("exchangeable", "ordered"),
                    default=StructuredOptions().action_prior,
                    help="StructuredOptions.action_prior of structured and smooth_bc")
    ap.add_argument("--anisotropy", type=_anisotropy, default=StructuredOptions().anisotropy,
                    help="StructuredOptions.anisotropy of structured and smooth_bc: a number, "
                         "or 'auto' (empirical Bayes, the default)")
    ap.add_argument("--hold-frames", type=int, default=StructuredOptions().hold_frames,
                    help="frames an action is held in the structured model's look-ahead "
                         "(StructuredOptions.hold_frames; 1: the thesis's one-frame step)")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    t0 = time.perf_counter()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (int(s) for s in args.seeds.split(",")):
            for truth in args.truths.split(","):
                runs.append(one(truth, seed, args, Path(tmp)))
                sys.stderr.write(f"{truth} seed {seed}: {runs[-1]['seconds']:.0f} s\n")
                if args.out:  # nothing lost when a long run is interrupted
                    Path(args.out).write_text(json.dumps({"runs": runs}, default=float))
    result = {"benchmark": "generalisation", "settings": vars(args), "floors": floors(runs),
              "across_seeds": across_seeds(runs),
              "runs": runs, "seconds": time.perf_counter() - t0}
    text = json.dumps(result, indent=1, default=float)
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
