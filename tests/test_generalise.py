"""The models compared on the same held-out vehicles: cv, learning curve, unseen cells, calibration."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from mergeirl import evaluate as ev
from mergeirl import generalise as gen
from mergeirl.errors import InputError
from mergeirl.io import write_json


class _Fitter:
    """A stand-in for mergeirl.inference.fit: smoothed counts, with fake posterior draws."""

    def __init__(self):
        self.calls = []

    def __call__(self, method, N, n_traj, mdp, **options):
        self.calls.append({"method": method, "N": N, "options": options})
        p = ev.empirical_policy(N, 0.5)
        rng = np.random.default_rng(len(self.calls))
        # (2 chains, 20 draws): the policy, jittered
        noise = rng.gamma(200.0, size=(2, 20, *p.shape))
        draws = p * noise / (p * noise).sum(-1, keepdims=True)
        return SimpleNamespace(policy=p, policy_mean=p, policy_draws=draws,
                               summary=lambda: {"method": method, "diagnostics": {}})


@pytest.fixture()
def run(tmp_path, make_synthetic_run):
    made = make_synthetic_run(tmp_path, n_vehicles=60, frames=120)
    truth = tmp_path / "truth.json"
    write_json(truth, {"bounds": made["truth"]["bounds"], "policies": made["truth"]["policies"]})
    return tmp_path, truth, made


def test_comparison_blocks_follow_the_contract(run, monkeypatch):
    path, truth, made = run
    fitter = _Fitter()
    monkeypatch.setattr(ev, "_default_fitter", fitter)
    out = ev.evaluate_run(path, truth=truth, fraction=0.25, seed=1, progress=False, curve=True,
                          models="structured,smooth_bc,thesis,bc,bc_pooled,uniform")
    saved = json.loads((path / "evaluation.json").read_text())
    assert saved["heldout"] == pytest.approx(out["heldout"])
    cv = saved["cv"]
    assert cv["folds"] == 1
    assert set(cv["scores"]) == {"structured", "smooth_bc", "thesis", "bc", "bc_pooled",
                                 "uniform", "truth"}
    assert all(set(v) >= {"loglik", "se"} for v in cv["scores"].values())
    best = cv["best_baseline"]
    assert best in ("bc", "bc_pooled")
    assert all(v["vs"] == best for v in cv["paired"].values())
    # the data come from the truth: it beats uniform by many standard errors
    t, u = cv["scores"]["truth"], cv["scores"]["uniform"]
    assert t["loglik"] - u["loglik"] > 5 * cv["paired"]["uniform"]["se"]
    assert cv["scores"]["uniform"]["loglik"] == pytest.approx(-np.log(7))
    # the run's model (thesis, mcmc in summary.json) is refitted once, and the smooth_bc
    # entry is the structured model with its values switched off
    models = [c["options"].get("model") for c in fitter.calls]
    values = [c["options"].get("values", True) for c in fitter.calls]
    assert ("structured", False) in list(zip(models, values, strict=True))
    # learning curve: nested fractions, more vehicles, same held-out vehicles
    curve = saved["curve"]
    assert [row["fraction"] for row in curve] == list(gen.CURVE_FRACTIONS)
    n = [row["vehicles"] for row in curve]
    assert n == sorted(n) and n[-1] == saved["split"]["train_vehicles"]
    steps = {row["scores"]["bc"]["steps"] for row in curve}
    assert len(steps) == 1
    assert set(curve[0]["policy_error"]) >= {"structured", "bc", "uniform"}
    # the share of tuned bc's gap to the truth each model closes is the scores' ratio, with
    # a standard error over the held-out vehicles
    for row in curve:
        gc, sc = row["gap_closed"], row["scores"]
        assert gc["vs"] == "bc" and set(gc["scores"]) == set(sc) - {"bc", "truth"}
        gap = sc["truth"]["loglik"] - sc["bc"]["loglik"]
        for name, g in gc["scores"].items():
            want = (sc[name]["loglik"] - sc["bc"]["loglik"]) / gap if gap > 0 else np.nan
            assert g["share"] == pytest.approx(want, nan_ok=True)
        if gap > 0:
            assert gc["scores"]["uniform"]["se"] > 0
    # the full-data point reuses the main fits: the same scores
    assert curve[-1]["scores"]["bc"]["loglik"] == pytest.approx(cv["scores"]["bc"]["loglik"])
    # unseen cells: removed from training, so per-section cloning falls back to uniform there
    un = saved["unseen_cells"]
    assert un["cells_removed"] == round(0.1 * un["cells_visited"]) and un["heldout_frames"] > 0
    assert un["scores"]["bc"]["loglik"] < cv["scores"]["bc"]["loglik"]
    # the scores' Monte Carlo error: sampled models have one, counting has none
    mc = un["mcse"]
    assert mc["scores"]["bc"] == 0.0 and mc["scores"]["structured"] > 0
    assert mc["focus"]["bc"] == pytest.approx(mc["scores"]["structured"])
    # calibration: the sampled models' coverage and the structured model's LOO
    cal = saved["calibration"]
    assert cal["model"] == "structured" and cal["cells"] > 0
    assert 0 <= cal["coverage_50"] <= cal["coverage_90"] <= 1
    assert "loo" in cal["by_model"]["structured"]
    assert saved["config"]["models"][0] == "structured"


def test_k_fold_cross_validation_scores_every_vehicle_once(run, monkeypatch):
    path, truth, made = run
    monkeypatch.setattr(ev, "_default_fitter", _Fitter())
    out = ev.evaluate_run(path, progress=False, folds=3, models="bc,bc_pooled,uniform",
                          unseen=False, calibrate=False)
    cv = out["cv"]
    assert cv["folds"] == 3
    on = made["traj"][(made["traj"]["y"] >= 0) & (made["traj"]["y"] < 1200)]
    assert cv["scores"]["bc"]["steps"] == len(on)
    assert cv["scores"]["bc"]["vehicles"] == on["vehicle"].nunique()
    assert out["unseen_cells"] is None and out["calibration"] is None


def test_bad_model_names_are_refused(run):
    path, _, _ = run
    with pytest.raises(InputError, match="models"):
        ev.evaluate_run(path, progress=False, models="structured,nonsense")
    with pytest.raises(InputError, match="folds"):
        ev.evaluate_run(path, progress=False, folds=0)


def test_a_structured_run_is_refitted_with_its_settings_and_estimated_dispersion(run, monkeypatch):
    from mergeirl.inference.options import StructuredOptions

    path, truth, _ = run
    summary = json.loads((path / "summary.json").read_text())
    summary.update({"model": "structured", "method": "mcmc",
                    "settings": {"model": "structured", "seed": 2,
                                 **StructuredOptions(draws=50).to_dict()}})
    write_json(path / "summary.json", summary)
    fitter = _Fitter()
    monkeypatch.setattr(ev, "_default_fitter", fitter)
    out = ev.evaluate_run(path, progress=False, models="structured,smooth_bc,bc", unseen=False,
                          refit_draws=20, refit_chains=3)
    first = fitter.calls[0]["options"]
    # the run's own options (its record's "compare" among them) reach the refit, with the
    # overdispersion estimated on the training vehicles and evaluate's draws and chains
    assert first["model"] == "structured" and first["compare"] is True
    assert first["draws"] == 20 and first["phi"] >= 1.0 and first["seed"] == 2
    assert first["chains"] == 3 and first["warmup"] == 150  # warm-up: the run's own
    # the comparison's other sampled fits get the same NUTS overrides
    sbc = next(c["options"] for c in fitter.calls if c["options"].get("values") is False)
    assert (sbc["chains"], sbc["draws"]) == (3, 20)
    assert out["compare_nuts"] == {"chains": 3, "draws": 20}
    assert out["config"]["refit_chains"] == 3
    # the comparison's structured entry is the run's refit, not a second fit
    assert sum(c["options"].get("model") == "structured" and c["options"].get("values", True)
               for c in fitter.calls) == 2  # + pooled
    assert set(out["cv"]["scores"]) == {"structured", "smooth_bc", "bc"}
    assert out["fit_info"]["structured"]["dispersion"]["phi"] == first["phi"]


def test_nuts_overrides_keep_positive_entries_and_refuse_unknown_keys():
    assert gen.nuts_overrides({"chains": 2, "warmup": 0, "draws": 150}) == {"chains": 2,
                                                                            "draws": 150}
    assert gen.nuts_overrides(None) == {}
    with pytest.raises(ValueError, match="unknown"):
        gen.nuts_overrides({"steps": 3})
    # a likelihood-weighting entry takes none of them
    assert "chains" not in gen.irl_options("thesis_lw", {}, {"chains": 2})[2]
    assert gen.irl_options("smooth_bc", {}, {"chains": 2})[2] == {"values": False, "chains": 2}


def test_monte_carlo_error_uses_the_draws_whose_mean_was_scored():
    """A Rao-Blackwellised model's MCSE comes from ``mean_draws`` (the per-draw conditional
    means whose average is the scored policy), not from its posterior draws."""
    rng = np.random.default_rng(0)
    M, S, A = 1, 4, 3
    p = np.full((M, S, A), 1.0 / A)
    noise = rng.gamma(20.0, size=(2, 50, M, S, A))
    draws = p * noise / (p * noise).sum(-1, keepdims=True)
    b = np.array([[0.0, 100.0]])
    frames = pd.DataFrame({"y": np.full(30, 50.0), "state": rng.integers(0, S, 30),
                           "action": rng.integers(0, A, 30), "vehicle": np.arange(30) % 5,
                           "trajectory": np.arange(30) % 5})
    mdp = SimpleNamespace(n_states=S, n_actions=A)
    spread = gen.mcse_table({"m": gen.Fitted(p, b, draws)}, frames, mdp)["scores"]["m"]
    assert spread > 0
    flat = np.broadcast_to(p, draws.shape)  # every draw's conditional mean is the same
    table = gen.mcse_table({"m": gen.Fitted(p, b, draws, mean_draws=flat)}, frames, mdp)
    assert table["scores"]["m"] == 0.0


def test_what_is_held_out_follows_the_design_seed_not_the_fits_seed(run):
    """Refits with another seed score the same removed cells and curve subsets, so that
    their spread measures the fits' Monte Carlo error alone."""
    path, _, made = run
    from mergeirl.runfolder import load_mdp, load_trajectories
    from mergeirl.tasks import heldout_split

    traj, mdp = load_trajectories(path), load_mdp(path)
    b = np.array([[0.0, 600.0], [600.0, 1200.0]])
    train, test = heldout_split(traj, 0.25, 0)
    kw = {"fitter": _Fitter(), "settings": {}, "progress": False}
    un = {(s, d): gen.unseen_cells(train, test, mdp, b, ["bc"], seed=s, design_seed=d, **kw)
          for s, d in ((0, 0), (1, 0), (0, 1), (1, None))}
    assert un[(0, 0)]["removed"] == un[(1, 0)]["removed"]
    assert un[(0, 1)]["removed"] != un[(0, 0)]["removed"]
    assert un[(1, None)]["removed"] == un[(0, 1)]["removed"]  # None: the fits' seed
    def bc_score(seed: int, design: int) -> float:  # bc's score: a function of the subset
        row = gen.learning_curve(train, test, mdp, b, ["bc"], seed=seed, design_seed=design,
                                 fractions=(0.1,), **kw)[0]
        return row["scores"]["bc"]["loglik"]

    assert bc_score(5, 0) == bc_score(6, 0) != bc_score(5, 1)


@pytest.mark.slow
def test_the_thesis_fitted_in_a_second_process_gives_the_same_numbers(run):
    """fit_models with a side process: the thesis's NUTS fit runs there (its policy, draws
    and diagnostics identical to the in-process fit), the others here."""
    from mergeirl.inference.backends import SideProcess
    from mergeirl.runfolder import load_mdp, load_trajectories

    path, _, _ = run
    traj, mdp = load_trajectories(path), load_mdp(path)
    b = np.array([[0.0, 600.0], [600.0, 1200.0]])
    kw = {"fitter": ev._default_fitter, "settings": {"thesis": {"max_tree_depth": 3}},
          "seed": 3, "progress": False, "nuts": {"chains": 2, "warmup": 10, "draws": 15}}
    here = gen.fit_models(traj, mdp, b, ["thesis", "bc"], **kw)
    with SideProcess() as side:
        early = gen.submit_side(side, traj, mdp, b, ["thesis", "bc"], **kw)
        assert set(early) == {"thesis"}  # only the thesis's NUTS fits go there
        there = gen.fit_models(traj, mdp, b, ["thesis", "bc"], pending=early, **kw)
    assert list(there) == ["thesis", "bc"]
    for name in ("thesis", "bc"):
        assert np.array_equal(there[name].policy, here[name].policy)
    assert there["thesis"].draws.shape == (2, 15, 2, mdp.n_states, mdp.n_actions)
    assert np.array_equal(there["thesis"].draws, here["thesis"].draws)
    assert there["thesis"].info["diagnostics"] == here["thesis"].info["diagnostics"]


@pytest.mark.slow
def test_the_thesis_chains_draw_the_same_whatever_blas_threads_the_process_has(run):
    """The thesis's likelihood calls numpy inside every NUTS step; its chains hold BLAS to one
    thread, so that a process with two BLAS threads (this machine's) and one with one (a Dask
    worker's: its nanny sets OPENBLAS_NUM_THREADS=1) draw the same (without the limit the two
    differed within these 30 steps, and --workers 2 changed the demo's thesis fit)."""
    from threadpoolctl import threadpool_limits

    from mergeirl.inference import fit
    from mergeirl.runfolder import load_mdp, load_trajectories
    from mergeirl.tasks import task_counts

    path, _, _ = run
    traj, mdp = load_trajectories(path), load_mdp(path)
    N, n_traj = task_counts(traj, [[0.0, 600.0], [600.0, 1200.0]], mdp.n_states, mdp.n_actions)
    kw = {"method": "mcmc", "model": "thesis", "chains": 2, "warmup": 20, "draws": 10,
          "max_tree_depth": 3, "seed": 5, "compare": False, "progress": False}
    fits = []
    for threads in (2, 1):
        with threadpool_limits(limits=threads, user_api="blas"):
            fits.append(fit(N, n_traj, mdp, **kw))
    assert fits[0].policy_draws.shape[:2] == (2, 10)
    assert np.array_equal(fits[0].policy_draws, fits[1].policy_draws)
    assert np.array_equal(fits[0].policy, fits[1].policy)
