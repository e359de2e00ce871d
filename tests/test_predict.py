"""Prediction: car A's action distribution, expected acceleration and section."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mergeirl import io
from mergeirl.cli import main as cli_main
from mergeirl.errors import InputError
from mergeirl.predict import Predictor, predict
from mergeirl.statespace import fine, thesis

BOUNDS = np.array([[0.0, 440.0], [440.0, 840.0], [840.0, 1200.0]])


def _policy(ss, M=3, seed=0):
    return np.random.default_rng(seed).dirichlet(np.ones(ss.n_actions), size=(M, ss.n_states))


def _run(tmp_path, ss=None):
    ss = ss or thesis()
    pol = _policy(ss)
    io.save_npz(tmp_path / "posterior.npz", policy=pol, policy_mean=pol, bounds=BOUNDS)
    io.write_json(tmp_path / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99})
    return pol


def test_predict_picks_section_state_and_policy_row(tmp_path):
    ss = thesis()
    pol = _run(tmp_path)
    p = predict(tmp_path, y=500.0, gap=30.0, relvel=-10.0)
    # gap 30 ft is bin 3 (28-42), relvel -10 is bin 6 (-15..-5): state 3 * 11 + 6
    assert p.section == 1 and p.state == 3 * 11 + 6
    assert p.state_label == "gap 28-42 / dv -15..-5"
    assert np.allclose(p.action_probs, pol[1, 39])
    centres = np.array([-10.1, -6.9, -2.7, 0.0, 2.7, 6.9, 10.1])
    assert p.expected_accel == pytest.approx(float(pol[1, 39] @ centres))
    assert p.most_likely_action == int(np.argmax(pol[1, 39]))
    assert p.p_brake() == pytest.approx(pol[1, 39, :3].sum())
    assert ss.action_labels()[p.most_likely_action] == p.most_likely_label


def test_bounds_are_half_open(tmp_path):
    _run(tmp_path)
    pr = Predictor.from_run(tmp_path)
    assert pr.predict(440.0, 10, 0).section == 1
    assert pr.predict(439.999, 10, 0).section == 0
    assert pr.predict(0.0, 10, 0).section == 0
    assert pr.predict(1200.0, 10, 0).section == 2  # the road's top end is on the road
    with pytest.raises(InputError, match="outside the road"):
        pr.predict(1200.001, 10, 0)
    with pytest.raises(InputError, match="outside the road"):
        pr.predict(-1.0, 10, 0)
    with pytest.raises(InputError, match="finite"):
        pr.predict(100.0, float("nan"), 0)


def test_vectorised_matches_single(tmp_path):
    _run(tmp_path)
    pr = Predictor.from_run(tmp_path)
    rng = np.random.default_rng(3)
    y, gap, rv = rng.uniform(0, 1199, 50), rng.uniform(-10, 250, 50), rng.uniform(-60, 60, 50)
    many = pr.predict_many(y, gap, rv)
    assert many["action_probs"].shape == (50, 7)
    for i in range(0, 50, 7):
        one = pr.predict(y[i], gap[i], rv[i])
        assert one.section == many["section"][i] and one.state == many["state"][i]
        assert one.expected_accel == pytest.approx(many["expected_accel"][i])
    # broadcasting a scalar position against arrays of gaps
    b = pr.predict_many(600.0, gap[:5], rv[:5])
    assert np.all(b["section"] == 1) and b["expected_accel"].shape == (5,)


def test_statespace_comes_from_the_run(tmp_path):
    ss = fine()
    _run(tmp_path, ss)
    p = Predictor.from_run(tmp_path).predict(100, 10.0, 0.0)
    assert p.state == ss.state_of(10.0, 0.0) and p.state_label.startswith("gap 7-14")


def test_shape_mismatch_is_an_input_error(tmp_path):
    _run(tmp_path)
    io.save_npz(tmp_path / "posterior.npz", policy=np.full((2, 154, 7), 1 / 7), bounds=BOUNDS)
    with pytest.raises(InputError, match="posterior.npz"):
        Predictor.from_run(tmp_path)


def test_predict_command_text_and_json(tmp_path, capsys):
    pol = _run(tmp_path)
    assert cli_main(["predict", str(tmp_path), "--y", "900", "--gap", "100", "--relvel", "20"]) == 0
    text = capsys.readouterr().out
    assert "section 2 (840-1200 ft)" in text and "expected acceleration" in text
    assert cli_main(["predict", str(tmp_path), "--y", "900", "--gap", "100", "--relvel", "20",
                     "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    s = thesis().state_of(100, 20)
    assert out["section"] == 2 and out["state"] == s
    assert list(out["action_probs"].values()) == pytest.approx(pol[2, s].tolist())


@pytest.mark.parametrize("argv", [
    ["predict", "RUN", "--y", "1300", "--gap", "10", "--relvel", "0"],
    ["predict", "RUN", "--y", "abc", "--gap", "10", "--relvel", "0"],
    ["predict", "RUN", "--gap", "10", "--relvel", "0"],
    ["predict", "RUN", "--y", "10", "--gap", "nan", "--relvel", "0"],
    ["predict", "/no/such/run", "--y", "10", "--gap", "10", "--relvel", "0"],
    ["predict", "EMPTY", "--y", "10", "--gap", "10", "--relvel", "0"],
])
def test_predict_command_bad_arguments(tmp_path, capsys, argv):
    _run(tmp_path)
    (tmp_path / "empty").mkdir()
    argv = [str(tmp_path) if a == "RUN" else str(tmp_path / "empty") if a == "EMPTY" else a
            for a in argv]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(cli_main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error" in err


def test_intervals_from_posterior_draws_and_how_often_the_state_was_seen(tmp_path, capsys):
    ss = thesis()
    rng = np.random.default_rng(5)
    pol = _policy(ss)
    draws = rng.dirichlet(np.ones(ss.n_actions), size=(2, 50, 3, ss.n_states)).astype(np.float32)
    counts = np.zeros((3, ss.n_states, ss.n_actions))
    counts[1, 39] = [0, 1, 2, 3, 4, 0, 0]  # 10 frames: rarely seen
    counts[1, 40, 3] = 500
    io.save_npz(tmp_path / "posterior.npz", policy=pol, policy_mean=pol, bounds=BOUNDS,
                policy_draws=draws, counts=counts)
    io.write_json(tmp_path / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99})
    pred = Predictor.from_run(tmp_path)
    p = pred.predict(500.0, 30.0, -10.0)  # section 1, state 39
    d = draws[:, :, 1, 39].reshape(-1, ss.n_actions).astype(np.float64)
    iv = p.intervals
    assert np.allclose(iv["action_probs"], np.quantile(d, [0.05, 0.95], axis=0).T)
    assert np.allclose(iv["p_brake"], np.quantile(d[:, :3].sum(1), [0.05, 0.95]))
    centres = ss.action_center(np.arange(ss.n_actions))
    assert np.allclose(iv["expected_accel"], np.quantile(d @ centres, [0.05, 0.95]))
    assert p.visits == 10 and p.seen == "rarely"
    assert pred.predict(500.0, 30.0, -20.0).seen == "often"  # state 40
    assert pred.predict(100.0, 30.0, -10.0).seen == "never"
    assert cli_main(["predict", str(tmp_path), "--y", "500", "--gap", "30", "--relvel", "-10",
                     "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["seen"] == "rarely" and out["visits"] == 10 and out["interval"] == 0.9
    lo, hi = out["intervals"]["p_brake"]
    assert 0 <= lo < hi <= 1
    assert cli_main(["predict", str(tmp_path), "--y", "100", "--gap", "30", "--relvel", "-10"]) == 0
    text = capsys.readouterr().out
    assert "never seen" in text and "90% interval" in text
    # a posterior without draws answers without intervals
    _run(tmp_path)
    assert predict(tmp_path, 500.0, 30.0, -10.0).intervals == {}
