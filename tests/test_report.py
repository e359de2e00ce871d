"""The report: one self-contained HTML page with the thesis's figures, on a synthetic run folder."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mergeirl import io
from mergeirl.cli import main as cli_main
from mergeirl.report import EXTERNAL_RESOURCE, report_run
from mergeirl.report.figures import row_scaled
from mergeirl.statespace import thesis

BOUNDS = [[0.0, 440.0], [440.0, 840.0], [840.0, 1200.0]]


def synthetic_run(path: Path, *, seed: int = 0, n_vehicles: int = 40, frames: int = 120,
                  chains: bool = True, posterior: bool = True, sections: bool = True) -> dict:
    """A valid run folder of random arrays: trajectories sampled from known per-section
    policies (returned as ``truth``), a random transition model, a posterior and summaries."""
    rng = np.random.default_rng(seed)
    ss = thesis()
    S, A, M = ss.n_states, ss.n_actions, len(BOUNDS)
    b = np.array(BOUNDS)
    true_pol = rng.dirichlet(np.full(A, 0.5), size=(M, S))
    rows = []
    for v in range(n_vehicles):
        y = rng.uniform(-30, 300) + np.cumsum(rng.uniform(3, 9, size=frames))
        s = rng.integers(0, S)
        for f in range(frames):
            s = int(np.clip(s + rng.integers(-1, 2) * rng.choice([1, 11]), 0, S - 1))
            m = int(np.searchsorted(b[:, 1], y[f], side="right"))
            pol = true_pol[min(m, M - 1)] if 0 <= y[f] < 1200 else np.full((S, A), 1 / A)
            a = int(rng.choice(A, p=pol[s]))
            rows.append((v, v * 10, f, y[f], 40 + rng.normal(), 30.0, 0.0, float(ss.action_center(a)), s, a))
    traj = pd.DataFrame(rows, columns=["vehicle", "trajectory", "frame", "y", "vel", "gap", "relvel",
                                       "accel", "state", "action"])
    io.write_parquet(path / "trajectories.parquet", traj)
    T = rng.random((S, A, S)) ** 8
    T /= T.sum(axis=-1, keepdims=True)
    io.save_npz(path / "mdp.npz", T=T)
    io.write_json(path / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99})
    if sections:
        yy = np.arange(0, 1200, 2.5) + 1.25
        io.write_json(path / "sections.json", {
            "method": "splitmerge", "bounds": BOUNDS,
            "raw_bounds": [[0, 67.5], [67.5, 440], [440, 840], [840, 1200]],
            "support": [1000, 1200, 900], "scores": {},
            "road_profile": {"y": yy.tolist(), "vel": (40 - yy / 100).tolist(),
                             "accel": np.sin(yy / 50).tolist(), "frames": np.ones_like(yy).tolist()},
            "config": {"epsilon": 0.2}})
    if posterior:
        reward = rng.dirichlet(np.ones(A), size=(M, S))
        post = {"reward_mean": reward, "policy": true_pol, "policy_mean": true_pol,
                "c_mean": np.ones(M), "bounds": b}
        if chains:
            post["policy_chains"] = rng.dirichlet(np.ones(A), size=(4, M, S))
            post["c_trace"] = rng.gamma(5.0, size=(4, 30, M))
            post["face_trace"] = rng.poisson(500, size=(4, 30, M)).astype(float)
        io.save_npz(path / "posterior.npz", **post)
        io.write_json(path / "summary.json", {
            "method": "mcmc", "samples": 1600, "seed": 0, "ess": 350.0, "max_weight": None,
            "log_evidence": None, "seconds": 12.0, "samples_per_second": 133.0,
            "diagnostics": {"policy_rhat_max": 1.01, "policy_ess_min": 350.0,
                            "c_rhat": [1.0, 1.0, 1.0], "c_ess": [400, 410, 390]},
            "model_comparison": {"scores": {"1": -2.1, "3": -1.9}, "preferred": "3",
                                 "score": "heldout log-lik per step"}})
    return {"traj": traj, "truth": {"bounds": b, "policies": true_pol}, "T": T, "statespace": ss}


def _images(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"', html)]


def test_row_scaled_maps_each_state_to_its_own_range():
    x = np.array([[1.0, 3.0, 2.0], [5.0, 5.0, 5.0], [-2.0, 0.0, -1.0]])
    r = row_scaled(x)
    assert np.allclose(r[0], [0.0, 1.0, 0.5])
    assert np.allclose(r[1], 0.5)
    assert np.allclose(r[2], [0.0, 1.0, 0.5])


def test_report_is_self_contained_with_every_figure(tmp_path):
    synthetic_run(tmp_path)
    io.write_json(tmp_path / "evaluation.json", {
        "heldout": {"model": -1.5, "uniform": -1.9459, "empirical": -1.6, "pooled": -1.7, "truth": -1.49},
        "accuracy": {"model": 0.4}, "steps": {"model": 900},
        "truth": {"policy_error": {"model": 0.12}, "bound_error_ft": 5.0, "count_difference": 0},
        "split": {"fraction": 0.2, "seed": 0, "train_vehicles": 32, "test_vehicles": 8}})
    out = report_run(tmp_path, dpi=40, progress=False)
    assert out == tmp_path / "report.html"
    html = out.read_text()
    assert not EXTERNAL_RESOURCE.search(html)
    for name in ("fig3_4_road_profile", "fig4_8_rewards", "fig4_10_policies", "fig4_11_merge_policy",
                 "fig4_12_runs", "fig5_1_counts", "mcmc_traces"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    images = _images(html)
    beside = {p.read_bytes() for p in tmp_path.glob("*.png")}
    assert len(images) == len(beside) >= 8
    assert set(images) == beside  # the page embeds exactly the PNGs saved beside it
    # tables: Table 3.1 has the raw sections, 3.2 the final ones, the evaluation its numbers
    assert "Table 3.1" in html and "67.5" in html and "Table 3.2" in html
    assert "policy_rhat_max" in html and "-1.946" in html and "Model comparison" in html


def test_external_resource_pattern_catches_links():
    assert EXTERNAL_RESOURCE.search('<img src="https://x.org/a.png">')
    assert EXTERNAL_RESOURCE.search("<link href='//cdn.example/x.css'>")
    assert EXTERNAL_RESOURCE.search("background: url(http://x/y.png)")
    assert not EXTERNAL_RESOURCE.search('<a href="#sections">')
    assert not EXTERNAL_RESOURCE.search('<img src="data:image/png;base64,AAAA">')


def test_report_notes_what_is_missing(tmp_path):
    synthetic_run(tmp_path, posterior=False, sections=False)
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "No posterior.npz" in html and "No evaluation.json" in html
    assert (tmp_path / "fig5_1_counts.png").exists()
    assert (tmp_path / "fig3_4_road_profile.png").exists()  # from trajectories, not sections.json
    assert not (tmp_path / "fig4_10_policies.png").exists()


def test_report_without_chains_says_so(tmp_path):
    synthetic_run(tmp_path, chains=False)
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "no independent runs to compare" in html
    assert not (tmp_path / "mcmc_traces.png").exists()  # no chains, no traces
    # extra posteriors count as independent runs
    rng = np.random.default_rng(1)
    io.save_npz(tmp_path / "posterior_seed1.npz", policy=rng.dirichlet(np.ones(7), size=(3, 154)))
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "no independent runs to compare" not in html and (tmp_path / "fig4_12_runs.png").exists()


def test_report_command(tmp_path, capsys):
    synthetic_run(tmp_path)
    assert cli_main(["report", str(tmp_path), "--dpi", "40", "--quiet"]) == 0
    assert str(tmp_path / "report.html") in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["report"], ["report", "/no/such/run"], ["report", "RUN", "--dpi", "0"]])
def test_report_command_bad_arguments(tmp_path, capsys, argv):
    argv = [str(tmp_path) if a == "RUN" else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(cli_main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error" in err
