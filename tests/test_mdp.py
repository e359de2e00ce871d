"""The MDP record and its held-action step (mergeirl.mdp)."""

from __future__ import annotations

import numpy as np
import pytest

from mergeirl import statespace
from mergeirl.mdp import DT, GAMMA, MDP, held

SS = statespace.thesis()


def _shift_mdp() -> MDP:
    """Action a moves state s to min(s + a, S - 1) with certainty: k frames move it k a."""
    S, A = SS.n_states, SS.n_actions
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            T[s, a, min(s + a, S - 1)] = 1.0
    return MDP(T=T, statespace=SS)


def test_one_frame_is_the_thesis_mdp_itself():
    mdp = _shift_mdp()
    assert held(mdp, 1) is mdp


def test_a_held_action_moves_a_deterministic_chain_k_times_as_far():
    mdp, k = _shift_mdp(), 4
    out = held(mdp, k)
    S, A = mdp.n_states, mdp.n_actions
    for s in (0, 17, S - 3):
        for a in range(A):
            expect = np.zeros(S)
            expect[min(s + k * a, S - 1)] = 1.0
            np.testing.assert_array_equal(out.T[s, a], expect)
    assert out.gamma == pytest.approx(GAMMA**k)
    assert out.dt == pytest.approx(k * DT)
    assert out.statespace is mdp.statespace


def test_a_held_action_is_the_k_step_chain_of_that_action():
    rng = np.random.default_rng(3)
    S, A = SS.n_states, SS.n_actions
    T = rng.dirichlet(np.full(S, 0.05), size=(S, A))
    mdp = MDP(T=T, statespace=SS, gamma=0.9)
    out = held(mdp, 3)
    for a in range(A):
        Ta = T[:, a, :]
        np.testing.assert_allclose(out.T[:, a, :], Ta @ Ta @ Ta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out.T.sum(axis=2), 1.0, atol=1e-12)
    assert out.gamma == pytest.approx(0.9**3)


@pytest.mark.parametrize("frames", [0, -2, 1.5, True, "3"])
def test_held_refuses_a_frame_count_that_is_not_a_whole_number_from_one(frames):
    with pytest.raises(ValueError, match="frames must be a whole number >= 1"):
        held(_shift_mdp(), frames)


def test_held_refuses_a_transition_model_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"shape \(S, A, S\)"):
        held(MDP(T=np.ones((4, 2, 3)) / 3, statespace=SS), 2)
