"""The traffic simulator: seeded, NGSIM-native output, exact car-A labels, known truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mergeirl import simulate as sim_mod
from mergeirl import solve, statespace
from mergeirl.cli import main
from mergeirl.dynamics import transition_model
from mergeirl.errors import InputError
from mergeirl.simulate import (
    NGSIM_COLUMNS,
    format_ngsim,
    parse_sections,
    simulate,
    simulate_to_dir,
    write_ngsim,
)

SS = statespace.thesis()
N = 150


@pytest.fixture(scope="module")
def sim() -> sim_mod.Simulation:
    return simulate(seed=3, n_vehicles=N)


def _read_native(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, sep=r"\s+", header=None, names=list(NGSIM_COLUMNS))


def _extract(frames: pd.DataFrame) -> pd.DataFrame:
    """The extractor's formulas: leader joined in the same frame, gap = Space_Headway - leader
    length, relvel = own vel - leader vel, state/action from the state space."""
    lead = frames[["vehicle", "frame", "length", "vel"]].rename(
        columns={"vehicle": "preceding", "length": "lead_length", "vel": "lead_vel"})
    a = frames[(frames["lane"] == 6) & (frames["preceding"] > 0)].merge(
        lead, on=["preceding", "frame"], how="inner")
    a["state"] = SS.state_of(a["space_headway"] - a["lead_length"], a["vel"] - a["lead_vel"])
    a["action"] = SS.action_of(a["acc"])
    return a


def test_seeded(sim: sim_mod.Simulation) -> None:
    again = simulate(seed=3, n_vehicles=N)
    pd.testing.assert_frame_equal(sim.frames, again.frames)
    pd.testing.assert_frame_equal(sim.car_a, again.car_a)
    other = simulate(seed=4, n_vehicles=N)
    assert not sim.frames[["local_y", "vel"]].equals(other.frames[["local_y", "vel"]])


def test_frames_table_shape(sim: sim_mod.Simulation) -> None:
    f = sim.frames
    assert tuple(f.columns) == NGSIM_COLUMNS
    assert not f.duplicated(["vehicle", "frame"]).any()
    assert (f["length"] > 0).all() and f["length"].between(14, 17).all()
    lane6 = f[f["lane"] == 6]
    assert lane6["vehicle"].nunique() == N  # merged ramp cars included
    assert (f.groupby("vehicle")["frame"].transform("size") == f["total_frames"]).all()
    assert f["local_y"].between(0, sim_mod.ROAD_END, inclusive="left").all()
    # frames are 0.1 s apart; each vehicle is recorded in consecutive frames
    assert (np.diff(f["global_time"].to_numpy())[np.diff(f["vehicle"].to_numpy()) == 0] == 100).all()
    assert (f.groupby("vehicle")["frame"].agg(lambda s: s.max() - s.min() + 1 - len(s)) == 0).all()


def test_car_a_is_exactly_what_an_extractor_reads_back(sim: sim_mod.Simulation,
                                                        tmp_path: Path) -> None:
    path = write_ngsim(tmp_path / "t.txt", sim.frames)
    back = _read_native(path)
    assert len(back) == len(sim.frames)
    a = _extract(back)
    m = a[["vehicle", "frame", "local_y", "state", "action"]].merge(
        sim.car_a, on=["vehicle", "frame"], how="outer", suffixes=("", "_true"), indicator=True)
    assert (m["_merge"] == "both").all()  # the same frames: lane 6 with a leader in the frame
    assert len(m) > 20_000
    np.testing.assert_array_equal(m["state"], m["state_true"])
    np.testing.assert_array_equal(m["action"], m["action_true"])
    np.testing.assert_array_equal(m["local_y"], m["y"])
    # the numbers read back are the simulator's own (on the 0.001 grid)
    np.testing.assert_array_equal(back["vel"].to_numpy(), sim.frames["vel"].to_numpy())
    np.testing.assert_array_equal(back["space_headway"].to_numpy(),
                                  sim.frames["space_headway"].to_numpy())


def test_native_file_has_18_numeric_columns(sim: sim_mod.Simulation, tmp_path: Path) -> None:
    path = write_ngsim(tmp_path / "t.txt", sim.frames.head(3000))
    lines = path.read_text().splitlines()
    assert len(lines) == 3000
    int_cols = [i for i, c in enumerate(NGSIM_COLUMNS) if c in sim_mod.INT_COLUMNS]
    for line in lines:
        tokens = line.split()
        assert len(tokens) == 18
        for i, tok in enumerate(tokens):
            float(tok)
            if i in int_cols:
                assert "." not in tok
            else:
                assert len(tok.split(".")[1]) == 3


def test_format_matches_printf(sim: sim_mod.Simulation) -> None:
    df = sim.frames.head(5000).copy()
    df.loc[df.index[:4], "acc"] = [-0.0004, -12.5, 0.0006, 123.4564]  # rounding and signs
    ref = df.to_csv(None, sep=" ", header=False, index=False, float_format="%.3f",
                    lineterminator="\n")
    assert format_ngsim(df).decode() == ref.replace("-0.000", "0.000")


def test_truth_keys_and_shapes(sim: sim_mod.Simulation) -> None:
    t = sim.truth
    assert {"bounds", "rewards", "c", "policies", "seed", "n_vehicles", "single_policy",
            "statespace", "gamma"} <= set(t)
    assert t["bounds"] == [[0.0, 440.0], [440.0, 840.0], [840.0, 1200.0]]
    R, pi, c = np.array(t["rewards"]), np.array(t["policies"]), np.array(t["c"])
    assert R.shape == pi.shape == (3, SS.n_states, SS.n_actions) and c.shape == (3,)
    assert (R >= 0).all() and (pi > 0).all() and (c > 0).all()
    np.testing.assert_allclose(R.sum(axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(pi.sum(axis=2), 1.0, atol=1e-12)
    assert t["seed"] == 3 and t["n_vehicles"] == N and t["single_policy"] is False
    assert statespace.StateSpace.from_dict(t["statespace"]).to_dict() == SS.to_dict()
    json.dumps(t, allow_nan=False)  # plain JSON


def test_truth_policy_is_softmax_of_optimal_q(sim: sim_mod.Simulation) -> None:
    """pi_m = softmax(c_m Q*_m) with Q* of (T uniform-in-cell, R_m, 0.99), recomputed here by
    the thesis's value iteration (tight tolerance)."""
    t = sim.truth
    T = transition_model(SS, [], [], n_samples=t["transition"]["n_samples"],
                         seed=t["transition"]["seed"])
    for m in range(3):
        R = np.array(t["rewards"][m])
        _, Q, _ = solve.value_iteration(T, R, t["gamma"], eps=1e-8)
        np.testing.assert_allclose(solve.softmax_policy(Q, t["c"][m]), t["policies"][m],
                                   atol=1e-6)
        # every reward row has the same maximum, so Q* - R is the same in every state
        np.testing.assert_allclose(R.max(axis=1), sim_mod.R_MAX, atol=1e-12)
        np.testing.assert_allclose(Q - R, (Q - R).mean(), atol=1e-6)


def test_sections_policies_differ_where_cars_drive(sim: sim_mod.Simulation) -> None:
    pi = np.array(sim.truth["policies"])
    a = sim.car_a
    inside = a[a["y"] < 1200]
    counts = np.zeros((3, SS.n_states))
    np.add.at(counts, (inside["section"].to_numpy(), inside["state"].to_numpy()), 1)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        both = np.minimum(counts[i], counts[j]) >= 100
        hell = np.sqrt(0.5 * ((np.sqrt(pi[i]) - np.sqrt(pi[j])) ** 2).sum(axis=1))
        assert both.sum() >= 5
        assert np.sort(hell[both])[-3:].min() > 0.2, (i, j)  # clearly different somewhere


def test_actions_are_drawn_from_the_section_policies(sim: sim_mod.Simulation) -> None:
    pi = np.array(sim.truth["policies"])
    a = sim.car_a
    bounds = np.array(sim.truth["bounds"])
    # the section used is the one holding y, the nearest one outside the road
    expected = np.clip(np.searchsorted(bounds[1:, 0], a["y"].to_numpy(), side="right"), 0, 2)
    np.testing.assert_array_equal(a["section"], expected)
    assert (a.loc[a["y"] >= 1200, "section"] == 2).all() and (a["y"] >= 1200).any()
    N_sa = np.zeros(pi.shape)
    np.add.at(N_sa, (a["section"].to_numpy(), a["state"].to_numpy(), a["action"].to_numpy()), 1)
    n = N_sa.sum(axis=2, keepdims=True)
    busy = n[..., 0] >= 400
    assert busy.sum() >= 10
    emp = N_sa[busy] / n[busy]
    se = np.sqrt(pi[busy] * (1 - pi[busy]) / n[busy])
    assert np.all(np.abs(emp - pi[busy]) < 5 * se + 1e-3)


def test_ramp_cars_merge_in_the_merge_zone(sim: sim_mod.Simulation) -> None:
    f = sim.frames
    ramp_ids = f.loc[f["lane"] == 7, "vehicle"].unique()
    assert len(ramp_ids) == round(sim_mod.RAMP_SHARE * N)
    new_leaders = 0
    for vid in ramp_ids:
        car = f[f["vehicle"] == vid]
        lanes = car["lane"].to_numpy()
        change = np.flatnonzero(np.diff(lanes) != 0)
        assert lanes[0] == 7 and len(change) == 1 and lanes[-1] == 6  # one move, 7 -> 6
        first6 = car.iloc[change[0] + 1]
        assert 480.0 <= first6["local_y"] <= sim_mod.RAMP_END
        behind = f[(f["frame"] == first6["frame"]) & (f["lane"] == 6)
                   & (f["preceding"] == vid)]
        if len(behind):
            new_leaders += 1
            # that car had another leader (or none) in the frame before: a new leader
            before = f[(f["frame"] == first6["frame"] - 1)
                       & (f["vehicle"] == behind["vehicle"].iloc[0])]
            assert (before["preceding"] != vid).all()
    assert new_leaders >= len(ramp_ids) // 2


def test_traffic_is_plausible(sim: sim_mod.Simulation) -> None:
    a = _extract(sim.frames)
    gap = a["space_headway"] - a["lead_length"]
    assert (gap < 0).mean() < 0.02  # a few negative gaps, as in the thesis's data
    lane6 = sim.frames[sim.frames["lane"] == 6]
    assert lane6["vel"].between(0, 150).all() and lane6["vel"].median() > 15
    relvel_bins = SS.relvel_bin(a["vel"] - a["lead_vel"])
    assert len(np.unique(relvel_bins)) >= 5  # relvel covers several bins
    assert sim.stats["car_a_rows"] == len(sim.car_a)


def test_single_policy_and_custom_sections() -> None:
    one = simulate(seed=1, n_vehicles=40, single_policy=True)
    assert one.truth["bounds"] == [[0.0, 1200.0]]
    assert np.array(one.truth["policies"]).shape == (1, SS.n_states, SS.n_actions)
    assert (one.car_a["section"] == 0).all()
    four = simulate(seed=1, n_vehicles=40, sections=(0, 300, 700, 1000, 1200))
    assert four.truth["bounds"] == [[0, 300], [300, 700], [700, 1000], [1000, 1200]]
    pi = np.array(four.truth["policies"])
    assert all(np.abs(pi[m] - pi[m + 1]).max() > 0.1 for m in range(3))


def test_finer_state_space_is_exact_too(tmp_path: Path) -> None:
    fine = statespace.fine()
    out = simulate(seed=6, n_vehicles=40, statespace=fine)
    assert np.array(out.truth["policies"]).shape == (3, fine.n_states, fine.n_actions)
    back = _read_native(write_ngsim(tmp_path / "t.txt", out.frames))
    lead = back[["vehicle", "frame", "length", "vel"]].rename(
        columns={"vehicle": "preceding", "length": "ll", "vel": "lv"})
    a = back[(back["lane"] == 6) & (back["preceding"] > 0)].merge(lead, on=["preceding", "frame"])
    a["state"] = fine.state_of(a["space_headway"] - a["ll"], a["vel"] - a["lv"])
    m = a.merge(out.car_a, on=["vehicle", "frame"], suffixes=("", "_true"))
    assert len(m) == len(a) == len(out.car_a) > 1000
    np.testing.assert_array_equal(m["state"], m["state_true"])
    assert m["state"].max() >= 154  # states only the finer space has


def test_bad_seed_and_size() -> None:
    with pytest.raises(InputError, match="^seed:"):
        simulate(seed=-1, n_vehicles=10)
    with pytest.raises(InputError, match="^n_vehicles:"):
        simulate(seed=0, n_vehicles=1)


@pytest.mark.parametrize("bad", ["0,300,200", "5", "a,b", "0,,10", "0,inf"])
def test_bad_sections(bad: str) -> None:
    with pytest.raises(InputError, match="^sections:"):
        parse_sections(bad)


def test_simulate_to_dir(tmp_path: Path) -> None:
    paths = simulate_to_dir(tmp_path / "out", seed=2, n_vehicles=30)
    assert {p.name for p in paths.values()} == {"trajectories-sim.txt", "truth.json",
                                                "truth_frames.parquet"}
    truth = json.loads(paths["truth"].read_text())
    frames = pd.read_parquet(paths["truth_frames"])
    assert truth["stats"]["car_a_rows"] == len(frames) > 0
    assert list(frames.columns)[:5] == ["vehicle", "frame", "y", "state", "action"]
    assert len(_read_native(paths["trajectories"])) == truth["stats"]["rows"]


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--seed", "4", "--vehicles", "30",
                 "--sections", "0,300,700,1200", "--quiet"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["bounds"] == [[0, 300], [300, 700], [700, 1200]] and truth["seed"] == 4
    assert str(out / "trajectories-sim.txt") in capsys.readouterr().out
    assert main(["simulate", "--out", str(out), "--vehicles", "30", "--single-policy",
                 "--quiet"]) == 0
    assert json.loads((out / "truth.json").read_text())["bounds"] == [[0, 1200]]


def _exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors
        return int(exc.code or 0)


@pytest.mark.parametrize("argv", [["--sections", "0,300,200"], ["--sections", "7"],
                                  ["--sections", "a,b"], ["--vehicles", "1"],
                                  ["--vehicles", "x"], ["--statespace", "nope"],
                                  ["--seed", "-1"]])
def test_cli_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                           argv: list[str]) -> None:
    assert _exit_code(["simulate", "--out", str(tmp_path / "o"), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err
    assert not (tmp_path / "o").exists()


def test_planning_truth_plans() -> None:
    """The planning truth's values vary across states and its policy is not softmax(c R):
    the look-ahead shapes it (issue 15); the myopic truth's is softmax(c R)."""
    from mergeirl.sections import hellinger

    plan = sim_mod.true_model(SS, sim_mod.section_styles(3, "planning"))
    myopic = sim_mod.true_model(SS, sim_mod.section_styles(3, "myopic"))
    for m in range(3):
        v_plan = plan["Q"][m].max(axis=1)
        assert np.ptp(v_plan) > 100.0 and np.ptp(myopic["Q"][m].max(axis=1)) < 1e-6
        greedy = solve.softmax_policy(plan["rewards"][m], plan["c"][m])
        assert hellinger(plan["policies"][m], greedy).mean() > 0.3
        assert np.allclose(myopic["policies"][m],
                           solve.softmax_policy(myopic["rewards"][m], myopic["c"][m]), atol=1e-6)
    # the sections' preferred gaps separate their policies through the future term
    assert hellinger(plan["policies"][0], plan["policies"][1]).mean() > 0.05
    # the policy brakes when closing fast on a near leader, accelerates when falling back
    acc = SS.action_center(np.arange(SS.n_actions))
    near_closing = SS.state_of(np.array([20.0]), np.array([20.0]))[0]
    far_opening = SS.state_of(np.array([150.0]), np.array([-20.0]))[0]
    assert plan["policies"][0][near_closing] @ acc < -3 < 3 < plan["policies"][0][far_opening] @ acc


def test_planning_truth_traffic_and_record(tmp_path: Path) -> None:
    run = simulate(seed=2, n_vehicles=150, truth="planning")
    assert run.truth["truth"] == "planning" and run.truth["reward_model"]["form"] == "planning_reward"
    assert set(run.truth["styles"][0]) >= {"gap_target", "comfort", "c"}
    lane6 = run.frames[run.frames["lane"] == 6]
    assert lane6["vel"].median() > 15
    assert simulate(seed=2, n_vehicles=40).truth["truth"] == "myopic"
    with pytest.raises(InputError, match="truth"):
        simulate(seed=2, n_vehicles=40, truth="clairvoyant")
