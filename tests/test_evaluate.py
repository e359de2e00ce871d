"""Held-out evaluation: split by vehicle, scores, baselines, errors against the truth."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from mergeirl import evaluate as ev
from mergeirl.cli import main as cli_main
from mergeirl.errors import InputError
from mergeirl.io import write_json
from mergeirl.sections import hellinger
from mergeirl.tasks import task_counts


def _df(y, s, a, vehicle=None):
    n = len(y)
    return pd.DataFrame({"vehicle": vehicle if vehicle is not None else np.arange(n), "trajectory": np.arange(n),
                         "y": np.asarray(y, float), "state": s, "action": a})


def test_heldout_split_is_by_vehicle_and_seeded():
    rng = np.random.default_rng(0)
    df = _df(rng.uniform(0, 1200, 1000), rng.integers(0, 154, 1000), rng.integers(0, 7, 1000),
             vehicle=rng.integers(0, 50, 1000))
    train, test = ev.heldout_split(df, 0.2, seed=1)
    assert len(train) + len(test) == len(df)
    assert not set(train["vehicle"]) & set(test["vehicle"])
    assert test["vehicle"].nunique() == 10
    again = ev.heldout_split(df, 0.2, seed=1)[1]
    assert set(again["vehicle"]) == set(test["vehicle"])
    other = ev.heldout_split(df, 0.2, seed=2)[1]
    assert set(other["vehicle"]) != set(test["vehicle"])
    with pytest.raises(InputError):
        ev.heldout_split(df, 1.0)
    with pytest.raises(InputError, match="2 vehicles"):
        ev.heldout_split(df[df["vehicle"] == df["vehicle"].iloc[0]], 0.5)


def test_score_policy_by_hand():
    pol = np.zeros((2, 3, 2))
    pol[0] = [[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]]
    pol[1] = [[0.3, 0.7], [0.6, 0.4], [0.1, 0.9]]
    bounds = [[0, 600], [600, 1200]]
    test = _df([10, 700, 300, 1250, -5], [0, 0, 2, 1, 1], [0, 1, 0, 0, 0])
    sc = ev.score_policy(pol, test, bounds)
    assert sc["steps"] == 3  # the two frames off the road feed no task
    assert sc["loglik_per_step"] == pytest.approx(np.mean(np.log([0.9, 0.7, 0.2])))
    assert sc["accuracy"] == pytest.approx(2 / 3)
    empty = ev.score_policy(pol, test.iloc[3:], bounds)
    assert empty["steps"] == 0 and np.isnan(empty["loglik_per_step"])


def test_empirical_policy_is_smoothed_frequency():
    N = np.array([[[3.0, 1.0, 0.0], [0.0, 0.0, 0.0]]])
    p = ev.empirical_policy(N, smoothing=1.0)
    assert np.allclose(p[0, 0], [4 / 7, 2 / 7, 1 / 7])
    assert np.allclose(p[0, 1], 1 / 3)
    assert np.allclose(ev.uniform_policy(2, 4, 5), 0.2)


def test_policy_error_matches_sections_by_position():
    rng = np.random.default_rng(0)
    true = rng.dirichlet(np.ones(7), size=(3, 154))
    tb = [[0, 440], [440, 840], [840, 1200]]
    traj = _df(rng.uniform(-20, 1220, 4000), rng.integers(0, 154, 4000), rng.integers(0, 7, 4000))
    # the same policies on six sections that split each true one in two: no error
    fb = [[0, 200], [200, 440], [440, 600], [600, 840], [840, 1000], [1000, 1200]]
    six = np.repeat(true, 2, axis=0)
    assert ev.policy_error(six, fb, true, tb, traj) == pytest.approx(0.0, abs=1e-7)
    # one pooled policy has an error, and a worse policy a larger one
    pooled = true.mean(axis=0, keepdims=True)
    e_pooled = ev.policy_error(pooled, [[0, 1200]], true, tb, traj)
    e_unif = ev.policy_error(np.full((1, 154, 7), 1 / 7), [[0, 1200]], true, tb, traj)
    assert 0.0 < e_pooled < e_unif <= 1.0
    h = hellinger(np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    assert h == pytest.approx(1.0)


def test_bound_error():
    tb = [[0, 440], [440, 840], [840, 1200]]
    out = ev.bound_error([[0, 450], [450, 830], [830, 1200]], tb)
    assert out["bound_error_ft"] == pytest.approx(10.0) and out["count_difference"] == 0
    out = ev.bound_error([[0, 445], [445, 1200]], tb)
    assert out["bound_error_ft"] == pytest.approx(5.0) and out["count_difference"] == -1
    assert ev.bound_error([[0, 1200]], tb)["bound_error_ft"] is None
    assert ev.bound_error([[0, 1200]], [[0, 1200]])["bound_error_ft"] == 0.0


class _Recorder:
    """A stand-in for mergeirl.inference.fit: behaviour cloning, recording what it was given."""

    def __init__(self):
        self.calls = []

    def __call__(self, method, N, n_traj, mdp, **options):
        self.calls.append({"method": method, "N": N, "n_traj": n_traj, "options": options})
        p = ev.empirical_policy(N, 0.5)
        return SimpleNamespace(policy=p, policy_mean=p, reward_mean=np.log(p), c_mean=np.ones(len(N)),
                               summary=lambda: {"method": method, "samples": 1})


def test_evaluate_run_refits_on_training_vehicles_only(tmp_path, make_synthetic_run, monkeypatch):
    made = make_synthetic_run(tmp_path, n_vehicles=60, frames=150)
    truth_file = tmp_path / "truth.json"
    write_json(truth_file, {"bounds": made["truth"]["bounds"], "policies": made["truth"]["policies"]})
    rec = _Recorder()
    monkeypatch.setattr(ev, "_default_fitter", rec)
    out = ev.evaluate_run(tmp_path, truth=truth_file, fraction=0.25, seed=3, progress=False, warmup=7,
                          models="none")

    traj = made["traj"]
    train, test = ev.heldout_split(traj, 0.25, 3)
    test_ids = set(out["split"]["test_vehicle_ids"])
    assert test_ids == set(test["vehicle"]) and not test_ids & set(train["vehicle"])
    # both fits (per section, then one pooled task) saw exactly the training frames
    assert [c["N"].shape[0] for c in rec.calls] == [3, 1]
    N_train, _ = task_counts(train, made["truth"]["bounds"], 154, 7)
    assert np.array_equal(rec.calls[0]["N"], N_train)
    assert rec.calls[1]["N"].sum() == N_train.sum()
    # the method and options come from summary.json, the extra ones are passed on
    assert rec.calls[0]["method"] == "mcmc" and rec.calls[0]["options"]["warmup"] == 7

    saved = json.loads((tmp_path / "evaluation.json").read_text())
    h = saved["heldout"]
    assert set(h) >= {"model", "uniform", "empirical", "pooled", "truth"}
    assert h["uniform"] == pytest.approx(-np.log(7))
    # data drawn from the truth: the truth scores best, per-section cloning beats uniform
    assert h["truth"] > h["model"] > h["uniform"]
    assert saved["truth"]["policy_error"]["model"] < saved["truth"]["policy_error"]["uniform"]
    assert saved["truth"]["bound_error_ft"] == 0.0 and saved["truth"]["count_difference"] == 0
    assert saved["steps"]["model"] == ev.score_policy(made["truth"]["policies"], test,
                                                      made["truth"]["bounds"])["steps"]


def test_evaluate_without_truth(tmp_path, make_synthetic_run, monkeypatch):
    make_synthetic_run(tmp_path)
    monkeypatch.setattr(ev, "_default_fitter", _Recorder())
    out = ev.evaluate_run(tmp_path, progress=False)
    assert out["truth"] is None and "truth" not in out["heldout"]


def test_evaluate_run_finds_sections_on_training_vehicles_only(tmp_path, make_synthetic_run, monkeypatch):
    """Held-out vehicles must not choose the sections they are scored on."""
    from mergeirl.io import write_parquet
    from mergeirl.sections import find_bounds, sections_run

    made = make_synthetic_run(tmp_path, n_vehicles=60, frames=150)
    # split-merge, the thesis's method, with the fixed-cut test (the scan null is too strict for
    # these few vehicles to cut at all)
    sections_run(tmp_path, test_null="fixed", test_level=0.05)
    config = json.loads((tmp_path / "sections.json").read_text())["config"]
    run_bounds = json.loads((tmp_path / "sections.json").read_text())["bounds"]
    rec = _Recorder()
    monkeypatch.setattr(ev, "_default_fitter", rec)
    out = ev.evaluate_run(tmp_path, fraction=0.25, seed=3, progress=False, models="none")
    train, test = ev.heldout_split(made["traj"], 0.25, 3)
    expected = find_bounds(train, 154, 7, config)
    assert out["bounds_from"] == "training vehicles" and out["bounds_all_vehicles"] == run_bounds
    assert out["bounds"] == expected.tolist()
    N_train, _ = task_counts(train, expected, 154, 7)
    assert np.array_equal(rec.calls[0]["N"], N_train)

    # give the held-out vehicles a behaviour change at 600 ft and find the run's sections
    # again on all vehicles: they now cut there, the evaluation's sections do not move
    traj = made["traj"].copy()
    held = traj["vehicle"].isin(test["vehicle"].unique()).to_numpy()
    traj.loc[held, "action"] = np.where(traj.loc[held, "y"] < 600, 0, 6)
    write_parquet(tmp_path / "trajectories.parquet", traj)
    leaked = sections_run(tmp_path, test_null="fixed", test_level=0.05)["bounds"]
    assert any(abs(lo - 600) <= 25 for lo, _ in leaked[1:]) and leaked != out["bounds"]
    again = ev.evaluate_run(tmp_path, fraction=0.25, seed=3, progress=False, models="none")
    assert again["bounds"] == out["bounds"] and again["bounds_all_vehicles"] == leaked

    kept = ev.evaluate_run(tmp_path, fraction=0.25, seed=3, progress=False, keep_sections=True,
                          models="none")
    assert kept["bounds"] == leaked and kept["bounds_from"].startswith("all vehicles")


def test_load_truth_rejects_bad_files(tmp_path):
    p = tmp_path / "t.json"
    write_json(p, {"bounds": [[0, 1200]]})
    with pytest.raises(InputError, match="policies"):
        ev.load_truth(p)
    write_json(p, {"bounds": [[0, 1200]], "policies": np.full((2, 154, 7), 1 / 7)})
    with pytest.raises(InputError, match="sections x states x actions"):
        ev.load_truth(p)


@pytest.mark.parametrize("argv", [
    ["evaluate"],
    ["evaluate", "/no/such/run"],
    ["evaluate", "RUN", "--fraction", "1.5"],
    ["evaluate", "RUN", "--truth", "/no/truth.json"],
    ["evaluate", "RUN", "--method", "magic"],
    ["evaluate", "EMPTY"],
])
def test_evaluate_command_bad_arguments(tmp_path, make_synthetic_run, capsys, argv):
    make_synthetic_run(tmp_path, n_vehicles=4, frames=10)
    (tmp_path / "empty").mkdir()
    argv = [str(tmp_path) if a == "RUN" else str(tmp_path / "empty") if a == "EMPTY" else a
            for a in argv]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(cli_main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error" in err



def test_evaluate_command_keep_sections(tmp_path, make_synthetic_run, monkeypatch, capsys):
    make_synthetic_run(tmp_path, n_vehicles=30, frames=80)
    monkeypatch.setattr(ev, "_default_fitter", _Recorder())
    assert cli_main(["evaluate", str(tmp_path), "--keep-sections", "--quiet"]) == 0
    saved = json.loads((tmp_path / "evaluation.json").read_text())
    assert saved["config"]["keep_sections"] is True
    assert saved["bounds_from"].startswith("all vehicles")
