"""Proposals for likelihood weighting: the prior (thesis Fig 4.5) or one built from the data.

The thesis samples from the prior and proposes (Ch. 5, "Implicit sampling") a data-informed
proposal that overlaps the posterior.  The ``data`` proposal keeps beta and alpha from the
prior and replaces, for every task m,

* each visited state's reward row by ``Dir(alpha[s] A w_ms)``: the prior's total
  concentration ``A alpha[s]`` (so rows stay as sparse as the prior makes them) but mean
  ``w_ms = (1 - floor) softmax_a(temperature N_eff[m, s, a]) + floor / A`` instead of 1/A, so
  that the row's dominant action tends to be the one the drivers took.  ``N_eff`` are the
  counts as the likelihood sees them (``N / n_traj`` when it is divided, as in the thesis).
  With a small alpha a Dirichlet row is near a vertex j with probability about its mean
  w_j, so the factor ``p / q`` of a row is about ``(1 / A) / w_j <= 1 / floor``;
* ``c_m`` by a draw conditional on the sample's own Q_m: a Gamma with the mode of the task's
  (tempered) log-likelihood in c, ``c^``, and variance ``inflation / H`` (H the curvature
  there; the log-likelihood is concave in c), mixed with the prior Exp(beta) (weight
  ``c_mix``, a defensive mixture, Hesterberg 1995).

Unvisited states and tasks without data keep the prior.  Each sample's log weight carries
``log p - log q`` of the replaced parts (:mod:`mergeirl.inference.lw`), so the estimator is
consistent for the thesis's posterior.  The ``conjugate`` variant (``rows="conjugate"``)
instead adds ``min(n_eff, strength) t_ms`` to the Dirichlet parameters (t the smoothed
action frequency), the posterior of a surrogate model where the policy equals the reward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

PROPOSALS = ("prior", "data")

DEFAULTS: dict[str, Any] = {
    "rows": "vertex",  # "vertex" or "conjugate"
    "temperature": 0.3,  # vertex rows: w = softmax(temperature N_eff)
    "floor": 0.3,  # vertex rows: share of the uniform mean in w
    "strength": 20.0,  # conjugate rows: cap on the added concentration
    "row_mix": 0.0,  # weight of the prior row in a mixture (0: none)
    "c_mix": 0.1,  # weight of the prior Exp(beta) in the c proposal
    "c_inflation": 2.0,  # variance inflation of the Laplace approximation for c
}


@dataclass(frozen=True)
class Proposal:
    """What the sampling kernel needs.

    Visited rows (``has_rows[m, s]``) are drawn from ``Dir(alpha[s] mult[m, s] + add[m, s])``
    (mixed with the prior row with weight ``row_mix``); ``c_cond`` switches on the
    conditional c proposal (Gamma from the Laplace approximation, prior weight ``c_mix``,
    variance inflation ``c_infl``).
    """

    kind: str
    mult: np.ndarray
    add: np.ndarray
    has_rows: np.ndarray
    row_mix: float
    c_cond: bool
    c_mix: float
    c_infl: float
    options: dict[str, Any]

    @property
    def is_prior(self) -> bool:
        return self.kind == "prior"

    def to_dict(self) -> dict[str, Any]:
        """A summary for summary.json."""
        return {"kind": self.kind, **self.options,
                "proposed_rows": self.has_rows.sum(axis=1).tolist()}


def prior_proposal(n_tasks: int, n_states: int, n_actions: int) -> Proposal:
    """The thesis's proposal: the prior itself (all weights are likelihoods)."""
    M, S, A = n_tasks, n_states, n_actions
    return Proposal(kind="prior", mult=np.ones((M, S, A)), add=np.zeros((M, S, A)),
                    has_rows=np.zeros((M, S), bool), row_mix=0.0, c_cond=False, c_mix=1.0,
                    c_infl=1.0, options={})


def effective_counts(N: np.ndarray, n_traj: np.ndarray, divide: bool) -> np.ndarray:
    """The counts as the likelihood sees them: N / n_traj per task when ``divide``."""
    N = np.asarray(N, dtype=np.float64)
    if not divide:
        return N
    n = np.asarray(n_traj, dtype=np.float64)
    scale = np.where(n > 0, 1.0 / np.where(n > 0, n, 1.0), 0.0)
    return N * scale[:, None, None]


def data_proposal(N: np.ndarray, n_traj: np.ndarray, *, divide: bool = True,
                  c_free: bool = False, **options: Any) -> Proposal:
    """The data-informed proposal of the module docstring (options: see :data:`DEFAULTS`)."""
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"data proposal: unknown options {sorted(unknown)}")
    opt = {**DEFAULTS, **options}
    if opt["rows"] not in ("vertex", "conjugate", "prior"):
        raise ValueError("data proposal: rows must be 'vertex', 'conjugate' or 'prior', got "
                         f"{opt['rows']!r}")
    if not (0.0 < opt["floor"] <= 1.0 and opt["temperature"] >= 0.0 and opt["strength"] > 0.0
            and 0.0 <= opt["row_mix"] < 1.0 and 0.0 < opt["c_mix"] <= 1.0
            and opt["c_inflation"] > 0.0):
        raise ValueError(f"data proposal: option out of range in {opt}")
    N = np.asarray(N, dtype=np.float64)
    M, S, A = N.shape
    N_eff = effective_counts(N, n_traj, divide)
    n = N.sum(axis=-1)
    has = (n > 0) & (opt["rows"] != "prior")
    if opt["rows"] == "vertex":
        z = opt["temperature"] * N_eff
        z = np.exp(z - z.max(axis=-1, keepdims=True))
        w = (1.0 - opt["floor"]) * z / z.sum(axis=-1, keepdims=True) + opt["floor"] / A
        mult = np.where(has[..., None], A * w, 1.0)
        add = np.zeros((M, S, A))
    else:
        kappa = np.minimum(N_eff.sum(axis=-1), opt["strength"])
        t = (N + 0.5) / (n[..., None] + 0.5 * A)
        mult = np.ones((M, S, A))
        add = np.where(has[..., None], kappa[..., None] * t, 0.0)
    return Proposal(kind="data", mult=mult, add=add, has_rows=has, row_mix=float(opt["row_mix"]),
                    c_cond=not c_free, c_mix=float(opt["c_mix"]),
                    c_infl=float(opt["c_inflation"]), options=opt)


def make_proposal(kind: str, N: np.ndarray, n_traj: np.ndarray, *, divide: bool = True,
                  c_free: bool = False, **options: Any) -> Proposal:
    """``prior`` or ``data`` (options: see :data:`DEFAULTS`)."""
    M, S, A = np.shape(N)
    if kind == "prior":
        if options:
            raise ValueError(f"the prior proposal takes no options, got {sorted(options)}")
        return prior_proposal(M, S, A)
    if kind == "data":
        return data_proposal(N, n_traj, divide=divide, c_free=c_free, **options)
    raise ValueError(f"unknown proposal {kind!r} (choose {', '.join(PROPOSALS)})")
