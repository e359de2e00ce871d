"""What will car A do now?  The fitted per-section policies answer for one situation or many.

Given car A's road position y (ft), its gap to the leader x_AC (ft) and the relative
velocity v_AC = v_A - v_C (ft/s), the section that holds y picks the task, the state
space bins (gap, relvel) into a state (Tables 2.1/2.2), and that task's policy
pi_m(a | s) (the policy of ``posterior.npz``, the one the report shows) gives the action
distribution.  The expected acceleration is sum_a pi(a|s) * centre of action a's interval,
with the outer action bins closed at -11.2 and 11.2 ft/s^2 as for sampling (Fig 2.5).

Where the posterior was sampled (``policy_draws``), every number comes with its central
90% credible interval over the draws -- each action's probability, P(car A brakes) and the
expected acceleration -- and the answer says how often the training data saw that state in
that section (``counts``): a merging car should not trust a confident answer about a state
that was rarely or never seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import provenance
from mergeirl.errors import InputError
from mergeirl.runfolder import (
    MDP_JSON,
    POSTERIOR_NPZ,
    load_bounds,
    load_npz,
    load_statespace,
    require_run,
)
from mergeirl.statespace import StateSpace, thesis
from mergeirl.tasks import check_bounds, section_of

INTERVAL = 0.9  # central credible interval of every predicted number
RARE_VISITS = 20  # training frames below which a state counts as rarely seen


@dataclass(frozen=True)
class Prediction:
    """Car A's predicted behaviour in one situation."""

    section: int
    state: int
    state_label: str
    action_probs: np.ndarray
    expected_accel: float
    most_likely_action: int
    action_labels: tuple[str, ...]
    #: central 90% credible intervals over the posterior draws: "action_probs" (A, 2),
    #: "p_brake" (2,), "expected_accel" (2,); empty where the posterior has no draws
    intervals: dict[str, np.ndarray] = field(default_factory=dict)
    #: training frames of this (section, state); None where the run has no counts
    visits: int | None = None

    @property
    def seen(self) -> str:
        """``never``, ``rarely`` (fewer than RARE_VISITS frames), ``often`` or ``unknown``."""
        if self.visits is None:
            return "unknown"
        return "never" if self.visits == 0 else "rarely" if self.visits < RARE_VISITS else "often"

    @property
    def most_likely_label(self) -> str:
        return self.action_labels[self.most_likely_action]

    def p_brake(self) -> float:
        """Probability that car A brakes (any braking action: acceleration below zero bin)."""
        return float(sum(p for p, lab in zip(self.action_probs, self.action_labels, strict=True)
                         if "brake" in lab))

    def to_dict(self) -> dict[str, Any]:
        return {
            "section": self.section,
            "state": self.state,
            "state_label": self.state_label,
            "action_probs": {lab: float(p) for lab, p in zip(self.action_labels, self.action_probs,
                                                             strict=True)},
            "expected_accel": self.expected_accel,
            "most_likely_action": self.most_likely_action,
            "most_likely_label": self.most_likely_label,
            "p_brake": self.p_brake(),
            "interval": INTERVAL,
            "intervals": {
                "action_probs": {lab: [float(v) for v in iv] for lab, iv in
                                 zip(self.action_labels, self.intervals["action_probs"],
                                     strict=True)},
                "p_brake": [float(v) for v in self.intervals["p_brake"]],
                "expected_accel": [float(v) for v in self.intervals["expected_accel"]],
            } if self.intervals else None,
            "visits": self.visits,
            "seen": self.seen,
        }


class Predictor:
    """Per-section policies ``policy[m, s, a]`` over sections ``bounds`` in ``statespace``."""

    def __init__(self, policy: np.ndarray, bounds: np.ndarray, statespace: StateSpace, *,
                 draws: np.ndarray | None = None, counts: np.ndarray | None = None) -> None:
        policy = np.asarray(policy, dtype=np.float64)
        bounds = check_bounds(bounds)
        ss = statespace
        if policy.shape != (bounds.shape[0], ss.n_states, ss.n_actions):
            raise InputError(f"policy has shape {policy.shape}, expected "
                             f"{(bounds.shape[0], ss.n_states, ss.n_actions)} (sections, states, actions)")
        self.policy = policy
        self.bounds = bounds
        self.statespace = ss
        self.action_centers = ss.action_center(np.arange(ss.n_actions))
        self.brake = self.action_centers < 0
        # posterior draws (D, M, S, A) for the credible intervals, training counts (M, S, A)
        self.draws = None
        if draws is not None:
            d = np.asarray(draws)
            self.draws = d.reshape(-1, *policy.shape) if d.shape[-3:] == policy.shape else None
        self.counts = (np.asarray(counts) if counts is not None
                       and np.shape(counts) == policy.shape else None)

    @classmethod
    def from_run(cls, run: Path | str) -> Predictor:
        """Load ``posterior.npz`` (``policy`` and ``bounds``) and the state space of ``mdp.json``."""
        run = require_run(run)
        post = run / POSTERIOR_NPZ
        if not post.exists():
            raise InputError(f"{post}: not found (run `mergeirl infer` first)")
        provenance.check(run, "predict")  # a posterior made from other data is refused
        f = load_npz(post, ("policy",))
        policy = f["policy"]
        draws = f["policy_draws"] if "policy_draws" in f else None
        counts = f["counts"] if "counts" in f else None
        bounds = f["bounds"] if "bounds" in f else load_bounds(run)
        # A run without mdp.json predates extract's provenance: the thesis's bins.
        ss = load_statespace(run) if (run / MDP_JSON).exists() else thesis()
        if not (np.issubdtype(policy.dtype, np.floating) and np.all(np.isfinite(policy))):
            raise InputError(f"{post}: 'policy' is not an array of probabilities")
        try:
            return cls(policy, bounds, ss, draws=draws, counts=counts)
        except (InputError, TypeError, ValueError) as exc:
            raise InputError(f"{post}: {exc}") from None

    # -- vectorised ---------------------------------------------------------------------------
    def predict_many(self, y: Any, gap: Any, relvel: Any) -> dict[str, np.ndarray]:
        """Arrays of the same shape (broadcast): section, state, action_probs (..., A),
        expected_accel and most_likely_action.  Positions off the road raise InputError; both
        ends of the road are on it (its top end, e.g. 1200 ft, is in the last section)."""
        y, gap, relvel = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (y, gap, relvel)))
        for name, v in (("y", y), ("gap", gap), ("relvel", relvel)):
            if not np.all(np.isfinite(v)):
                raise InputError(f"{name}: must be a finite number")
        m = section_of(y.ravel(), self.bounds).reshape(y.shape)
        m = np.where(y == self.bounds[-1, 1], self.bounds.shape[0] - 1, m)  # the ends inclusive
        if np.any(m < 0):
            bad = float(y[m < 0].ravel()[0])
            lo, hi = self.bounds[0, 0], self.bounds[-1, 1]
            raise InputError(f"y={bad:g} ft: outside the road's sections ({lo:g}-{hi:g} ft)")
        s = self.statespace.state_of(gap, relvel)
        probs = self.policy[m, s]
        return {
            "section": m,
            "state": s,
            "action_probs": probs,
            "expected_accel": probs @ self.action_centers,
            "most_likely_action": probs.argmax(axis=-1),
        }

    def predict(self, y: float, gap: float, relvel: float) -> Prediction:
        """Car A's action distribution, expected acceleration (ft/s^2) and section at one point."""
        out = self.predict_many(float(y), float(gap), float(relvel))
        s = int(out["state"])
        m = int(out["section"])
        intervals: dict[str, np.ndarray] = {}
        if self.draws is not None:
            q = [(1 - INTERVAL) / 2, (1 + INTERVAL) / 2]
            pd_ = np.asarray(self.draws[:, m, s], dtype=np.float64)  # (D, A)
            intervals = {"action_probs": np.quantile(pd_, q, axis=0).T,
                         "p_brake": np.quantile(pd_[:, self.brake].sum(axis=1), q),
                         "expected_accel": np.quantile(pd_ @ self.action_centers, q)}
        return Prediction(
            section=int(out["section"]),
            state=s,
            state_label=self.statespace.state_labels()[s],
            action_probs=np.array(out["action_probs"]),
            expected_accel=float(out["expected_accel"]),
            most_likely_action=int(out["most_likely_action"]),
            action_labels=tuple(self.statespace.action_labels()),
            intervals=intervals,
            visits=None if self.counts is None else int(self.counts[m, s].sum()),
        )


def predict(run: Path | str, y: float, gap: float, relvel: float) -> Prediction:
    """One-call form: :meth:`Predictor.from_run` then :meth:`Predictor.predict`."""
    return Predictor.from_run(run).predict(y, gap, relvel)


def format_prediction(p: Prediction, bounds: np.ndarray | None = None) -> str:
    """A readable multi-line answer for the command line (with the 90% intervals and how
    often the state was seen, where the run has them)."""
    where = f"section {p.section}"
    if bounds is not None:
        lo, hi = bounds[p.section]
        where += f" ({lo:g}-{hi:g} ft)"
    iv = p.intervals

    def ci(key: str, fmt: str) -> str:
        if not iv:
            return ""
        lo_, hi_ = iv[key]
        return f"  [{INTERVAL:.0%} interval {lo_:{fmt}} to {hi_:{fmt}}]"

    lines = [f"{where}, state {p.state} ({p.state_label})"]
    if p.visits is not None:
        note = {"never": "never seen in this section's training data: the answer is the "
                         "prior's and the neighbouring states'",
                "rarely": "rarely seen in this section's training data",
                "often": "seen"}[p.seen]
        lines.append(f"training frames in this state and section: {p.visits} ({note})")
    lines += [f"most likely: {p.most_likely_label} (p = {p.action_probs[p.most_likely_action]:.3f})",
              f"expected acceleration: {p.expected_accel:+.2f} ft/s^2" + ci("expected_accel", "+.2f"),
              f"P(brake) = {p.p_brake():.3f}" + ci("p_brake", ".3f"),
              "action probabilities:"]
    width = max(len(lab) for lab in p.action_labels)
    for j, (lab, prob) in enumerate(zip(p.action_labels, p.action_probs, strict=True)):
        bar = "#" * int(round(prob * 40))
        band = f"  [{iv['action_probs'][j][0]:.3f}, {iv['action_probs'][j][1]:.3f}]" if iv else ""
        lines.append(f"  {lab:<{width}}  {prob:6.3f}{band}  {bar}")
    return "\n".join(lines)
