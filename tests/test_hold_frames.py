"""Tests of choosing the structured model's decision step (mergeirl.inference.hold_frames)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import scattered_mdp
from mergeirl.errors import InputError
from mergeirl.inference import hold_frames as hf
from mergeirl.inference import structured as st
from mergeirl.mdp import MDP, held
from mergeirl.solve import softmax_policy


def grid_mdp(seed: int = 0, gamma: float = 0.9) -> MDP:
    """3 x 4 grid (12 states), 3 actions; each (s, a) moves to 3 random states."""
    return scattered_mdp([-5.0, 0.0, 5.0], seed=seed, gamma=gamma)


def fixed(**kw) -> st.StructuredOptions:
    kw.setdefault("anisotropy", 1.0)
    kw.setdefault("whiten_dtype", "float64")
    return st.StructuredOptions(**kw)


def test_removed_cell_score_is_the_laplace_predictive_by_brute_force():
    """The predictive of a left-out cell: h_vis from its Laplace posterior, then the cell's
    logits from the prior's conditional given h_vis; compared with 200,000 such draws."""
    mdp = grid_mdp()
    rng = np.random.default_rng(1)
    N = rng.multinomial(40, [0.5, 0.3, 0.2], size=(2, mdp.n_states)).astype(np.float64)
    cell = 5  # section 0, state 5
    counts = N[0, cell].copy()
    N[0, cell] = 0.0
    opts = fixed(scale_values=(1.0, 0.5, 0.8, 0.4, 0.3, 0.15, 0.6, 0.3))
    data = st.prepare(N, np.ones(2), mdp, opts)
    got = hf.removed_cell_loglik(data, np.array([cell]), counts[None], draws=20_000,
                                 rng=np.random.default_rng(2))
    rest, W, Sf = st.conditional(data)
    marg = st.unvisited_marginals(data, rest, W, Sf)
    K = mdp.n_actions - 1
    i = int(np.flatnonzero((marg["m"] == 0) & (marg["s"] == cell))[0])
    Wc = marg["W"][i * K:(i + 1) * K]
    draws = 200_000
    hv = data["hstar"] + rng.standard_normal((draws, data["hstar"].size)) @ data["M_white"].T
    h = hv @ Wc.T + rng.standard_normal((draws, K)) @ marg["L"][i].T
    lg = h @ data["H"].T
    p = np.exp(lg - lg.max(1, keepdims=True))
    ref = float(counts @ np.log((p / p.sum(1, keepdims=True)).mean(0)))
    assert got.shape == (1,)
    assert got[0] == pytest.approx(ref, abs=0.002 * counts.sum())
    # and not the plug-in at the mean logits, which ignores the posterior's spread
    lg0 = (Wc @ data["hstar"]) @ data["H"].T
    plug = float(counts @ (lg0 - np.log(np.exp(lg0).sum())))
    assert abs(plug - ref) > 5 * abs(got[0] - ref)


def test_a_visited_cell_cannot_be_scored_as_left_out():
    mdp = grid_mdp()
    N = np.full((1, mdp.n_states, mdp.n_actions), 5.0)
    data = st.prepare(N, np.ones(1), mdp, fixed(scale_values=(1, .5, .8, .4, .3, .15, .6, .3)))
    with pytest.raises(ValueError, match="visited"):
        hf.removed_cell_loglik(data, np.array([3]), N[0, [3]], rng=np.random.default_rng(0))


def planned_counts(mdp: MDP, k: int, frames: int, seed: int) -> np.ndarray:
    """Counts (2 sections) from drivers whose logits are a k-frame look-ahead of a value
    field that varies strongly over the states: ``softmax(gamma^k T_a^k V)``."""
    rng = np.random.default_rng(seed)
    hk = held(mdp, k)
    N = []
    for _ in range(2):
        V = 6.0 * rng.standard_normal(mdp.n_states)
        Q = hk.gamma * np.einsum("sat,t->sa", hk.T, V)
        pi = softmax_policy(Q, 1.0)
        N.append(np.stack([rng.multinomial(frames, p) for p in pi]))
    return np.asarray(N, dtype=np.float64)


@pytest.mark.parametrize("k", [1, 4])
def test_the_choice_finds_the_step_the_drivers_looked_ahead_by(k):
    """Where the policy is a k-frame look-ahead through T (no smooth preference explains
    it: T's next states are random), leaving cells out prefers that k to the other."""
    mdp = grid_mdp(seed=3)
    N = planned_counts(mdp, k, 400, seed=4)
    out = hf.choose_hold_frames(N, np.ones(2), mdp, fixed(), candidates=(1, 4), designs=6,
                                share=0.2, seed=0)
    assert out.hold_frames == k, out.loglik


def test_the_choice_is_the_best_summed_score_and_is_seeded():
    mdp = grid_mdp(seed=3)
    N = planned_counts(mdp, 4, 200, seed=5)
    a = hf.choose_hold_frames(N, np.ones(2), mdp, fixed(), candidates=(4, 1, 2), designs=3,
                              seed=7)
    b = hf.choose_hold_frames(N, np.ones(2), mdp, fixed(), candidates=(1, 2, 4), designs=3,
                              seed=7)
    c = hf.choose_hold_frames(N, np.ones(2), mdp, fixed(), candidates=(1, 2, 4), designs=3,
                              seed=8)
    assert a.candidates == (1, 2, 4)
    assert a.hold_frames == max(a.candidates, key=lambda k: (a.loglik[k], -k))
    for k in a.candidates:  # the per-frame score is the designs' nats over their frames
        assert a.loglik[k] == pytest.approx(sum(a.per_design[k]) / sum(a.frames))
    assert (a.loglik, a.cells, a.hold_frames) == (b.loglik, b.cells, b.hold_frames)
    assert a.cells != c.cells
    visited = set(np.flatnonzero(N.reshape(-1, 3).sum(1) > 0).tolist())
    for cells in a.cells:  # 10% of the 24 visited cells, rounded: 2, all visited, distinct
        assert len(cells) == 2 == len(set(cells)) and set(cells) <= visited
    d = a.to_dict()
    assert d["hold_frames"] == a.hold_frames and set(d["loglik"]) == {"1", "2", "4"}


@pytest.mark.parametrize(("kw", "match"), [
    ({"candidates": ()}, "one or more"),
    ({"candidates": (0,)}, "hold_frames"),
    ({"candidates": (2.5,)}, "hold_frames"),
    ({"designs": 0}, "designs"),
    ({"share": 1.5}, "share"),
    ({"options": fixed(scales="sample", action_prior="exchangeable")}, "scales"),
])
def test_bad_arguments_are_refused_with_one_line(kw, match):
    mdp = grid_mdp()
    N = np.full((1, mdp.n_states, mdp.n_actions), 5.0)
    opts = kw.pop("options", fixed())
    with pytest.raises(InputError, match=match) as err:
        hf.choose_hold_frames(N, np.ones(1), mdp, opts, **kw)
    assert "\n" not in str(err.value)


def test_too_few_visited_cells_are_refused():
    mdp = grid_mdp()
    N = np.zeros((1, mdp.n_states, mdp.n_actions))
    N[0, 2] = 10.0
    with pytest.raises(InputError, match="at least 2"):
        hf.choose_hold_frames(N, np.ones(1), mdp, fixed())
