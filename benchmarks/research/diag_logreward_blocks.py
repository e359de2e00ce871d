"""Which block holds the log-reward chart back?  Prints one JSON object (about 9 minutes).

    .venv/bin/python benchmarks/research/diag_logreward_blocks.py [--warmup 300] [--draws 200]

On the bench's simulated thesis-size data (3 sections), runs NUTS in the log-reward chart
(:mod:`mergeirl.inference.thesis.logreward`, 2 chains, tree depth 7) three times: with every block
free, with alpha pinned at ``--alpha`` for every state, and with c pinned at ``--c`` per
task (the free run's posterior means).  A pinned block is replaced in the density by its
value, and its own coordinates get a standard normal so the target stays proper (they do
not touch the rest).  If pinning a block made the policy entries converge, that block
would be the slow one.

The pinned runs go through the package's own fit (:func:`mergeirl.inference.thesis.mcmc.fit`,
chains in this process) with ``logreward.Target`` replaced for the duration of the fit by
the pinned subclass (``logreward.build`` constructs ``logreward.Target``), so every other
part of the sampler -- start, seeds, settings, diagnostics -- is the shipped one.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchmarks/: bench_mcmc

from bench_mcmc import prepare, weighted_hellinger  # noqa: E402
from mergeirl.inference.thesis import logreward, mcmc  # noqa: E402


def pinned_target(block: str, value: np.ndarray) -> type:
    """A :class:`logreward.Target` whose ``block`` ("alpha" or "c") is held at ``value``."""
    base = logreward.Target

    class Pinned(base):  # type: ignore[misc, valid-type]
        def _where(self) -> slice:
            lay = self.layout
            n = lay.M * lay.S * lay.A
            return slice(n, n + lay.S) if block == "alpha" else slice(lay.size - lay.M, lay.size)

        def _pin(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = np.asarray(x, dtype=np.float64)
            xa = x.copy()
            xa[self._where()] = np.log(value)
            return xa, x[self._where()] - np.log(value)

        def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
            xa, free = self._pin(x)
            lp, g = base.value_and_grad(self, xa)
            g = g.copy()
            g[self._where()] = -free
            return lp - 0.5 * float(free @ free), g

        def policy(self, x: np.ndarray):  # type: ignore[no-untyped-def]
            return base.policy(self, self._pin(x)[0])

    return Pinned


def run(N, n_traj, mdp, truth, args, block: str | None, value=None) -> dict:
    cls = (logreward.Target if block is None
           else pinned_target(block, np.asarray(value, dtype=np.float64)))
    with mock.patch.object(logreward, "Target", cls):
        t0 = time.perf_counter()
        r = mcmc.fit(N, n_traj, mdp, seed=0, chains=2, warmup=args.warmup, draws=args.draws,
                     max_tree_depth=7, workers=1, progress=False, chart="rewards")
    d = r.diagnostics
    return {"pinned": block, "value": None if value is None else list(map(float, np.ravel(value))),
            "seconds": round(time.perf_counter() - t0, 1),
            "policy_rhat_max": d["policy_rhat_max"],
            "policy_rhat_frac_below_1.05": d.get("policy_rhat_frac_below_1.05"),
            "policy_ess_min": d["policy_ess_min"], "c_rhat": d["c_rhat"],
            "c_mean_per_chain": r.c_trace.mean(axis=1).tolist(),
            "step_size": r.step_size.tolist(), "num_steps_mean": r.num_steps_mean.tolist(),
            "hellinger_to_truth": weighted_hellinger(r.policy_mean, truth["policies"], N)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--alpha", type=float, default=0.4)
    ap.add_argument("--c", default="7.75,6.55,9.12", help="c per task, comma-separated")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        _, mdp, truth, N, n_traj = prepare(Path(tmp), "three", 0, False)
        S = mdp.n_states
        out = {"command": " ".join(["benchmarks/research/diag_logreward_blocks.py", *sys.argv[1:]]),
               "free": run(N, n_traj, mdp, truth, args, None),
               "alpha_pinned": run(N, n_traj, mdp, truth, args, "alpha", np.full(S, args.alpha)),
               "c_pinned": run(N, n_traj, mdp, truth, args, "c",
                               [float(v) for v in args.c.split(",")])}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
