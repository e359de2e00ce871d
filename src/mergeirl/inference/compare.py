"""Does car A change policy along the road?  The thesis's hypothesis as a model comparison.

:func:`compare_sections` scores a model fitted with K = 1, 2, 3, 4 sections by the held-out
log-likelihood per step of a seeded fifth of the vehicles (split by vehicle): the optimal
K-section bounds on the *training* vehicles (:func:`mergeirl.sections.segment`, sections at
least 50 ft long) are fitted with ``fit_policy`` and the held-out frames scored by the
posterior mean policy.  Higher is better; ``preferred`` is the best K.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from mergeirl.mdp import MDP


def compare_sections(traj: Any, mdp: MDP, fit_policy: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     *, ks: tuple[int, ...] = (1, 2, 3, 4),
                     extra: dict[int, np.ndarray] | None = None, fraction: float = 0.2,
                     seed: int = 0, road: tuple[float, float] = (0.0, 1200.0)) -> dict[str, Any]:
    """Held-out log-likelihood per step with K sections, for each K in ``ks``.

    ``fit_policy(N, n_traj) -> policy (M, S, A)`` fits the model to per-task counts of the
    training vehicles; ``extra`` adds named candidate bounds (e.g. the run's own sections);
    ``road`` is the window the sections tile (the run's, :func:`mergeirl.runfolder.load_road`).
    """
    from mergeirl import sections as sec
    from mergeirl.tasks import heldout_split, score_policy, task_counts

    train, test = heldout_split(traj, fraction, seed)
    ss = mdp.statespace
    counts = sec.atom_counts(train["y"].to_numpy(), train["state"].to_numpy(),
                             train["action"].to_numpy(), ss.n_states, ss.n_actions, road=road)
    # sections of at least 50 ft (20 atoms): no slivers at the sparse ends of the road
    seg = sec.segment(counts, max_sections=max(ks), seed=seed, min_atoms=20, road=road,
                      rule="best")
    candidates = {k: np.asarray(seg.bounds_by_k[k]) for k in ks if k in seg.bounds_by_k}
    for k, b in (extra or {}).items():
        candidates.setdefault(int(k), np.asarray(b))
    scores: dict[str, float] = {}
    bounds_used: dict[str, list[list[float]]] = {}
    steps = 0
    for k, b in sorted(candidates.items()):
        N, n_traj = task_counts(train, b, ss.n_states, ss.n_actions)
        scored = score_policy(fit_policy(N, n_traj), test, b)
        steps = int(scored["steps"])
        scores[str(k)] = float(scored["loglik_per_step"])
        bounds_used[str(k)] = b.tolist()
    preferred = int(max(scores, key=lambda key: scores[key]))
    return {"scores": scores, "preferred": preferred, "score": "heldout_loglik",
            "per": "step", "heldout_steps": steps, "bounds": bounds_used,
            "fraction": fraction, "seed": seed}
