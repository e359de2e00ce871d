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
    check_tiling,
    cluster_spreads,
    find_bounds,
    fold_counts,
    hellinger,
    loglik,
    merge_indistinct,
    neighbour_test,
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
    assert seg.k == max(seg.scores, key=lambda k: seg.scores[k])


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
        assert (test["level"], test["n_draws"], test["seed"]) == (0.05, 200, 0)
        assert len(data["scores"]["p_next"]) == len(data["bounds"]) - 1
        assert all(p <= 0.05 for p in data["scores"]["p_next"])
        before = {b[0] for b in data["scores"]["bounds_before_test"]}
        assert {b[0] for b in data["bounds"]} <= before
    assert res["bounds"] == data["bounds"]


@pytest.mark.parametrize("method,options", [
    ("splitmerge", {"epsilon": 0.25, "delta": 0.3, "min_length_ft": 80.0}),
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
                                     part["vehicle"], ss.n_states, ss.n_actions, seed=0)
        assert np.array_equal(sub, np.asarray(atoms_to_ft(tested)))
    with pytest.raises(InputError, match="unknown method"):
        find_bounds(df, ss.n_states, ss.n_actions, {"method": "kmeans"})


def test_command_prints_the_table_and_the_path(tmp_path, capsys):
    run = make_run(tmp_path, synth(10, n_vehicles=300))
    assert cli.main(["sections", str(run), "--quiet"]) == 0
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
            seg = segment(c, criterion=criterion, folds=folds)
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
