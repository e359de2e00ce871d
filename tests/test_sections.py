"""Tests of mergeirl.sections (thesis Ch. 3): atoms, Eq 3.1, split-merge, adjustment,
optimal segmentation, the road profile, sections.json and the ``mergeirl sections`` command."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mergeirl import cli
from mergeirl.errors import InputError
from mergeirl.io import save_npz, write_json, write_parquet
from mergeirl.runfolder import SECTIONS_JSON, load_bounds
from mergeirl.sections import (
    adjust,
    atom_counts,
    atoms_to_ft,
    change_view,
    check_tiling,
    cluster_spreads,
    find_bounds,
    fold_counts,
    fold_scores,
    hellinger,
    loglik,
    merge_indistinct,
    neighbour_test,
    one_se_k,
    random_folds,
    road_profile,
    section_distance,
    sections_run,
    segment,
    split_merge,
)
from mergeirl.simulate import simulate
from mergeirl.statespace import thesis
from mergeirl.tasks import check_bounds

N_ATOMS = 480  # 0-1200 ft in 2.5 ft atoms


# --------------------------------------------------------------------------------------------
# synthetic data drawn directly from known per-section policies (no simulator)
# --------------------------------------------------------------------------------------------

def synth(seed: int, bounds=(0.0, 440.0, 840.0, 1200.0), *, n_vehicles: int = 800,
          n_states: int = 40, n_actions: int = 7, single: bool = False,
          strength: float = 1.0, stay: float = 0.95) -> pd.DataFrame:
    """Car-A frames: vehicles drive 0-1200 ft at 25-50 ft/s in 0.1 s frames; the state is a
    sticky Markov chain (kept with probability ``stay``), the action is drawn from the policy
    of the section holding y.  Section policies are softmax(base + strength * noise)."""
    rng = np.random.default_rng(seed)
    M = len(bounds) - 1
    base = rng.normal(0.0, 1.0, (n_states, n_actions))
    base[:, n_actions // 2] += 1.5
    logits = base[None] + strength * rng.normal(0.0, 1.0, (M, n_states, n_actions))
    if single:
        logits[:] = logits[0]
    pol = np.exp(logits - logits.max(-1, keepdims=True))
    pol /= pol.sum(-1, keepdims=True)
    occupancy = rng.gamma(0.3, 1.0, n_states)
    occupancy /= occupancy.sum()
    v = rng.uniform(25.0, 50.0, n_vehicles)
    y0 = rng.uniform(-30.0, 80.0, n_vehicles)
    nf = np.ceil((1210.0 - y0) / (v * 0.1)).astype(np.int64)
    veh = np.repeat(np.arange(n_vehicles), nf)
    t = np.arange(veh.size) - np.repeat(np.cumsum(nf) - nf, nf)
    y = y0[veh] + v[veh] * 0.1 * t
    jump = (rng.random(veh.size) > stay) | (t == 0)
    draws = rng.choice(n_states, size=veh.size, p=occupancy)
    state = draws[np.maximum.accumulate(np.where(jump, np.arange(veh.size), 0))]
    sec = np.clip(np.searchsorted(np.asarray(bounds), y, side="right") - 1, 0, M - 1)
    cdf = np.cumsum(pol, -1)[sec, state]
    action = np.minimum((rng.random(veh.size)[:, None] > cdf).sum(1), n_actions - 1)
    accel = (action - n_actions // 2) * 1.5 + rng.normal(0, 0.1, veh.size)
    return pd.DataFrame({"vehicle": veh + 1, "trajectory": veh + 1, "frame": t + 1, "y": y,
                         "vel": v[veh], "gap": 50.0, "relvel": 0.0, "accel": accel,
                         "state": state, "action": action})


def peaked_counts(seed: int, bounds, *, n_states: int = 20, n_actions: int = 5,
                  per_state: int = 50) -> np.ndarray:
    """Atom counts of sections whose policies put 0.9 on different actions (Eq 3.1
    distance about 0.8 between neighbours), ``per_state`` draws per state and atom."""
    rng = np.random.default_rng(seed)
    b = [round(x / 2.5) for x in bounds]
    c = np.zeros((N_ATOMS, n_states, n_actions), np.int64)
    for m in range(len(b) - 1):
        p = np.full((n_states, n_actions), 0.1 / (n_actions - 1))
        p[np.arange(n_states), (np.arange(n_states) + m) % n_actions] = 0.9
        c[b[m]:b[m + 1]] = rng.multinomial(per_state, p, size=(b[m + 1] - b[m], n_states))
    return c


def counts_of(df: pd.DataFrame, n_states: int = 40, n_actions: int = 7) -> np.ndarray:
    return atom_counts(df["y"], df["state"], df["action"], n_states, n_actions)


def inner_bounds(bounds) -> list[float]:
    return [b[0] for b in bounds[1:]]


def assert_near(bounds, truth, tol=25.0):
    got = inner_bounds(bounds)
    assert len(got) == len(truth), f"{len(got) + 1} sections {bounds}, expected {len(truth) + 1}"
    assert np.all(np.abs(np.asarray(got) - np.asarray(truth)) <= tol), (got, truth)


def assert_tiles(bounds_ft, road=(0.0, 1200.0)):
    b = check_bounds(bounds_ft)  # contiguous, increasing, non-empty
    assert b[0, 0] == road[0] and b[-1, 1] == road[1]


# --------------------------------------------------------------------------------------------
# atoms and Eq 3.1
# --------------------------------------------------------------------------------------------

def test_atom_counts_match_a_loop_and_drop_frames_off_the_road():
    rng = np.random.default_rng(1)
    y = rng.uniform(-50, 1300, 5000)
    y[:4] = [0.0, 2.5, 1199.999, 1200.0]
    y[4] = np.nan
    s = rng.integers(0, 6, y.size)
    a = rng.integers(0, 3, y.size)
    c = atom_counts(y, s, a, 6, 3)
    expect = np.zeros((N_ATOMS, 6, 3), np.int64)
    for yi, si, ai in zip(y, s, a, strict=True):
        if 0 <= yi < 1200:
            expect[int(yi // 2.5), si, ai] += 1
    assert np.array_equal(c, expect)
    assert c[0, s[0], a[0]] >= 1 and c[1, s[1], a[1]] >= 1 and c[479, s[2], a[2]] >= 1
    assert c.sum() == np.sum((y >= 0) & (y < 1200))
    with pytest.raises(ValueError):
        atom_counts(y, s + 6, a, 6, 3)


def test_hellinger_is_eq_3_1():
    rng = np.random.default_rng(2)
    p = rng.dirichlet(np.ones(5), 10)
    q = rng.dirichlet(np.ones(5), 10)
    eq31 = np.sqrt(((np.sqrt(p) - np.sqrt(q)) ** 2).sum(-1)) / math.sqrt(2)
    assert np.allclose(hellinger(p, q), eq31)
    assert np.allclose(hellinger(p, p), 0.0, atol=1e-7)
    assert hellinger([1.0, 0.0], [0.0, 1.0]) == pytest.approx(1.0)


def test_unseen_states_are_treated_as_documented():
    a = np.array([[4, 0], [0, 3], [0, 0], [1, 1]])  # state 2 unseen in a
    b = np.array([[0, 2], [0, 5], [6, 0], [0, 0]])  # state 3 unseen in b
    h = hellinger(a / np.maximum(a.sum(1, keepdims=True), 1), b / np.maximum(b.sum(1, keepdims=True), 1))
    shared = [0, 1]
    assert section_distance(a, b, unseen="drop") == pytest.approx(h[shared].mean())
    assert section_distance(a, b, unseen="zero") == pytest.approx(h[shared].sum() / 4)
    w = np.minimum(a.sum(1), b.sum(1))[shared]
    assert section_distance(a, b, unseen="pairs") == pytest.approx((h[shared] * w).sum() / w.sum())
    assert math.isnan(section_distance([[1, 0], [0, 0]], [[0, 0], [0, 1]], unseen="drop"))


def test_spread_of_identical_atoms_is_zero_and_empty_atoms_do_not_count():
    c = np.zeros((N_ATOMS, 3, 2), np.int64)
    c[::2] = [[3, 1], [0, 2], [5, 5]]  # every other atom empty
    assert cluster_spreads(c, [(0, N_ATOMS), (1, 2), (5, 9)]) == pytest.approx([0, 0, 0], abs=1e-7)
    c[1] = [[0, 4], [2, 0], [0, 1]]
    assert cluster_spreads(c, [(0, 4)])[0] > 0.2


# --------------------------------------------------------------------------------------------
# split-merge and the adjustment rule
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bounds", [(0, 440, 840, 1200), (0, 300, 700, 1200)])
def test_split_merge_finds_well_separated_sections(bounds):
    c = peaked_counts(0, bounds)
    trace: list[dict] = []
    raw = split_merge(c, trace=trace)
    assert trace[-1]["stop"] == "converged"
    adj = adjust(raw, c)
    assert_near(atoms_to_ft(adj), bounds[1:-1])


def test_split_merge_keeps_a_single_policy_whole():
    c = peaked_counts(1, (0, 1200))
    assert split_merge(c) == [(0, N_ATOMS)]


def test_split_merge_splits_recursively_then_merges_back():
    c = peaked_counts(2, (0, 440, 840, 1200))
    trace: list[dict] = []
    split_merge(c, trace=trace)
    first = trace[0]
    # the 1200 ft road is split well below its three sections before merging
    assert first["n_after_split"] > 3
    assert len(first["cuts_after_merge"]) + 1 < first["n_after_split"]


def test_adjust_turns_table_3_1_into_table_3_2():
    raw_ft = [0, 67.5, 437.5, 440, 830, 840, 1182.5, 1190, 1200]
    raw = [(round(a / 2.5), round(b / 2.5)) for a, b in itertools.pairwise(raw_ft)]
    c = np.zeros((N_ATOMS, 2, 2), np.int64)
    c[:, 0, 0] = 100
    c[:27] = 0  # 0-67.5 ft is very sparse, as in the thesis
    c[5, 0, 0] = 10
    adj = adjust(raw, c, min_length_ft=50, min_support=1000, into="previous")
    assert atoms_to_ft(adj) == [[0, 440], [440, 840], [840, 1200]]


def test_adjust_rule_holds_and_only_removes_cuts():
    rng = np.random.default_rng(3)
    c = rng.poisson(0.3, (N_ATOMS, 4, 3))
    cuts = np.sort(rng.choice(np.arange(1, N_ATOMS), 30, replace=False))
    raw = list(itertools.pairwise([0, *cuts.tolist(), N_ATOMS]))
    adj = adjust(raw, c, min_length_ft=50, min_support=300)
    check_tiling(adj, N_ATOMS)
    assert {lo for lo, _ in adj} <= {lo for lo, _ in raw}
    if len(adj) > 1:
        for lo, hi in adj:
            assert (hi - lo) * 2.5 >= 50 and c[lo:hi].sum() >= 300



def _cut(df, lo_ft, mid_ft, hi_ft, **kw):
    ss = (40, 7)
    return neighbour_test(df["y"], df["state"], df["action"], df["vehicle"], *ss,
                          round(lo_ft / 2.5), round(mid_ft / 2.5), round(hi_ft / 2.5), **kw)


def test_neighbour_test_tells_policies_apart_and_not_one_policy():
    df = synth(21, (0.0, 440.0, 840.0, 1200.0), n_vehicles=400)
    d_true, p_true = _cut(df, 200.0, 440.0, 700.0, n_draws=99)
    d_false, p_false = _cut(df, 460.0, 640.0, 820.0, n_draws=99)  # inside one section
    assert p_true == 0.01 and d_true > d_false  # no null draw reaches the true bound's distance
    assert p_false > 0.05
    # seeded by (seed, lo, mid, hi): the same call gives the same p, another seed other draws
    assert _cut(df, 460.0, 640.0, 820.0, n_draws=99) == (d_false, p_false)
    assert _cut(df, 460.0, 640.0, 820.0, n_draws=99, seed=3)[0] == d_false
    # vehicles are the units: copying every frame of every vehicle ten times (ten frames per
    # draw, as a driver holding an action) leaves the vehicle null's p-value about the same,
    # while the distance is the same by construction
    many = df.loc[df.index.repeat(10)]
    d_many, p_many = _cut(many, 460.0, 640.0, 820.0, n_draws=99)
    assert d_many == pytest.approx(d_false) and p_many > 0.05


def test_merge_indistinct_removes_a_cut_inside_one_policy_and_keeps_true_bounds():
    df = synth(22, (0.0, 300.0, 700.0, 1200.0), n_vehicles=400)
    args = (df["y"], df["state"], df["action"], df["vehicle"], 40, 7)
    cuts = [(0, 120), (120, 200), (200, 280), (280, 400), (400, 480)]  # 500 and 1000 ft: false
    out, p = merge_indistinct(cuts, *args, n_draws=99)
    assert out == [(0, 120), (120, 280), (280, 480)]
    assert len(p) == 2 and all(v <= 0.05 for v in p)
    assert merge_indistinct(cuts, *args, level=0.0) == (cuts, [pytest.approx(float("nan"), nan_ok=True)] * 4)
    # merges go largest p-value first whatever the level, so a higher level stops earlier in
    # the same sequence: it keeps every cut a lower level keeps, and only removes cuts
    out_high, _ = merge_indistinct(cuts, *args, level=0.5, n_draws=99)
    assert {lo for lo, _ in out} <= {lo for lo, _ in out_high} <= {lo for lo, _ in cuts}
    check_tiling(out_high, N_ATOMS)
    with pytest.raises(InputError, match="level"):
        merge_indistinct(cuts, *args, level=1.0)
    with pytest.raises(InputError, match="n_draws"):
        merge_indistinct(cuts, *args, n_draws=0)

# --------------------------------------------------------------------------------------------
# optimal segmentation
# --------------------------------------------------------------------------------------------

def heldout_np(folds: np.ndarray, clusters, alpha: float) -> float:
    total = folds.sum(0)
    A = folds.shape[-1]
    out = 0.0
    for lo, hi in clusters:
        for f in range(folds.shape[0]):
            m = folds[f, lo:hi].sum(0).astype(float)
            t = total[lo:hi].sum(0) - m
            p = (t + alpha) / (t.sum(-1, keepdims=True) + A * alpha)
            out += float((m * np.log(p)).sum())
    return out


def bic_np(counts: np.ndarray, clusters) -> float:
    A = counts.shape[-1]
    pen = 0.5 * (A - 1) * math.log(counts.sum())
    seen = sum(int((counts[lo:hi].sum((0, 2)) > 0).sum()) for lo, hi in clusters)
    return loglik(counts, clusters) - pen * seen


@pytest.mark.parametrize("criterion", ["heldout", "bic"])
def test_segment_is_the_exhaustive_optimum_on_a_short_road(criterion):
    rng = np.random.default_rng(4)
    n = 10  # 0-25 ft in 2.5 ft atoms
    counts = rng.poisson(1.5, (n, 3, 3))
    counts[6:, :, 0] += 4
    folds = random_folds(counts, 3, seed=1)
    seg = segment(counts, max_sections=4, criterion=criterion, folds=folds, alpha=0.5,
                  road=(0.0, 25.0))
    for k in range(1, 5):
        best = -np.inf
        for cut in itertools.combinations(range(1, n), k - 1):
            cl = list(itertools.pairwise([0, *cut, n]))
            v = heldout_np(folds, cl, 0.5) if criterion == "heldout" else bic_np(counts, cl)
            best = max(best, v)
        assert seg.scores[k] == pytest.approx(best, rel=1e-9, abs=1e-7)
        cl = seg.cuts_by_k[k]
        v = heldout_np(folds, cl, 0.5) if criterion == "heldout" else bic_np(counts, cl)
        assert v == pytest.approx(seg.scores[k], rel=1e-9, abs=1e-7)
        assert seg.loglik[k] == pytest.approx(loglik(counts, cl))
        if criterion == "heldout":  # the folds' scores add up to the DP's score
            assert sum(seg.fold_scores[k]) == pytest.approx(seg.scores[k], rel=1e-9)
            assert np.allclose(fold_scores(folds, cl, alpha=0.5), seg.fold_scores[k])
    assert seg.best_k == max(seg.scores, key=lambda k: seg.scores[k])
    best = segment(counts, max_sections=4, criterion=criterion, folds=folds, alpha=0.5,
                   road=(0.0, 25.0), rule="best")
    assert best.k == seg.best_k and best.scores == seg.scores
    if criterion == "bic":  # no folds, no standard errors: the best K
        assert seg.k == seg.best_k and seg.rule == "best" and seg.se == {}


@pytest.mark.parametrize("bounds", [(0.0, 440.0, 840.0, 1200.0), (0.0, 300.0, 700.0, 1200.0)])
@pytest.mark.parametrize("criterion", ["heldout", "bic"])
def test_segment_recovers_synthetic_sections(bounds, criterion):
    df = synth(5, bounds)
    c = counts_of(df)
    folds = fold_counts(df["y"], df["state"], df["action"], df["vehicle"], 40, 7, seed=0)
    seg = segment(c, criterion=criterion, folds=folds)
    assert seg.k == 3
    assert_near(seg.bounds, bounds[1:-1])
    assert set(seg.bounds_by_k) == set(range(1, 9))
    for k, b in seg.bounds_by_k.items():
        assert len(b) == k
        assert_tiles(b)


@pytest.mark.parametrize("criterion", ["heldout", "bic"])
def test_segment_keeps_a_single_policy_whole(criterion):
    df = synth(6, single=True)
    c = counts_of(df)
    folds = fold_counts(df["y"], df["state"], df["action"], df["vehicle"], 40, 7, seed=0)
    seg = segment(c, criterion=criterion, folds=folds)
    assert seg.k == 1 and seg.bounds == [[0.0, 1200.0]]
    assert seg.scores[1] > seg.scores[2]


def test_fold_counts_are_whole_vehicles_and_sum_to_the_counts():
    df = synth(7, n_vehicles=60)
    df["state"] = df["vehicle"] - 1  # one state per vehicle: a state's fold is its vehicle's
    folds = fold_counts(df["y"], df["state"], df["action"], df["vehicle"], 60, 7, n_folds=4)
    assert np.array_equal(folds.sum(0), counts_of(df, 60))
    per_state = folds.sum((1, 3))  # (fold, state)
    assert np.all((per_state > 0).sum(0) == 1)
    sizes = (per_state > 0).sum(1)
    assert sizes.max() - sizes.min() <= 1  # 15 vehicles per fold
    with pytest.raises(Exception, match="n_folds"):
        fold_counts(df["y"], df["state"], df["action"], df["vehicle"], 60, 7, n_folds=1)


# --------------------------------------------------------------------------------------------
# property: the sections always tile 0-1200 ft
# --------------------------------------------------------------------------------------------

@st.composite
def count_tables(draw):
    S = draw(st.integers(1, 6))
    A = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["poisson", "empty", "one_atom", "blocks", "sparse"]))
    rate = draw(st.floats(0.0, 4.0))
    rng = np.random.default_rng(seed)
    if kind == "empty":
        c = np.zeros((N_ATOMS, S, A), np.int64)
    elif kind == "one_atom":
        c = np.zeros((N_ATOMS, S, A), np.int64)
        c[rng.integers(N_ATOMS)] = rng.poisson(rate + 0.5, (S, A))
    elif kind == "blocks":
        cuts = np.sort(rng.choice(np.arange(1, N_ATOMS), rng.integers(0, 6), replace=False))
        edges = [0, *cuts.tolist(), N_ATOMS]
        c = np.zeros((N_ATOMS, S, A), np.int64)
        for lo, hi in itertools.pairwise(edges):
            c[lo:hi] = rng.poisson(rng.dirichlet(np.ones(A), S) * (rate + 0.1) * A, (hi - lo, S, A))
    elif kind == "sparse":
        c = (rng.random((N_ATOMS, S, A)) < 0.01).astype(np.int64)
    else:
        c = rng.poisson(rate, (N_ATOMS, S, A))
    return c


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(c=count_tables(), eps=st.floats(0.01, 0.6), delta=st.floats(0.01, 0.8),
       min_len=st.floats(0, 400), min_sup=st.integers(0, 3000),
       unseen=st.sampled_from(["drop", "zero", "pairs"]),
       criterion=st.sampled_from(["heldout", "bic"]), min_atoms=st.integers(1, 200))
def test_sections_always_tile_the_road(c, eps, delta, min_len, min_sup, unseen, criterion,
                                       min_atoms):
    raw = split_merge(c, epsilon=eps, delta=delta, unseen=unseen, max_rounds=10)
    check_tiling(raw, N_ATOMS)
    assert_tiles(atoms_to_ft(raw))
    adj = adjust(raw, c, min_length_ft=min_len, min_support=min_sup, unseen=unseen)
    check_tiling(adj, N_ATOMS)
    assert_tiles(atoms_to_ft(adj))
    seg = segment(c, max_sections=4, criterion=criterion, n_folds=3, seed=1, min_atoms=min_atoms)
    assert_tiles(seg.bounds)
    assert set(seg.bounds_by_k) == set(range(1, min(4, N_ATOMS // min_atoms) + 1))
    for cuts in seg.cuts_by_k.values():
        check_tiling(cuts, N_ATOMS)
        assert all(hi - lo >= min_atoms for lo, hi in cuts)
    for b in seg.bounds_by_k.values():
        assert_tiles(b)


# --------------------------------------------------------------------------------------------
# road profile
# --------------------------------------------------------------------------------------------

def test_road_profile_is_the_mean_per_bin():
    df = synth(8, n_vehicles=50)
    prof = road_profile(df["y"], df["vel"], df["accel"], bin_ft=10.0)
    assert len(prof) == 120 and prof["y"].iloc[0] == 5.0 and prof["y"].iloc[-1] == 1195.0
    inside = df[(df["y"] >= 0) & (df["y"] < 1200)]
    g = inside.groupby((inside["y"] // 10).astype(int))
    assert np.allclose(prof["vel"].to_numpy()[g.size().index], g["vel"].mean())
    assert np.allclose(prof["accel"].to_numpy()[g.size().index], g["accel"].mean())
    assert prof["frames"].sum() == len(inside)
    empty = road_profile([5.0], [30.0], [1.0], bin_ft=100.0, road=(0.0, 250.0))
    assert empty["frames"].tolist() == [1, 0, 0] and np.isnan(empty["vel"].iloc[1])
    assert empty["y"].tolist() == [50.0, 150.0, 225.0]


# --------------------------------------------------------------------------------------------
# the run-folder stage and the command
# --------------------------------------------------------------------------------------------

def make_run(tmp_path, df: pd.DataFrame):
    ss = thesis()
    run = tmp_path / "run"
    run.mkdir()
    write_parquet(run / "trajectories.parquet", df)
    T = np.full((ss.n_states, ss.n_actions, ss.n_states), 1.0 / ss.n_states)
    save_npz(run / "mdp.npz", T=T)
    write_json(run / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99, "dt": 0.1})
    return run


@pytest.mark.parametrize("method", ["splitmerge", "segment"])
def test_sections_run_writes_sections_json(tmp_path, method):
    df = synth(9, (0.0, 300.0, 700.0, 1200.0), n_vehicles=400)
    run = make_run(tmp_path, df)
    res = sections_run(run, method=method)
    data = json.loads((run / SECTIONS_JSON).read_text())
    for key in ("method", "bounds", "raw_bounds", "support", "scores", "road_profile", "config"):
        assert key in data
    assert data["method"] == method
    assert_tiles(data["bounds"])
    assert_tiles(data["raw_bounds"])
    assert sum(data["support"]) == int(((df["y"] >= 0) & (df["y"] < 1200)).sum())
    assert len(data["support"]) == len(data["bounds"])
    assert np.array_equal(load_bounds(run), np.asarray(data["bounds"]))
    assert set(data["road_profile"]) == {"y", "vel", "accel", "frames"}
    assert len(data["road_profile"]["y"]) == 120
    if method == "segment":
        assert_near(data["bounds"], [300.0, 700.0])
        assert list(data["scores"]) == [str(k) for k in range(1, 9)]
        assert data["bounds_by_k"]["3"] == data["bounds"]
        assert data["config"]["k"] == 3
    else:
        assert "rule" in data["config"]["adjust"] and data["scores"]["rounds"]
        assert len(data["scores"]["spread"]) == len(data["bounds"])
        test = data["config"]["adjust"]["test"]
        assert (test["level"], test["n_draws"], test["seed"], test["null"]) == (0.01, 200, 0, "scan")
        assert len(data["scores"]["p_next"]) == len(data["bounds"]) - 1
        assert all(p <= 0.05 for p in data["scores"]["p_next"])
        before = {b[0] for b in data["scores"]["bounds_before_test"]}
        assert {b[0] for b in data["bounds"]} <= before
    assert res["bounds"] == data["bounds"]


@pytest.mark.parametrize("method,options", [
    ("splitmerge", {"epsilon": 0.25, "delta": 0.3, "min_length_ft": 80.0, "n_draws": 49}),
    ("segment", {"max_sections": 5, "alpha": 1.0, "segment_min_length_ft": 50.0, "seed": 4}),
])
def test_find_bounds_repeats_a_recorded_run(tmp_path, method, options):
    """The config a sections.json records reproduces its bounds; on other data it is re-applied."""
    df = synth(11, (0.0, 300.0, 700.0, 1200.0), n_vehicles=300)
    run = make_run(tmp_path, df)
    res = sections_run(run, method=method, **options)
    ss = thesis()
    again = find_bounds(df, ss.n_states, ss.n_actions, res["config"])
    assert np.array_equal(again, np.asarray(res["bounds"]))
    # on part of the data the same settings run afresh (not the recorded bounds copied)
    part = df[df["vehicle"] < 120]
    sub = find_bounds(part, ss.n_states, ss.n_actions, res["config"])
    assert_tiles(sub.tolist())
    counts = atom_counts(part["y"].to_numpy(), part["state"].to_numpy(), part["action"].to_numpy(),
                         ss.n_states, ss.n_actions)
    if method == "segment":
        seg = segment(counts, max_sections=5, alpha=1.0, min_atoms=20, seed=4,
                      folds=fold_counts(part["y"].to_numpy(), part["state"].to_numpy(),
                                        part["action"].to_numpy(), part["vehicle"].to_numpy(),
                                        ss.n_states, ss.n_actions, seed=4))
        assert np.array_equal(sub, np.asarray(seg.bounds))
    else:
        raw = split_merge(counts, epsilon=0.25, delta=0.3)
        short = adjust(raw, counts, min_length_ft=80.0)
        tested, _ = merge_indistinct(short, part["y"], part["state"], part["action"],
                                     part["vehicle"], ss.n_states, ss.n_actions, seed=0,
                                     n_draws=49, min_length_ft=80.0)
        assert np.array_equal(sub, np.asarray(atoms_to_ft(tested)))
    with pytest.raises(InputError, match="unknown method"):
        find_bounds(df, ss.n_states, ss.n_actions, {"method": "kmeans"})


def test_command_prints_the_table_and_the_path(tmp_path, capsys):
    run = make_run(tmp_path, synth(10, n_vehicles=300))
    assert cli.main(["sections", str(run), "--draws", "49", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Table 3.1" in out and "Table 3.2" in out and out.strip().endswith(SECTIONS_JSON)
    assert cli.main(["sections", str(run), "--method", "segment", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "optimal segmentation" in out and "*" in out


@pytest.mark.parametrize("argv", [
    ["sections", "{missing}"],
    ["sections", "{run}", "--epsilon", "0"],
    ["sections", "{run}", "--delta", "-1"],
    ["sections", "{run}", "--max-sections", "0"],
    ["sections", "{run}", "--method", "kmeans"],
    ["sections", "{run}", "--folds", "1"],
    ["sections", "{run}", "--segment-min-length", "-5"],
    ["sections", "{empty}"],
])
def test_command_errors_are_one_line_exit_2(tmp_path, capsys, argv):
    run = make_run(tmp_path, synth(11, n_vehicles=20))
    (tmp_path / "empty").mkdir()
    subs = {"missing": str(tmp_path / "nope"), "run": str(run), "empty": str(tmp_path / "empty")}
    argv = [a.format(**subs) for a in argv]
    with pytest.raises(SystemExit) as exc:  # argparse errors exit by SystemExit(2)
        raise SystemExit(cli.main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error" in err


# --------------------------------------------------------------------------------------------
# Must-show on the simulator's data (thesis size: 1500 vehicles, about 0.2-1 M pairs)
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def simulated():
    cache = {}

    def frames(sections=(0.0, 440.0, 840.0, 1200.0), single_policy=False, seed=0):
        key = ("frames", tuple(sections), single_policy, seed)
        if key not in cache:
            cache[key] = simulate(seed=seed, n_vehicles=1500, sections=sections,
                                  single_policy=single_policy).car_a
        return cache[key]

    def get(sections=(0.0, 440.0, 840.0, 1200.0), single_policy=False, seed=0):
        key = (tuple(sections), single_policy, seed)
        if key not in cache:
            cache[key] = _sim_counts(frames(sections, single_policy, seed), seed)
        return cache[key]

    get.frames = frames
    return get


def _sim_counts(df, seed):
    ss = thesis()
    c = atom_counts(df["y"], df["state"], df["action"], ss.n_states, ss.n_actions)
    folds = fold_counts(df["y"], df["state"], df["action"], df["vehicle"], ss.n_states,
                        ss.n_actions, seed=seed)
    return c, folds


SIM_BOUNDS = [(0.0, 440.0, 840.0, 1200.0), (0.0, 300.0, 700.0, 1200.0)]
SIM_SEEDS = range(4)


@pytest.mark.slow
@pytest.mark.parametrize("bounds", SIM_BOUNDS)
def test_segment_on_simulated_data(simulated, bounds):
    for seed in SIM_SEEDS:
        c, folds = simulated(bounds, seed=seed)
        for criterion in ("heldout", "bic"):
            seg = segment(c, criterion=criterion, folds=folds, min_atoms=20)
            assert seg.k == 3, (seed, criterion, seg.scores)
            assert_near(seg.bounds, bounds[1:-1])


@pytest.mark.slow
def test_both_methods_keep_simulated_single_policy_whole(simulated):
    for seed in SIM_SEEDS:
        c, folds = simulated(single_policy=True, seed=seed)
        assert segment(c, folds=folds).k == 1
        assert segment(c, criterion="bic").k == 1
        assert len(adjust(split_merge(c), c)) == 1


@pytest.mark.slow
@pytest.mark.parametrize("bounds", SIM_BOUNDS)
def test_split_merge_on_simulated_data(simulated, bounds):
    """The thesis's rule with the stated adjustment (minimum length and support, then merging
    neighbours the vehicle test cannot tell apart) gives three sections with both inner
    bounds within 25 ft.  Without the test it does so in about 4 seeds of 10: the merge task's
    noise spread (0.32-0.33) sits just above delta, so split-merge leaves extra cuts inside
    it (benchmarks/bench_sections.py, 10 seeds per bound set: 19 of 20 with the test)."""
    ss = thesis()
    for seed in SIM_SEEDS:
        c, _ = simulated(bounds, seed=seed)
        df = simulated.frames(bounds, seed=seed)
        short = adjust(split_merge(c), c)
        tested, p = merge_indistinct(short, df["y"], df["state"], df["action"], df["vehicle"],
                                     ss.n_states, ss.n_actions, seed=seed)
        assert_near(atoms_to_ft(tested), bounds[1:-1])
        assert all(v <= 0.05 for v in p)


# --------------------------------------------------------------------------------------------
# sections that the data support (issue 16): the one-standard-error rule, the minimum
# length, the honest neighbour test, the change view, the road window
# --------------------------------------------------------------------------------------------

def test_one_se_rule_takes_the_smallest_k_within_one_standard_error():
    # K = 2 beats K = 1 by 3 in total, but the folds disagree (differences -2, +6, -1):
    # SE = sqrt(3) * sd(differences) = 7.55 > 3, so K = 1 is taken; K = 3 beats K = 1 by 30
    # with every fold agreeing, so when it is the best it is taken
    folds = {1: [-100.0, -110.0, -90.0], 2: [-102.0, -104.0, -91.0]}
    k, best, se = one_se_k({1: -300.0, 2: -297.0}, folds)
    diff = np.array([-100 + 102, -110 + 104, -90 + 91])
    assert best == 2 and k == 1
    assert se[1] == pytest.approx(math.sqrt(3) * diff.std(ddof=1)) and se[2] == 0.0
    folds[3] = [-90.0, -100.0, -80.0]
    k, best, se = one_se_k({1: -300.0, 2: -297.0, 3: -270.0}, folds)
    assert (k, best) == (3, 3) and se[1] == 0.0  # the same gain in every fold: no noise
    # a tie goes to the smaller K
    assert one_se_k({1: -5.0, 2: -5.0}, {1: [-2.0, -3.0], 2: [-3.0, -2.0]})[:2] == (1, 1)


def test_segment_takes_no_k_whose_gain_is_within_noise():
    df = synth(31, (0.0, 440.0, 840.0, 1200.0), n_vehicles=300)
    c = counts_of(df)
    folds = fold_counts(df["y"], df["state"], df["action"], df["vehicle"], 40, 7, seed=0)
    seg = segment(c, folds=folds, min_atoms=20)
    best = segment(c, folds=folds, min_atoms=20, rule="best")
    assert seg.rule == "1se" and seg.best_k == best.k and seg.k <= best.k
    assert seg.scores[seg.k] >= seg.scores[seg.best_k] - seg.se[seg.k]
    assert all(seg.scores[k] < seg.scores[seg.best_k] - seg.se[k] for k in range(1, seg.k))
    assert seg.k == 3
    assert_near(seg.bounds, [440.0, 840.0])
    with pytest.raises(InputError, match="rule"):
        segment(c, folds=folds, rule="aic")


def test_segment_sections_are_at_least_the_minimum_length_by_default(tmp_path):
    # sparse data at the road's ends invite slivers; the stage's default minimum is 50 ft
    df = synth(32, (0.0, 440.0, 840.0, 1200.0), n_vehicles=300)
    run = make_run(tmp_path, df)
    res = sections_run(run, method="segment")
    cfg = res["config"]
    assert cfg["min_length_ft"] == 50.0 and cfg["k_rule"] == "1se"
    assert all(hi - lo >= 50.0 - 1e-9 for b in res["bounds_by_k"].values() for lo, hi in b)
    assert set(res["se_by_k"]) == set(res["scores"]) and res["se_by_k"][str(res["best_k"])] == 0.0
    assert all(len(v) == 5 for v in res["fold_scores_by_k"].values())
    for k, v in res["fold_scores_by_k"].items():
        assert sum(v) == pytest.approx(res["scores"][k], rel=1e-9)
    # the recorded settings repeat it; a file from before the rule took the best K, no minimum
    ss = thesis()
    assert np.array_equal(find_bounds(df, ss.n_states, ss.n_actions, cfg), res["bounds"])
    old = {k: v for k, v in cfg.items() if k not in ("k_rule", "min_length_ft")}
    from mergeirl.sections import recorded_options
    opts = recorded_options(old)
    assert (opts.k_rule, opts.segment_min_length_ft) == ("best", 0.0)
    unconstrained = sections_run(run, method="segment", segment_min_length_ft=0.0)
    assert unconstrained["config"]["min_length_ft"] == 0.0


def _chosen_cut_p(seed: int, null: str) -> float:
    """The neighbour test's p-value at the cut where single-policy data differ most."""
    df = synth(200 + seed, n_vehicles=150, single=True, n_states=20)
    y, s, a, v = (df[c].to_numpy() for c in ("y", "state", "action", "vehicle"))
    c = atom_counts(y, s, a, 20, 7)
    cum = np.concatenate([np.zeros((1, 20, 7)), np.cumsum(c, 0)])
    cand = list(range(20, N_ATOMS - 19, 4))
    d = [section_distance(cum[k], cum[N_ATOMS] - cum[k]) for k in cand]
    mid = cand[int(np.nanargmax(d))]
    return neighbour_test(y, s, a, v, 20, 7, 0, mid, N_ATOMS, n_draws=49, seed=seed, null=null)[1]


def test_scan_null_is_calibrated_for_a_chosen_cut_on_single_policy_data():
    """Choosing the cut where the data differ most makes the fixed-cut null's p-values too
    small; the scan null re-chooses the cut on every draw, and its p-values are about
    uniform (20 data sets, 49 draws each)."""
    scan = np.array([_chosen_cut_p(seed, "scan") for seed in range(20)])
    fixed = np.array([_chosen_cut_p(seed, "fixed") for seed in range(20)])
    assert np.sum(scan <= 0.05) <= 3 and np.sum(scan <= 0.5) <= 14
    assert 0.3 <= scan.mean() <= 0.7
    assert np.sum(fixed <= 0.05) > np.sum(scan <= 0.05) and fixed.mean() < scan.mean()


@pytest.mark.parametrize("unseen", ["drop", "zero", "pairs"])
def test_compiled_cut_distances_are_eq_3_1_averaged_over_states(unseen):
    from mergeirl.sections import _RULE_CODE, _cut_distances

    rng = np.random.default_rng(7)
    part = rng.poisson(0.3, (12, 20 * 7)).astype(np.int64)
    left = np.cumsum(part[:-1], 0)
    right = part.sum(0)[None] - left
    expect = [section_distance(lft.reshape(20, 7), rgt.reshape(20, 7), unseen=unseen)
              for lft, rgt in zip(left, right, strict=True)]
    assert np.allclose(_cut_distances(part, 7, _RULE_CODE[unseen]), expect, equal_nan=True)


def test_scan_null_keeps_a_true_bound_and_is_seeded():
    df = synth(21, (0.0, 440.0, 840.0, 1200.0), n_vehicles=400)
    d, p = _cut(df, 200.0, 440.0, 700.0, n_draws=49, null="scan")
    assert p == 0.02  # no null draw reaches the true bound's distance, wherever it cuts
    assert _cut(df, 200.0, 440.0, 700.0, n_draws=49, null="scan") == (d, p)
    assert d == _cut(df, 200.0, 440.0, 700.0, n_draws=49, null="fixed")[0]
    # a pair too short for any other cut: only the chosen one is scanned
    assert _cut(df, 400.0, 440.0, 480.0, n_draws=19, null="scan")[1] <= 0.1
    with pytest.raises(InputError, match="null"):
        _cut(df, 200.0, 440.0, 700.0, null="bootstrap")


def test_change_view_peaks_at_the_true_bounds_and_stays_in_its_band_elsewhere():
    df = synth(33, (0.0, 440.0, 840.0, 1200.0), n_vehicles=300)
    args = (df["y"], df["state"], df["action"], df["vehicle"], 40, 7)
    view = change_view(*args, n_boot=100, seed=1)
    assert set(view) == {"y", "lo", "hi", "distance", "band", "pairs"}
    assert all(view[k].shape == (24,) for k in view)
    assert view["y"][0] == 25.0 and view["y"][-1] == 1175.0
    assert view["pairs"].sum() == int(((df["y"] >= 0) & (df["y"] < 1200)).sum())
    above = view["distance"] > view["band"]
    # the bins whose window (the bin and its neighbours) holds a true bound, and the others
    near = np.zeros(24, bool)
    for bound in (440.0, 840.0):
        near |= (view["lo"] - 50.0 <= bound) & (bound < view["hi"] + 50.0)
        assert above[(view["lo"] <= bound) & (bound < view["hi"])].all()  # the bound's own bin
    assert above[~near].sum() <= 2  # about 5% of 18 bins without a change
    assert np.all(view["band"] > 0)
    again = change_view(*args, n_boot=100, seed=1)
    assert np.array_equal(again["band"], view["band"])
    # single policy: (almost) every bin within its band; another window and bin width
    single = synth(34, single=True, n_vehicles=300)
    one = change_view(single["y"], single["state"], single["action"], single["vehicle"], 40, 7,
                      n_boot=100, bin_ft=100.0, road=(100.0, 1100.0))
    assert one["y"].tolist() == [150.0 + 100 * k for k in range(10)]
    assert (one["distance"] > one["band"]).sum() <= 1
    with pytest.raises(InputError, match="n_boot"):
        change_view(*args, n_boot=0)
    with pytest.raises(InputError, match="bin_ft"):
        change_view(*args, bin_ft=-1.0)


def test_sections_json_holds_the_change_view(tmp_path):
    run = make_run(tmp_path, synth(35, (0.0, 300.0, 700.0, 1200.0), n_vehicles=200))
    res = sections_run(run, method="segment", change_draws=30)
    view = json.loads((run / SECTIONS_JSON).read_text())["change_view"]
    assert view == res["change_view"] and len(view["y"]) == 24 and view["n_boot"] == 30
    assert len(view["distance"]) == len(view["band"]) == len(view["pairs"]) == 24
    assert res["config"]["change_view"]["bin_ft"] == 50.0
    assert sections_run(run, method="segment", change_draws=0)["change_view"] is None


def _far_run_file(tmp_path):
    """A native NGSIM file whose lane-6 frames lie at 1300-2400 ft (the simulator's road
    moved 1300 ft downstream)."""
    from mergeirl.simulate import write_ngsim

    frames = simulate(seed=3, n_vehicles=150).frames.copy()
    frames["local_y"] = frames["local_y"] + 1300.0
    frames = frames[frames["local_y"] < 2400.0]
    return write_ngsim(tmp_path / "far.txt", frames)


def test_road_window_runs_end_to_end_through_sections(tmp_path, capsys):
    from mergeirl.runfolder import load_road

    path = _far_run_file(tmp_path)
    run = tmp_path / "run"
    # the thesis's window holds none of these frames: one line, exit 2, nothing written
    assert cli.main(["extract", str(path), "--run", str(run), "--samples", "5",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "road" in err and "0,1200" in err
    assert not (run / "trajectories.parquet").exists()
    assert cli.main(["extract", str(path), "--run", str(run), "--samples", "5", "--road",
                     "1200,2400", "--no-progress"]) == 0
    assert load_road(run) == (1200.0, 2400.0)
    assert json.loads((run / "extract.json").read_text())["config"]["road"] == [1200.0, 2400.0]
    assert load_bounds(run).tolist() == [[1200.0, 2400.0]]  # no sections.json yet
    for method in ("segment", "splitmerge"):
        assert cli.main(["sections", str(run), "--method", method, "--draws", "19", "--quiet"]) == 0
        data = json.loads((run / SECTIONS_JSON).read_text())
        assert_tiles(data["bounds"], road=(1200.0, 2400.0))
        assert data["config"]["road"] == [1200.0, 2400.0]
        assert data["road_profile"]["y"][0] == 1205.0 and data["change_view"]["y"][0] == 1225.0
        assert sum(data["support"]) > 0
    capsys.readouterr()
    # the pooled model and the fallback take the window too
    from mergeirl.tasks import task_counts, whole_road

    traj = pd.read_parquet(run / "trajectories.parquet")
    N, _ = task_counts(traj, whole_road(load_road(run)), 154, 7)
    assert N.sum() == int(((traj["y"] >= 1200) & (traj["y"] < 2400)).sum()) > 0


@pytest.mark.parametrize("value", ["1200", "2400,1200", "a,b", "0,nan", "1,2,3"])
def test_bad_road_window_is_one_line_exit_2(tmp_path, capsys, value):
    path = tmp_path / "x.txt"
    path.write_text("")
    assert cli.main(["extract", str(path), "--run", str(tmp_path / "r"), f"--road={value}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--road" in err
    toml = tmp_path / "c.toml"
    toml.write_text(f'[extract]\nroad = "{value}"\n')
    from mergeirl.config import load_config

    with pytest.raises(InputError, match="extract.road"):
        load_config(toml)


def test_road_window_config_key_and_predict_follows_the_sections():
    from mergeirl.config import load_config, stage_options
    from mergeirl.predict import Predictor

    cfg = load_config(None, {"extract.road": "1200,2400"})
    assert stage_options(cfg, "extract")["road"] == "1200,2400"
    assert load_config()["extract"]["road"] == "0,1200"  # the thesis's window by default
    ss = thesis()
    pol = np.full((2, ss.n_states, ss.n_actions), 1.0 / ss.n_actions)
    pred = Predictor(pol, np.array([[1200.0, 1800.0], [1800.0, 2400.0]]), ss)
    assert pred.predict(1200.0, 50.0, 0.0).section == 0
    assert pred.predict(2399.9, 50.0, 0.0).section == 1
    with pytest.raises(InputError, match="outside the road's sections \\(1200-2400 ft\\)"):
        pred.predict(100.0, 50.0, 0.0)


def _blend_gain(sim, half: float) -> float:
    """Log-likelihood of car A's actions within ``half`` ft of the inner bounds under the
    blended policies minus under the section holding y (the simulator's truth)."""
    pol = np.asarray(sim.truth["policies"])
    edges = np.asarray(sim.truth["bounds"])[1:, 0]
    df = sim.car_a
    y, s, a = df["y"].to_numpy(), df["state"].to_numpy(), df["action"].to_numpy()
    m = np.searchsorted(edges, y, side="right")
    gain = 0.0
    for k, e in enumerate(edges):
        zone = np.abs(y - e) < half
        t = (half - np.abs(y[zone] - e)) / (2 * half)  # the neighbour's weight
        other = np.where(m[zone] == k, k + 1, k)  # below the bound: section k, the next blends in
        p_own = pol[m[zone], s[zone], a[zone]]
        p_mix = (1 - t) * p_own + t * pol[other, s[zone], a[zone]]
        gain += float(np.sum(np.log(p_mix) - np.log(p_own)))
    return gain


def test_simulated_policies_blend_over_the_transition_and_the_truth_records_it():
    wide = simulate(seed=2, n_vehicles=150, transition_ft=100.0)
    step = simulate(seed=2, n_vehicles=150, transition_ft=0.0)
    assert wide.truth["transition_ft"] == 100.0 and step.truth["transition_ft"] == 0.0
    assert wide.truth["bounds"] == [[0.0, 440.0], [440.0, 840.0], [840.0, 1200.0]]
    # within 50 ft of a bound the actions follow the blend, not the section's own policy
    assert _blend_gain(wide, 50.0) > 20.0
    assert _blend_gain(step, 50.0) < -20.0
    assert simulate(seed=2, n_vehicles=20, single_policy=True).truth["transition_ft"] == 0.0
    with pytest.raises(InputError, match="transition_ft"):
        simulate(seed=2, n_vehicles=20, sections=[0.0, 40.0, 1200.0], transition_ft=50.0)
