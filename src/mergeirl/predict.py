"""What will car A do now?  The fitted per-section policies answer for one situation or many.

Given car A's road position y (ft), its gap to the leader x_AC (ft) and the relative
velocity v_AC = v_A - v_C (ft/s), the section that holds y picks the task, the state
space bins (gap, relvel) into a state (Tables 2.1/2.2), and that task's policy
pi_m(a | s) (the policy of ``posterior.npz``, the one the report shows) gives the action
distribution.  The expected acceleration is sum_a pi(a|s) * centre of action a's interval,
with the outer action bins closed at -11.2 and 11.2 ft/s^2 as for sampling (Fig 2.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.io import read_json
from mergeirl.runfolder import MDP_JSON, POSTERIOR_NPZ, load_bounds, require_run
from mergeirl.statespace import StateSpace, thesis
from mergeirl.tasks import check_bounds, section_of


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
        }


class Predictor:
    """Per-section policies ``policy[m, s, a]`` over sections ``bounds`` in ``statespace``."""

    def __init__(self, policy: np.ndarray, bounds: np.ndarray, statespace: StateSpace) -> None:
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

    @classmethod
    def from_run(cls, run: Path | str) -> Predictor:
        """Load ``posterior.npz`` (``policy`` and ``bounds``) and the state space of ``mdp.json``."""
        run = require_run(run)
        post = run / POSTERIOR_NPZ
        if not post.exists():
            raise InputError(f"{post}: not found (run `mergeirl infer` first)")
        with np.load(post) as f:
            if "policy" not in f:
                raise InputError(f"{post}: no 'policy'")
            policy = np.array(f["policy"])
            bounds = np.array(f["bounds"]) if "bounds" in f else load_bounds(run)
        meta = read_json(run / MDP_JSON) if (run / MDP_JSON).exists() else {}
        # A run without mdp.json predates extract's provenance: the thesis's bins.
        ss = StateSpace.from_dict(meta["statespace"]) if "statespace" in meta else thesis()
        try:
            return cls(policy, bounds, ss)
        except InputError as exc:
            raise InputError(f"{post}: {exc}") from None

    # -- vectorised ---------------------------------------------------------------------------
    def predict_many(self, y: Any, gap: Any, relvel: Any) -> dict[str, np.ndarray]:
        """Arrays of the same shape (broadcast): section, state, action_probs (..., A),
        expected_accel and most_likely_action.  Positions off the road raise InputError."""
        y, gap, relvel = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (y, gap, relvel)))
        for name, v in (("y", y), ("gap", gap), ("relvel", relvel)):
            if not np.all(np.isfinite(v)):
                raise InputError(f"{name}: must be a finite number")
        m = section_of(y.ravel(), self.bounds).reshape(y.shape)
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
        return Prediction(
            section=int(out["section"]),
            state=s,
            state_label=self.statespace.state_labels()[s],
            action_probs=np.array(out["action_probs"]),
            expected_accel=float(out["expected_accel"]),
            most_likely_action=int(out["most_likely_action"]),
            action_labels=tuple(self.statespace.action_labels()),
        )


def predict(run: Path | str, y: float, gap: float, relvel: float) -> Prediction:
    """One-call form: :meth:`Predictor.from_run` then :meth:`Predictor.predict`."""
    return Predictor.from_run(run).predict(y, gap, relvel)


def format_prediction(p: Prediction, bounds: np.ndarray | None = None) -> str:
    """A readable multi-line answer for the command line."""
    where = f"section {p.section}"
    if bounds is not None:
        lo, hi = bounds[p.section]
        where += f" ({lo:g}-{hi:g} ft)"
    lines = [f"{where}, state {p.state} ({p.state_label})",
             f"most likely: {p.most_likely_label} (p = {p.action_probs[p.most_likely_action]:.3f})",
             f"expected acceleration: {p.expected_accel:+.2f} ft/s^2",
             f"P(brake) = {p.p_brake():.3f}",
             "action probabilities:"]
    width = max(len(lab) for lab in p.action_labels)
    for lab, prob in zip(p.action_labels, p.action_probs, strict=True):
        bar = "#" * int(round(prob * 40))
        lines.append(f"  {lab:<{width}}  {prob:6.3f}  {bar}")
    return "\n".join(lines)
