"""Choosing the structured model's decision step (``hold_frames``) by cross-validation over cells.

With ``hold_frames = k`` the structured model looks ahead through ``gamma^k T_a^k``: an
action held for k frames (:func:`mergeirl.mdp.held`).  The Laplace evidence that empirical
Bayes maximises preferred the longest step on both data sets where it was measured, also on
the one where that step predicts worse in cells no frame informs (docs/evaluation.md, "A
decision step of several frames").  What a user needs the values for is that prediction, so this module
asks it of the counts directly (a predictive choice in the sense of Geisser & Eddy 1979, with
cells as the units left out):

1. draw ``designs`` seeded sets of a ``share`` of the visited (section, state) cells;
2. for each set and each candidate k, remove the set's counts and fit the Laplace
   posterior of the structured model (:func:`mergeirl.inference.structured.prepare`:
   empirical Bayes, the mode, the whitening; no NUTS);
3. score the removed cells' counts under that posterior's predictive: a removed cell's
   centred logits are ``N(W_c h*, W_c Sigma W_c^T + L_c L_c^T)`` (``Sigma`` the Laplace
   posterior of the visited cells' logits, ``W_c`` and ``L_c`` the prior's conditional
   given them: :func:`mergeirl.inference.structured.unvisited_marginals`), and the
   predictive is the mean of their softmax over antithetic draws, the same draws for
   every k (common random numbers);
4. choose the k with the largest summed log score (the smallest k among ties).

On the planning truth's seeds 0-3 it chooses k = 1 / 5 / 1 / 1: where one k gains clearly on
held-out vehicles in removed cells (seed 1: +0.0033 per step against ``smooth_bc`` at k = 5,
+0.0008 at k = 1) it finds it, and where the k differ by less than 0.0005 per step it keeps
k = 1 or follows the draw of the cells (``benchmarks/research/loo_cells_hold.py``,
docs/evaluation.md, "Choosing k from the training vehicles").  Cost: ``designs x
len(candidates)`` prepares, about 2-3 minutes on the simulated demo's data with the
defaults.  Geisser & Eddy 1979 (JASA 74(365)): "A predictive approach to model selection".
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.inference import nuts, structured
from mergeirl.inference.options import StructuredOptions
from mergeirl.mdp import MDP

__all__ = ["CANDIDATES", "HoldFramesChoice", "choose_hold_frames", "removed_cell_loglik"]

CANDIDATES = (1, 5, 10)  # frames: the thesis's step, half a second, one second
DESIGNS = 5
SHARE = 0.1  # of the visited cells, as the evaluation's unseen-cell design
DRAWS = 256  # antithetic draws of a removed cell's logits


@dataclass(frozen=True)
class HoldFramesChoice:
    """The choice and what it rests on.

    ``hold_frames``: the chosen k; ``loglik``: per candidate, the log score per frame over
    every design's removed cells; ``per_design``: per candidate, each design's log score
    (nats); ``frames``: the removed cells' frames per design; ``cells``: the removed cells
    per design (``m * S + s``)."""

    hold_frames: int
    candidates: tuple[int, ...]
    loglik: dict[int, float]
    per_design: dict[int, tuple[float, ...]]
    frames: tuple[int, ...]
    cells: tuple[tuple[int, ...], ...]
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (candidates as string keys)."""
        return {"hold_frames": self.hold_frames, "candidates": list(self.candidates),
                "how": "cross-validation over cells (Laplace posterior)",
                "loglik": {str(k): v for k, v in self.loglik.items()},
                "per_design": {str(k): list(v) for k, v in self.per_design.items()},
                "frames": list(self.frames), "designs": len(self.cells),
                "seconds": self.seconds}


def removed_cell_loglik(data: dict[str, np.ndarray], cells: np.ndarray, counts: np.ndarray,
                        *, draws: int = DRAWS, rng: np.random.Generator) -> np.ndarray:
    """Per cell of ``cells`` (``m * S + s``, unvisited in ``data``: :func:`structured.prepare`'s
    output), ``sum_a counts_c(a) log E[softmax(H h_c)_a]`` with ``h_c`` under the Laplace
    posterior's predictive ``N(W_c h*, W_c Sigma W_c^T + L_c L_c^T)`` (``Sigma = M_white
    M_white^T``); the expectation by ``draws`` antithetic draws (rounded up to even)."""
    M, S, A = data["N"].shape
    K = A - 1
    cells = np.asarray(cells, dtype=np.int64)
    seen = np.intersect1d(cells, data["vis_m"] * S + data["vis_s"])
    if seen.size:
        raise ValueError(f"cells {seen[:5].tolist()} are visited in the fit: nothing was "
                         "left out")
    with nuts.blas_threads(structured.PREPARE_BLAS_THREADS):
        rest, W, Sf = structured.conditional(data)
    marg = structured.unvisited_marginals(data, rest, W, Sf)
    where = {int(m * S + s): i for i, (m, s) in enumerate(zip(marg["m"], marg["s"],
                                                               strict=True))}
    half = (draws + 1) // 2
    eps = rng.standard_normal((half, K))
    eps = np.concatenate([eps, -eps])
    H, hstar, Mw = data["H"], data["hstar"], data["M_white"]
    out = np.empty(cells.size)
    for j, c in enumerate(cells):
        i = where[int(c)]
        Wc = marg["W"][i * K:(i + 1) * K]
        B = Wc @ Mw
        cov = B @ B.T + marg["L"][i] @ marg["L"][i].T
        cov = 0.5 * (cov + cov.T)
        R = np.linalg.cholesky(cov + structured.JITTER * max(np.trace(cov) / K, 1e-300)
                               * np.eye(K))
        logits = (Wc @ hstar + eps @ R.T) @ H.T
        logits -= logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        out[j] = float(np.asarray(counts[j], dtype=np.float64) @ np.log(p.mean(axis=0)))
    return out


def _check(N: np.ndarray, candidates: Sequence[int], designs: int, share: float,
           opts: StructuredOptions) -> dict[int, StructuredOptions]:
    """The options per candidate (each k checked as the option ``hold_frames`` is), after
    checking the other arguments."""
    if opts.scales != "fixed":
        raise InputError(f"scales = {opts.scales!r}: choosing hold_frames needs the Laplace "
                         "posterior of scales = \"fixed\"")
    if isinstance(candidates, (str, bytes)) or len(candidates) == 0:
        raise InputError("hold_frames candidates: give one or more whole numbers of frames")
    per_k = {}
    for k in candidates:
        o = StructuredOptions.make({"hold_frames": k}, base=opts)
        per_k[o.hold_frames] = o
    if isinstance(designs, bool) or not isinstance(designs, (int, np.integer)) or designs < 1:
        raise InputError(f"designs: {designs!r}; give a whole number of 1 or more")
    if isinstance(share, bool) or not 0.0 < float(share) < 1.0:
        raise InputError(f"share: {share!r}; give a share of the visited cells in (0, 1)")
    if N.ndim != 3:
        raise InputError(f"N: shape {N.shape}; expected (sections, states, actions)")
    return {k: per_k[k] for k in sorted(per_k)}


def choose_hold_frames(N: np.ndarray, n_traj: np.ndarray, mdp: MDP,
                       options: StructuredOptions | None = None, *,
                       candidates: Sequence[int] = CANDIDATES, designs: int = DESIGNS,
                       share: float = SHARE, seed: int = 0, draws: int = DRAWS,
                       progress: bool = False) -> HoldFramesChoice:
    """Choose ``hold_frames`` among ``candidates`` by leaving out a seeded ``share`` of the
    visited (section, state) cells of the counts ``N`` (M, S, A), ``designs`` times, and
    scoring their counts under each candidate's Laplace posterior predictive (the module's
    steps 1-4).  ``options`` are the structured model's (its ``hold_frames`` is ignored;
    pass the run's ``phi`` there as a fit would).  The same ``seed`` gives the same designs,
    draws and choice."""
    t0 = time.perf_counter()
    N = np.asarray(N, dtype=np.float64)
    per_k = _check(N, candidates, designs, share, options or StructuredOptions())
    ks = tuple(per_k)
    A = N.shape[2]
    flat = N.reshape(-1, A)
    visited = np.flatnonzero(flat.sum(axis=1) > 0)
    if visited.size < 2:
        raise InputError(f"hold_frames: {visited.size} visited (section, state) cell(s); "
                         "leaving cells out needs at least 2")
    size = int(min(visited.size - 1, max(1, round(share * visited.size))))
    draw = np.random.default_rng([seed, 17])
    sets = [np.sort(draw.choice(visited, size=size, replace=False)) for _ in range(designs)]
    scores: dict[int, list[float]] = {k: [] for k in ks}
    for d, cells in enumerate(sets):
        kept = flat.copy()
        kept[cells] = 0.0
        for k in ks:
            data = structured.prepare(kept.reshape(N.shape), n_traj, mdp, per_k[k])
            ll = removed_cell_loglik(data, cells, flat[cells], draws=draws,
                                     rng=np.random.default_rng([seed, 18, d]))
            scores[k].append(float(ll.sum()))
            if progress:
                print(f"hold_frames: design {d + 1}/{designs}, k = {k}: "
                      f"{ll.sum() / flat[cells].sum():.5f} per frame", file=sys.stderr,
                      flush=True)
    frames = tuple(int(flat[c].sum()) for c in sets)
    total = float(sum(frames))
    loglik = {k: float(sum(v)) / total for k, v in scores.items()}
    best = max(loglik.values())
    chosen = next(k for k in ks if loglik[k] == best)
    return HoldFramesChoice(chosen, ks, loglik, {k: tuple(v) for k, v in scores.items()},
                            frames, tuple(tuple(int(c) for c in s) for s in sets),
                            time.perf_counter() - t0)
