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


def held(mdp: MDP, frames: int) -> MDP:
    """The MDP whose step is one action held for ``frames`` frames.

    Its transition model is the one-frame chain's ``k``-step power under a fixed action,
    ``T_k[., a, .] = T[., a, .]^k`` (k = ``frames``), its discount ``gamma^k`` and its step
    ``k dt``: a decision that lasts k frames, built from ``mdp.T`` alone (a car's position
    inside its cell is forgotten after every frame, as in the one-frame chain).  The
    thesis's MDP is ``frames = 1``, returned as it is.  A car moves a few feet in one
    0.1-s frame against cells 14 ft and 10 ft/s wide, so one frame's T separates the
    actions only through the points near a cell's edge; held for about a second, an action
    moves the car across cells (docs/evaluation.md, "Where the loss sits").
    """
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"held: frames must be a whole number >= 1, got {frames!r}")
    if frames == 1:
        return mdp
    T = np.asarray(mdp.T, dtype=np.float64)
    if T.ndim != 3 or T.shape[0] != T.shape[2]:
        raise ValueError(f"held: the MDP's T must have shape (S, A, S), got {T.shape}")
    Tk = np.linalg.matrix_power(T.transpose(1, 0, 2), int(frames)).transpose(1, 0, 2)
    return MDP(T=np.ascontiguousarray(Tk), statespace=mdp.statespace,
               gamma=float(mdp.gamma) ** int(frames), dt=float(mdp.dt) * int(frames))
