"""The report: one self-contained HTML page with the thesis's figures, on a synthetic run folder."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from mergeirl import io
from mergeirl.cli import main as cli_main
from mergeirl.report import EXTERNAL_RESOURCE, report_run
from mergeirl.report.figures import row_scaled


def _images(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"', html)]


def test_row_scaled_maps_each_state_to_its_own_range():
    x = np.array([[1.0, 3.0, 2.0], [5.0, 5.0, 5.0], [-2.0, 0.0, -1.0]])
    r = row_scaled(x)
    assert np.allclose(r[0], [0.0, 1.0, 0.5])
    assert np.allclose(r[1], 0.5)
    assert np.allclose(r[2], [0.0, 1.0, 0.5])


def test_report_is_self_contained_with_every_figure(tmp_path, make_synthetic_run):
    make_synthetic_run(tmp_path)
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


def test_report_notes_what_is_missing(tmp_path, make_synthetic_run):
    make_synthetic_run(tmp_path, posterior=False, sections=False)
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "No posterior.npz" in html and "No evaluation.json" in html
    assert (tmp_path / "fig5_1_counts.png").exists()
    assert (tmp_path / "fig3_4_road_profile.png").exists()  # from trajectories, not sections.json
    assert not (tmp_path / "fig4_10_policies.png").exists()


def test_report_without_chains_says_so(tmp_path, make_synthetic_run):
    make_synthetic_run(tmp_path, chains=False)
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "no independent runs to compare" in html
    assert not (tmp_path / "mcmc_traces.png").exists()  # no chains, no traces
    # extra posteriors count as independent runs
    rng = np.random.default_rng(1)
    io.save_npz(tmp_path / "posterior_seed1.npz", policy=rng.dirichlet(np.ones(7), size=(3, 154)))
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    assert "no independent runs to compare" not in html and (tmp_path / "fig4_12_runs.png").exists()


def test_report_command(tmp_path, make_synthetic_run, capsys):
    make_synthetic_run(tmp_path)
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


def test_report_shows_rank_plots_models_side_by_side_and_scales(tmp_path, make_synthetic_run):
    make_synthetic_run(tmp_path)
    with np.load(tmp_path / "posterior.npz") as f:
        post = {k: f[k] for k in f.files}
    M, S, A = post["policy"].shape
    rng = np.random.default_rng(0)
    # four chains of three monitored entries; the second entry's chain 0 is stuck high
    trace = rng.normal(0.3, 0.01, size=(4, 50, 3))
    trace[0, :, 1] += 0.1
    post.update(policy_trace=trace, monitored=np.array([[0, 1, 0], [0, 1, 1], [1, 2, 3]]))
    io.save_npz(tmp_path / "posterior.npz", **post)
    for model in ("thesis", "structured"):
        pol = rng.dirichlet(np.ones(A), size=(M, S))
        io.save_npz(tmp_path / f"posterior_model-{model}.npz", policy=pol,
                    policy_mean=pol, reward_mean=np.log(pol), model=np.array(model))
    summary = io.read_json(tmp_path / "summary.json")
    summary["scales"] = {"values": {"sigma_V": 0.5, "tau_V": 0.01},
                         "log_sd": {"sigma_V": 0.2, "tau_V": 1.5}, "how": "given",
                         "anisotropy": {"value": 23.75, "log_sd": 0.15,
                                        "how": "empirical Bayes"}}
    io.write_json(tmp_path / "summary.json", summary)
    html = report_run(tmp_path, dpi=40, progress=False).read_text()
    for name in ("rank_plots", "models_policies", "models_rewards"):
        assert (tmp_path / f"{name}.png").exists(), name
        assert f"{name}.png" in html
    assert "Scales of the structured model" in html and "sigma_V" in html
    assert "anisotropy (gap / relvel)" in html and "23.75" in html and "given" in html
    # the per-model files are not mistaken for independent runs of Fig 4.12
    from mergeirl.report import _runs

    assert all(not label.startswith("model-") for label, _ in _runs(tmp_path, post))


def test_rank_entries_pick_the_worst_rhat():
    from mergeirl.report import _rank_entries

    rng = np.random.default_rng(1)
    trace = rng.normal(size=(4, 200, 8))
    trace[2, :, 5] += 3.0
    got = _rank_entries({"policy_trace": trace, "monitored": np.tile(np.arange(8)[:, None], 3)})
    assert got is not None
    sub, labels, rhat = got
    assert labels[0] == "section 5, state 5, action 5" and rhat[0] == max(rhat) > 1.3
    assert sub.shape == (4, 200, 6)
    assert _rank_entries({"policy_trace": trace[:1], "monitored": np.zeros((8, 3), int)}) is None


def test_the_unseen_cells_table_shows_each_models_monte_carlo_error():
    from mergeirl.report import _evaluation

    ev = {"unseen_cells": {"cells_removed": 3, "cells_visited": 30, "heldout_frames": 400,
                           "scores": {"structured": {"loglik": -1.2, "se": 0.01},
                                      "bc": {"loglik": -1.9, "se": 0.0}},
                           "mcse": {"scores": {"structured": 0.0023, "bc": 0.0}}}}
    html = _evaluation(ev)
    assert "Monte Carlo se" in html and "<td>0.0023</td>" in html
    # an evaluation.json written before the MCSE existed still renders
    del ev["unseen_cells"]["mcse"]
    assert "<td>structured</td><td>-1.2</td>" in _evaluation(ev)
