"""The extract stage and command: run-folder files, summary counts, simulator round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mergeirl import ngsim, runfolder, simulate
from mergeirl.cli import main
from mergeirl.errors import InputError
from mergeirl.statespace import thesis


def traffic(n_vehicles: int = 6, n_frames: int = 30, seed: int = 0) -> pd.DataFrame:
    """Lane-6 platoon: vehicle v follows v - 1; vehicle 3 leaves for lane 7 for a few frames."""
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(1, n_vehicles + 1):
        for f in range(1, n_frames + 1):
            lane = 7 if v == 3 and 10 <= f < 14 else 6
            rows.append({
                "vehicle": v, "frame": f, "total_frames": n_frames, "global_time": 1e12 + 100 * f,
                "local_x": 66.0, "local_y": 1000.0 - 45.0 * v + 3.0 * f + rng.uniform(-5, 5),
                "global_x": 0.0, "global_y": 0.0, "length": 15.0, "width": 6.0, "v_class": 2.0,
                "vel": rng.uniform(20, 50), "acc": rng.uniform(-10, 10), "lane": lane,
                "preceding": v - 1, "following": 0, "space_headway": rng.uniform(10, 120),
                "time_headway": 1.0})
    df = pd.DataFrame(rows).round(3)
    for c in ngsim.INT_COLUMNS:
        df[c] = df[c].astype(np.int64)
    return df[list(ngsim.COLUMNS)]


@pytest.fixture
def ngsim_file(tmp_path: Path) -> Path:
    return ngsim.write_native(tmp_path / "trajectories-0400-0415.txt", traffic())


def test_extract_run_writes_the_run_folder(tmp_path: Path, ngsim_file: Path) -> None:
    run = tmp_path / "run"
    s = extract_run_small(ngsim_file, run)
    for name in (runfolder.TRAJECTORIES, runfolder.MDP_NPZ, runfolder.MDP_JSON,
                 runfolder.EXTRACT_JSON):
        assert (run / name).is_file(), name
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no temp files left
    traj = runfolder.load_trajectories(run)
    assert tuple(traj.columns) == runfolder.TRAJECTORY_COLUMNS
    ss = thesis()
    np.testing.assert_array_equal(traj["state"], ss.state_of(traj["gap"], traj["relvel"]))
    np.testing.assert_array_equal(traj["action"], ss.action_of(traj["accel"]))

    # the summary's counts agree with each other and with the table
    assert json.loads((run / runfolder.EXTRACT_JSON).read_text())["frames"] == s["frames"]
    n_veh, n_fr = 6, 30
    assert s["rows_read"] == n_veh * n_fr and s["duplicates_dropped"] == 0
    assert s["lane_rows"] == n_veh * n_fr - 4
    assert s["dropped"]["no_leader"] == n_fr  # vehicle 1 leads
    assert s["dropped"]["leader_missing_in_frame"] == 0
    assert s["lane_rows"] == s["frames"] + sum(s["dropped"].values())
    assert s["frames"] == len(traj) == sum(s["frames_per_state"])
    assert len(s["frames_per_state"]) == ss.n_states
    np.testing.assert_array_equal(s["frames_per_state"],
                                  np.bincount(traj["state"], minlength=ss.n_states))
    assert s["states_visited"] == int((np.array(s["frames_per_state"]) > 0).sum())
    assert s["vehicles"] == n_veh - 1
    assert s["trajectories"] == traj["trajectory"].nunique() == n_veh - 1 + 1  # 3 is cut in two
    assert s["config"]["lane"] == 6 and s["config"]["inputs"] == [str(ngsim_file)]

    mdp = runfolder.load_mdp(run)
    assert mdp.T.shape == (ss.n_states, ss.n_actions, ss.n_states)
    np.testing.assert_allclose(mdp.T.sum(axis=2), 1.0)
    assert mdp.gamma == 0.99 and mdp.dt == 0.1
    meta = json.loads((run / runfolder.MDP_JSON).read_text())
    assert meta["statespace"] == ss.to_dict()
    assert {"gamma", "dt", "n_samples", "seed", "inputs", "lane", "location"} <= set(meta)
    assert meta["n_samples"] == 50 and meta["seed"] == 3
    with np.load(run / runfolder.MDP_NPZ) as z:
        assert float(z["gamma"]) == 0.99
        np.testing.assert_array_equal(z["gap_edges"], ss.gap_edges)


def extract_run_small(path: Path, run: Path, **kw) -> dict:
    from mergeirl.extract import extract_run

    return extract_run([path], run, n_samples=50, seed=3, progress=False, **kw)


def test_transition_model_is_seeded(tmp_path: Path, ngsim_file: Path) -> None:
    extract_run_small(ngsim_file, tmp_path / "a")
    extract_run_small(ngsim_file, tmp_path / "b")
    np.testing.assert_array_equal(runfolder.load_mdp(tmp_path / "a").T,
                                  runfolder.load_mdp(tmp_path / "b").T)


def test_fine_statespace_and_lane_option(tmp_path: Path, ngsim_file: Path) -> None:
    s = extract_run_small(ngsim_file, tmp_path / "fine", statespace="fine")
    assert len(s["frames_per_state"]) == 187
    assert runfolder.load_mdp(tmp_path / "fine").T.shape == (187, 7, 187)
    s7 = extract_run_small(ngsim_file, tmp_path / "l7", lane=7)
    assert s7["lane_rows"] == 4 and s7["frames"] == 4 and s7["trajectories"] == 1


def test_statespace_from_toml(tmp_path: Path, ngsim_file: Path) -> None:
    toml = tmp_path / "coarse.toml"
    toml.write_text("[statespace]\ngap_edges = [0.0, 50.0, 100.0]\n")
    run = tmp_path / "run"
    code = main(["extract", str(ngsim_file), "--run", str(run), "--statespace", str(toml),
                 "--samples", "10", "--no-progress"])
    assert code == 0
    s = json.loads((run / runfolder.EXTRACT_JSON).read_text())
    assert len(s["frames_per_state"]) == 4 * 11 and s["config"]["statespace"] == "coarse"
    assert runfolder.load_mdp(run).T.shape == (44, 7, 44)


def test_cli_prints_summary_and_path(tmp_path: Path, ngsim_file: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    code = main(["extract", str(ngsim_file), "--run", str(run), "--samples", "20", "--seed", "1",
                 "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0
    s = json.loads((run / runfolder.EXTRACT_JSON).read_text())
    assert s["config"]["n_samples"] == 20 and s["config"]["seed"] == 1
    assert out.strip().splitlines()[-1] == str(run / runfolder.EXTRACT_JSON)
    for label, value in (("rows read", s["rows_read"]), ("lane 6 rows", s["lane_rows"]),
                         ("trajectories", s["trajectories"]), ("vehicles", s["vehicles"])):
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(label))
        assert line.split()[-1] == f"{value:,}"
    assert "dropped: no_leader" in out
    assert f"{s['states_visited']} / 154" in out


def test_missing_input_and_bad_options_write_nothing(tmp_path: Path, ngsim_file: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from mergeirl.extract import extract_run

    run = tmp_path / "run"
    with pytest.raises(InputError, match="nope.txt: file not found"):
        extract_run([ngsim_file, tmp_path / "nope.txt"], run, progress=False)
    for extra in (["--samples", "0"], ["--default-length", "0"], ["--statespace", "coarse"],
                  ["--lane", "4"]):
        code = main(["extract", str(ngsim_file), "--run", str(run), *extra])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1, (extra, err)
    assert "no rows in lane 4" in err
    assert not run.exists()


def test_no_leader_anywhere_is_an_input_error(tmp_path: Path) -> None:
    from mergeirl.extract import extract_run

    df = traffic().assign(preceding=0)
    path = ngsim.write_native(tmp_path / "t.txt", df)
    with pytest.raises(InputError, match="no lane-6 frame has a leader"):
        extract_run([path], tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_extract_gives_back_the_simulators_states_and_actions(tmp_path: Path) -> None:
    from mergeirl.extract import extract_run

    paths = simulate.simulate_to_dir(tmp_path / "sim", seed=5, n_vehicles=40)
    s = extract_run([paths["trajectories"]], tmp_path / "run", n_samples=20, progress=False)
    truth = pd.read_parquet(paths["truth_frames"])
    traj = runfolder.load_trajectories(tmp_path / "run")
    assert len(truth) > 1000 and s["frames"] == len(truth)
    m = traj.merge(truth, on=["vehicle", "frame"], how="outer", suffixes=("", "_true"),
                   indicator=True)
    assert (m["_merge"] == "both").all()
    np.testing.assert_array_equal(m["state"], m["state_true"])
    np.testing.assert_array_equal(m["action"], m["action_true"])
    np.testing.assert_allclose(m["y"], m["y_true"], atol=1e-9)
