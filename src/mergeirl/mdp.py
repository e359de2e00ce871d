"""The tabular MDP of car A: transition model, state space and discount (thesis Ch. 2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mergeirl.statespace import StateSpace

GAMMA = 0.99  # thesis
DT = 0.1  # s, NGSIM frame interval


@dataclass(frozen=True)
class MDP:
    """``T[s, a, s']`` = P(s' | s, a); rows sum to 1."""

    T: np.ndarray
    statespace: StateSpace
    gamma: float = GAMMA
    dt: float = DT

    @property
    def n_states(self) -> int:
        return int(self.T.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.T.shape[1])
