"""Benchmark: the evaluation's array work (split, counts, scoring) and, optionally, a whole run.

    python benchmarks/bench_evaluate.py                      # synthetic frames, no fits
    python benchmarks/bench_evaluate.py --run RUN [--truth truth.json] [--method lw]

The first form times heldout_split, task_counts, score_policy and policy_error on
``--frames`` random car-A frames; the second times :func:`mergeirl.evaluate.evaluate_run`
on a run folder (two refits included) and prints its scores.  Output: JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pandas as pd

from mergeirl import evaluate as ev
from mergeirl.tasks import task_counts


def _frames(n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"vehicle": rng.integers(0, max(2, n // 800), n),
                         "trajectory": rng.integers(0, max(2, n // 800), n),
                         "y": rng.uniform(-50, 1250, n), "state": rng.integers(0, 154, n),
                         "action": rng.integers(0, 7, n)})


def _timed(fn, repeat: int = 3):  # type: ignore[no-untyped-def]
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_arrays(n: int, seed: int) -> dict:
    traj = _frames(n, seed)
    bounds = np.array([[0, 440], [440, 840], [840, 1200.0]])
    pol = np.random.default_rng(seed).dirichlet(np.ones(7), size=(3, 154))
    t_split, (train, test) = _timed(lambda: ev.heldout_split(traj, 0.2, seed))
    t_counts, _ = _timed(lambda: task_counts(train, bounds, 154, 7))
    t_score, sc = _timed(lambda: ev.score_policy(pol, test, bounds))
    t_err, _ = _timed(lambda: ev.policy_error(pol, bounds, pol[::-1], bounds, traj))
    return {"frames": n, "seconds": {"heldout_split": t_split, "task_counts": t_counts,
                                     "score_policy": t_score, "policy_error": t_err},
            "scored_steps": sc["steps"],
            "score_frames_per_second": sc["steps"] / max(t_score, 1e-12)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_300_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run", default=None)
    p.add_argument("--truth", default=None)
    p.add_argument("--method", default=None)
    a = p.parse_args()
    out: dict = {"arrays": bench_arrays(a.frames, a.seed)}
    if a.run:
        t0 = time.perf_counter()
        res = ev.evaluate_run(a.run, truth=a.truth, method=a.method, progress=False)
        out["run"] = {"seconds": time.perf_counter() - t0, "heldout": res["heldout"],
                      "accuracy": res["accuracy"], "truth": res["truth"],
                      "fit_seconds": {k: v.get("wall_seconds") for k, v in res["fits"].items()}}
    print(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
