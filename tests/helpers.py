"""Plain helpers shared by several test modules (fixtures wrapping them are in conftest.py).

Functions that take arguments live here rather than in a test module, so that no test
module imports another one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mergeirl import io
from mergeirl.mdp import MDP
from mergeirl.solve import softmax_policy, value_iteration
from mergeirl.statespace import StateSpace, thesis

BOUNDS = [[0.0, 440.0], [440.0, 840.0], [840.0, 1200.0]]


def scattered_mdp(relvel_edges: list[float], *, seed: int = 0, gamma: float = 0.9) -> MDP:
    """A 3-gap-bin grid (gap edges 10, 20 ft) with the given relvel edges and 3 actions,
    each (s, a) moving to 3 random states with Dirichlet(1) probabilities: a T with no
    spatial structure, so that only the look-ahead links cells."""
    ss = StateSpace(gap_edges=np.array([10.0, 20.0]), relvel_edges=np.asarray(relvel_edges),
                    accel_edges=np.array([-1.0, 1.0]))
    rng = np.random.default_rng(seed)
    S, A = ss.n_states, ss.n_actions
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            nxt = rng.choice(S, size=3, replace=False)
            T[s, a, nxt] = rng.dirichlet(np.ones(3))
    return MDP(T=T, statespace=ss, gamma=gamma)


def synthetic_run(path: Path, *, seed: int = 0, n_vehicles: int = 40, frames: int = 120,
                  chains: bool = True, posterior: bool = True, sections: bool = True) -> dict:
    """A valid run folder of random arrays: trajectories sampled from known per-section
    policies (returned as ``truth``), a random transition model, a posterior and summaries."""
    rng = np.random.default_rng(seed)
    ss = thesis()
    S, A, M = ss.n_states, ss.n_actions, len(BOUNDS)
    b = np.array(BOUNDS)
    true_pol = rng.dirichlet(np.full(A, 0.5), size=(M, S))
    rows = []
    for v in range(n_vehicles):
        y = rng.uniform(-30, 300) + np.cumsum(rng.uniform(3, 9, size=frames))
        s = rng.integers(0, S)
        for f in range(frames):
            s = int(np.clip(s + rng.integers(-1, 2) * rng.choice([1, 11]), 0, S - 1))
            m = int(np.searchsorted(b[:, 1], y[f], side="right"))
            pol = true_pol[min(m, M - 1)] if 0 <= y[f] < 1200 else np.full((S, A), 1 / A)
            a = int(rng.choice(A, p=pol[s]))
            rows.append((v, v * 10, f, y[f], 40 + rng.normal(), 30.0, 0.0, float(ss.action_center(a)), s, a))
    traj = pd.DataFrame(rows, columns=["vehicle", "trajectory", "frame", "y", "vel", "gap", "relvel",
                                       "accel", "state", "action"])
    io.write_parquet(path / "trajectories.parquet", traj)
    T = rng.random((S, A, S)) ** 8
    T /= T.sum(axis=-1, keepdims=True)
    io.save_npz(path / "mdp.npz", T=T)
    io.write_json(path / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99})
    if sections:
        yy = np.arange(0, 1200, 2.5) + 1.25
        io.write_json(path / "sections.json", {
            "method": "splitmerge", "bounds": BOUNDS,
            "raw_bounds": [[0, 67.5], [67.5, 440], [440, 840], [840, 1200]],
            "support": [1000, 1200, 900], "scores": {},
            "road_profile": {"y": yy.tolist(), "vel": (40 - yy / 100).tolist(),
                             "accel": np.sin(yy / 50).tolist(), "frames": np.ones_like(yy).tolist()},
            "config": {"epsilon": 0.2}})
    if posterior:
        reward = rng.dirichlet(np.ones(A), size=(M, S))
        post = {"reward_mean": reward, "policy": true_pol, "policy_mean": true_pol,
                "c_mean": np.ones(M), "bounds": b}
        if chains:
            post["policy_chains"] = rng.dirichlet(np.ones(A), size=(4, M, S))
            post["c_trace"] = rng.gamma(5.0, size=(4, 30, M))
            post["face_trace"] = rng.poisson(500, size=(4, 30, M)).astype(float)
        io.save_npz(path / "posterior.npz", **post)
        io.write_json(path / "summary.json", {
            "model": "thesis", "method": "mcmc", "samples": 1600, "seed": 0, "ess": 350.0,
            "max_weight": None, "settings": {"seed": 0, "chains": 4, "warmup": 150, "draws": 400},
            "log_evidence": None, "seconds": 12.0, "samples_per_second": 133.0,
            "diagnostics": {"policy_rhat_max": 1.01, "policy_ess_min": 350.0,
                            "c_rhat": [1.0, 1.0, 1.0], "c_ess": [400, 410, 390]},
            "model_comparison": {"scores": {"1": -2.1, "3": -1.9}, "preferred": "3",
                                 "score": "heldout log-lik per step"}})
    return {"traj": traj, "truth": {"bounds": b, "policies": true_pol}, "T": T, "statespace": ss}


def tiny_mdp(seed: int = 0) -> MDP:
    """A 3 x 3-state, 7-action MDP with a banded random transition model."""
    ss = StateSpace(np.array([0.0, 40.0]), np.array([-5.0, 5.0]),
                    np.array([-9.0, -4.8, -0.6, 0.6, 4.8, 9.0]), gap_range=(-14, 100),
                    relvel_range=(-20, 20))
    rng = np.random.default_rng(seed)
    S, A = ss.n_states, ss.n_actions
    T = rng.random((S, A, S)) * (np.abs(np.arange(S)[:, None] - np.arange(S)[None]) <= 3)[:, None]
    T += 5 * np.eye(S)[:, None, :]
    T /= T.sum(axis=2, keepdims=True)
    return MDP(T=T, statespace=ss)


def tiny_counts(mdp: MDP, seed: int = 1, n: int = 3000, M: int = 2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    S, A = mdp.n_states, mdp.n_actions
    pis = []
    for _ in range(M):
        R = rng.dirichlet(np.full(A, 0.5), size=S)
        _, Q, _ = value_iteration(mdp.T, R, mdp.gamma, eps=1e-6)
        pis.append(softmax_policy(Q, 5.0))
    pi = np.array(pis)
    N = np.zeros((M, S, A))
    for m in range(M):
        ns = rng.multinomial(n, np.full(S, 1 / S))
        for s in range(S):
            N[m, s] = rng.multinomial(ns[s], pi[m, s])
    return N, pi


def blas_thread_counts() -> list[int]:
    """The thread count of every BLAS library loaded in this process (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
