"""Tests of the shared NUTS driver (mergeirl.inference.nuts), the rank-normalised
diagnostics (mergeirl.inference.diagnostics), the one infer stage and posterior.nc."""

from __future__ import annotations

import contextlib
import json

import numpy as np
import pytest

from helpers import blas_thread_counts
from mergeirl import cli
from mergeirl.errors import InputError
from mergeirl.inference import diagnostics as dg
from mergeirl.inference import nuts, resolve
from mergeirl.inference.options import InferOptions, MCMCOptions

# -- a model defined here, outside the package: the driver needs no edit for it --------------

def gaussian_build(data, options):
    """A Gaussian with known mean and sd per coordinate (a model module's ``build``)."""
    import jax.numpy as jnp

    mu, sd = jnp.asarray(data["mu"]), jnp.asarray(data["sd"])

    def potential(params):
        return 0.5 * jnp.sum(((params["x"] - mu) / sd) ** 2)

    def init(rng):
        return {"x": rng.normal(size=data["mu"].shape)}

    def derive(samples):
        x = np.asarray(samples["x"])
        return {"x": x, "scale": np.exp(x[:, :1])}

    return nuts.Density(potential=potential, init=init, derive=derive, scale_names=("scale",))


def _gaussian_draws(seed: int, chains: int = 2) -> nuts.Draws:
    data = {"mu": np.array([1.0, -2.0, 0.5]), "sd": np.array([0.5, 2.0, 1.0])}
    settings = nuts.NUTSSettings(chains=chains, warmup=200, draws=300, max_tree_depth=4)
    return nuts.sample(gaussian_build, data, None, settings, seed=seed, progress=False)


def test_driver_samples_any_model_reproducibly():
    a = _gaussian_draws(seed=4)
    b = _gaussian_draws(seed=4)
    c = _gaussian_draws(seed=5)
    assert a.values["x"].shape == (2, 300, 3)
    np.testing.assert_array_equal(a.values["x"], b.values["x"])
    assert not np.array_equal(a.values["x"], c.values["x"])
    x = a.values["x"].reshape(-1, 3)
    np.testing.assert_allclose(x.mean(axis=0), [1.0, -2.0, 0.5], atol=0.25)
    np.testing.assert_allclose(x.std(axis=0), [0.5, 2.0, 1.0], rtol=0.2)
    assert a.scale_names == ("scale",)
    for key in ("accept_prob", "diverging", "num_steps", "energy"):
        assert a.stats[key].shape == (2, 300)
    # the posterior mean is the mean of the per-chain means
    np.testing.assert_allclose(a.mean("x"), a.chain_means("x").mean(axis=0))
    stats = dg.sampler_stats(a.stats, a.settings.max_tree_depth)
    assert len(stats["ebfmi"]) == 2 and min(stats["ebfmi"]) > 0.3
    assert sum(stats["divergences"]) == 0


def test_driver_gives_the_same_chains_on_a_dask_cluster():
    pytest.importorskip("dask.distributed")
    data = {"mu": np.array([0.0, 1.0]), "sd": np.array([1.0, 0.3])}
    settings = nuts.NUTSSettings(chains=2, warmup=30, draws=20, max_tree_depth=3)
    here = nuts.sample(gaussian_build, data, None, settings, seed=2, progress=False)
    there = nuts.sample(gaussian_build, data, None, settings, seed=2, workers=2, progress=False)
    np.testing.assert_array_equal(here.values["x"], there.values["x"])


def test_chains_through_one_sampler_match_each_chain_on_its_own():
    # in-process, the chains run one after another through one compiled sampler; each must
    # get exactly the draws it gets when it runs alone (as on a Dask worker)
    data = {"mu": np.array([0.0, 1.0]), "sd": np.array([1.0, 0.3])}
    settings = nuts.NUTSSettings(chains=3, warmup=30, draws=20, max_tree_depth=3)
    together = nuts.sample(gaussian_build, data, None, settings, seed=4, progress=False)
    for c in range(3):
        alone = nuts.run_chain(c, build=gaussian_build, data=data, options=None,
                               settings=settings, seed=4)
        np.testing.assert_array_equal(together.values["x"][c], alone["values"]["x"])
        np.testing.assert_array_equal(together.stats["num_steps"][c], alone["stats"]["num_steps"])
    assert not np.array_equal(together.values["x"][0], together.values["x"][1])


_CACHE_SCRIPT = """
import sys, numpy as np
from mergeirl.inference import nuts
sys.path.insert(0, {tests!r})
from test_nuts import gaussian_build
data = {{"mu": np.array([0.0, 1.0]), "sd": np.array([1.0, 0.3])}}
st = nuts.NUTSSettings(chains=2, warmup=20, draws=10, max_tree_depth=3)
d = nuts.sample(gaussian_build, data, None, st, seed=5, progress=False)
print(nuts._CACHE_DIR[0] or ".")
print(repr(d.values["x"].ravel().tolist()))
"""


def test_compilation_cache_lasts_only_where_asked(tmp_path):
    # by default JAX's compilation cache lives in a temporary folder removed at exit;
    # MERGEIRL_JAX_CACHE keeps it (or turns it off); the draws are the same with no cache,
    # a cold one or a warm one
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = _CACHE_SCRIPT.format(tests=str(Path(__file__).parent))

    def run(env_extra):
        env = {**os.environ, **env_extra}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                             text=True, check=True).stdout.splitlines()
        return Path(out[-2]), out[-1]

    temp_dir, draws = run({"MERGEIRL_JAX_CACHE": ""})
    assert temp_dir.name.startswith("mergeirl-jax-") and not temp_dir.exists()
    off_dir, off = run({"MERGEIRL_JAX_CACHE": "off"})
    assert off_dir == Path("") and off == draws
    kept = tmp_path / "jax-cache"
    first_dir, cold = run({"MERGEIRL_JAX_CACHE": str(kept)})
    assert first_dir == kept and any(kept.iterdir())
    _, warm = run({"MERGEIRL_JAX_CACHE": str(kept)})
    assert cold == warm == draws


def test_rank_normalised_diagnostics_on_known_draws():
    rng = np.random.default_rng(0)
    good = rng.normal(size=(4, 500, 6))
    assert dg.rank_rhat(good).max() < 1.01
    assert dg.ess(good, "bulk").min() > 1000 and dg.ess(good, "tail").min() > 1000
    shifted = good.copy()
    shifted[0] += 2.0
    assert dg.rank_rhat(shifted).min() > 1.1
    # a strongly autocorrelated chain has few effective draws
    ar = np.zeros((4, 500, 1))
    for t in range(1, 500):
        ar[:, t] = 0.99 * ar[:, t - 1] + rng.normal(size=(4, 1))
    assert dg.ess(ar, "bulk")[0] < 150
    # constant quantities: agreeing chains are converged, disagreeing ones are not
    const = np.zeros((4, 50, 2))
    const[1, :, 1] = 1.0
    r = dg.rank_rhat(const)
    assert r[0] == 1.0 and r[1] > 1e3


@pytest.mark.parametrize("chains, draws", [(4, 1000), (2, 150), (3, 101), (1, 40), (2, 9),
                                           (4, 5)])
def test_vectorised_diagnostics_match_arviz(chains, draws):
    # the vectorised R-hat and ESS must give ArviZ's numbers, quantity by quantity: iid,
    # strongly and negatively autocorrelated, shifted, discrete (ties) and constant draws
    from arviz_stats.base import array_stats

    rng = np.random.default_rng(chains * 1000 + draws)
    k = 7
    x = rng.normal(size=(chains, draws, k))
    for t in range(1, draws):
        x[:, t, 1] = 0.95 * x[:, t - 1, 1] + rng.normal(size=chains)
        x[:, t, 2] = -0.7 * x[:, t - 1, 2] + rng.normal(size=chains)
    x[0, :, 3] += 1.5
    x[:, :, 4] = rng.integers(0, 3, size=(chains, draws))  # ties
    x[:, :, 5] = rng.exponential(size=(chains, draws)) ** 3  # heavy right tail
    x[:, :, 6] = 2.0  # constant
    q = np.moveaxis(x, 2, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ref_r = np.asarray(array_stats.rhat(q, chain_axis=-2, draw_axis=-1))
        ref_b = np.asarray(array_stats.ess(q, chain_axis=-2, draw_axis=-1, method="bulk"))
        ref_t = np.asarray(array_stats.ess(q, chain_axis=-2, draw_axis=-1, method="tail",
                                           prob=0.05))
    moves = np.arange(k) != 6
    r = dg.rank_rhat(x)
    if chains >= 2:
        np.testing.assert_allclose(r[moves], ref_r[moves], rtol=1e-10)
    else:
        assert np.isinf(r[moves]).all() and np.isnan(ref_r[moves]).all()
    assert r[6] == 1.0
    np.testing.assert_allclose(dg.ess(x, "bulk")[moves], ref_b[moves], rtol=1e-9)
    np.testing.assert_allclose(dg.ess(x, "tail")[moves], ref_t[moves], rtol=1e-9)
    assert dg.ess(x, "bulk")[6] == chains * draws


def test_diagnostics_of_quantities_with_nan():
    x = np.random.default_rng(2).normal(size=(2, 50, 2))
    x[1, 7, 0] = np.nan
    assert np.isinf(dg.rank_rhat(x)[0]) and dg.ess(x, "bulk")[0] == 0.0
    assert np.isfinite(dg.rank_rhat(x)[1]) and dg.ess(x, "bulk")[1] > 0
    with pytest.raises(ValueError, match="bulk or tail"):
        dg.ess(x, "mean")


def test_ebfmi_separates_random_walk_energy_from_independent_energy():
    rng = np.random.default_rng(1)
    independent = rng.normal(size=(2, 1000))
    walk = np.cumsum(rng.normal(size=(2, 1000)), axis=1)
    np.testing.assert_allclose(dg.ebfmi(independent), 2.0, rtol=0.15)
    assert dg.ebfmi(walk).max() < 0.1


def test_nuts_convergence_verdict_and_warning():
    draws = _gaussian_draws(seed=1, chains=4)
    d = dg.nuts_convergence(draws.values["x"], {"scale": draws.values["scale"]}, draws.stats, 4)
    for key in ("policy_rhat_max", "policy_ess_min", "policy_ess_tail_min", "scale_rhat_max",
                "scale_ess_min", "divergences", "ebfmi_min", "converged"):
        assert key in d
    assert d["monitored_entries"] == 3
    assert d["policy_rhat_max"] < 1.05 and d["ebfmi_min"] > 0.3
    assert d["converged"] == (d["policy_rhat_max"] <= 1.01 and d["policy_ess_min"] >= 400
                              and d["policy_ess_tail_min"] >= 400 and d["scale_rhat_max"] <= 1.01
                              and d["scale_ess_min"] >= 400 and d["divergence_share"] <= 0.001
                              and d["ebfmi_min"] >= 0.3)
    assert (dg.strict_warning(d) is None) == bool(d["converged"])
    stuck = draws.values["x"].copy()
    stuck[0] += 5
    bad = dg.nuts_convergence(stuck, {}, draws.stats, 4)
    assert bad["converged"] is False and "not converged" in dg.strict_warning(bad)


def test_resolve_routes_options_to_the_method_and_names_strays():
    opts = resolve(method="lw", samples=123, seed=4)
    assert opts.method == "lw" and opts.lw.samples == 123 and opts.seed == 4
    assert opts.mcmc == MCMCOptions()
    with pytest.raises(InputError, match="infer.mcmc.samples"):
        resolve(model="thesis", method="mcmc", samples=10)
    with pytest.raises(InputError, match="infer.structured.samples"):
        resolve(method="mcmc", samples=10)  # the default model's record
    with pytest.raises(InputError, match="infer.mcmc.draws"):
        resolve(model="thesis", draws=2)
    with pytest.raises(InputError, match="infer.model"):
        resolve(model="nonsense")
    # the record's defaults are the TOML defaults
    from mergeirl.config import defaults

    assert InferOptions.from_table(defaults()["infer"]) == InferOptions()


def test_infer_cli_refuses_a_flag_of_another_method(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    rc = cli.main(["infer", str(tmp_path / "run"), "--method", "mcmc", "--samples", "10"])
    err = capsys.readouterr().err
    assert rc == 2 and "--samples" in err and "lw" in err and len(err.strip().splitlines()) == 1
    rc = cli.main(["infer", str(tmp_path / "run"), "--draws", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "--draws" in err and "at least 4" in err
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == []


@pytest.mark.slow
def test_infer_run_writes_an_arviz_readable_posterior(run_dir):
    import xarray as xr

    from mergeirl.inference import infer_run

    # the logit chart: pure JAX, so the test's time is compilation, not host callbacks
    out = infer_run(run_dir, model="thesis", chains=2, warmup=30, draws=10, compare=False, progress=False,
                    seed=3, chart="logits", max_tree_depth=4)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["model"] == "thesis" and summary["method"] == "mcmc"
    assert summary["settings"]["draws"] == 10 and summary["settings"]["seed"] == 3
    assert out["posterior"].endswith("posterior.npz")
    tree = xr.open_datatree(run_dir / "posterior.nc", engine="h5netcdf")
    assert {"posterior", "sample_stats", "log_likelihood", "observed_data"} <= set(tree.children)
    post = tree["posterior"]
    assert post["policy"].shape[:2] == (2, 10)
    with np.load(run_dir / "posterior.npz") as npz:
        np.testing.assert_allclose(post["policy"].values.astype(np.float64).mean(axis=(0, 1)),
                                   npz["policy_mean"], atol=1e-6)
    ll = tree["log_likelihood"]["vehicle_loglik"].values
    frames = tree["observed_data"]["frames"].values
    assert ll.shape == (2, 10, frames.size) and np.all(ll <= 0)
    # per-vehicle log-likelihoods add up to the total under each draw's policy
    counts = tree["observed_data"]["counts"].values
    pol = post["policy"].values.astype(np.float64)
    total = np.einsum("sa,cdsa->cd", counts.reshape(-1, counts.shape[-1]),
                      np.log(pol.reshape(2, 10, -1, counts.shape[-1])))
    np.testing.assert_allclose(ll.sum(axis=2), total, rtol=1e-5)
    # a likelihood-weighting run replaces the sampler's file, which would no longer match
    infer_run(run_dir, method="lw", samples=200, progress=False)
    assert not (run_dir / "posterior.nc").exists()


@pytest.mark.slow
def test_structured_model_end_to_end_on_a_run_folder(run_dir):
    import xarray as xr

    from mergeirl.inference import infer_run

    # scales given (no empirical-Bayes search) and short trajectories: the test's time is
    # the run folder's round trip, not the benchmark's sampling
    infer_run(run_dir, model="structured", chains=2, warmup=60, draws=60, seed=5,
              max_tree_depth=5, progress=False,
              # the default (ordered) prior of 7 actions: sigma_V, tau_V, six (sigma_eta_d,
              # tau_eta_d) pairs, sigma_kappa, tau_kappa
              scale_values=(3.0, 3.0, 1.2, 0.5, 1.1, 1.7, 0.4, 1.7, 0.4, 1.5, 0.2, 1.3, 0.2,
                            0.6, 0.6, 0.35))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["model"] == "structured" and summary["method"] == "mcmc"
    assert summary["seed"] == 5 and summary["settings"]["model"] == "structured"
    d = summary["diagnostics"]
    for key in ("policy_rhat_max", "policy_ess_min", "policy_ess_tail_min", "scale_rhat_max",
                "scale_ess_min", "divergences", "ebfmi_min", "converged"):
        assert key in d, key
    assert d["monitored_entries"] > 0 and d["monitor_min_visits"] == 1
    assert summary["scales"]["values"]["tau_eta_2"] == 1.7 and summary["scales"]["how"] == "given"
    from mergeirl.inference.structured import scale_names

    assert list(summary["scales"]["values"]) == list(scale_names(6))
    # the grid's anisotropy is left to empirical Bayes (alone, the scales being given), and
    # the 1-4 section comparison reuses it instead of searching again
    rho = summary["scales"]["anisotropy"]
    assert rho["how"] == "empirical Bayes" and rho["value"] > 0 and rho["log_sd"] is not None
    assert summary["model_comparison"]["anisotropy"] == rho["value"]
    with np.load(run_dir / "posterior.npz") as f:
        assert str(f["model"]) == "structured"
        M, S, A = f["policy_mean"].shape
        assert f["policy_draws"].shape == (2, 60, M, S, A) == f["reward_draws"].shape
        np.testing.assert_allclose(f["policy_mean"].sum(axis=2), 1.0, atol=1e-6)
        # the mean is the draws' at visited cells; at unvisited ones it is Rao-Blackwellised
        # (the mean over conditional draws), the same posterior predictive within MC error
        vis = f["counts"].sum(axis=-1) > 0
        assert (~vis).any()
        mean_draws = f["policy_draws"].astype(np.float64).mean(axis=(0, 1))
        np.testing.assert_allclose(mean_draws[vis], f["policy_mean"][vis], atol=1e-5)
        assert np.max(np.abs(mean_draws - f["policy_mean"])[~vis]) > 1e-4
        assert np.max(np.abs(mean_draws - f["policy_mean"])[~vis]) < 0.2
        assert "policy_predictive_draws" not in f.files
        assert f["reward_mean"].shape == (M, S, A)
    assert (run_dir / "posterior_model-structured.npz").exists()
    tree = xr.open_datatree(run_dir / "posterior.nc", engine="h5netcdf")
    assert tree["log_likelihood"]["vehicle_loglik"].shape[:2] == (2, 60)
    assert "policy_predictive" not in tree["posterior"]
    assert tree.attrs["model"] == "structured"


def test_structured_bad_input_is_one_line_and_writes_nothing(run_dir, tmp_path, capsys):
    before = sorted(p.name for p in run_dir.iterdir())
    # a flag of another method, an unknown model
    for argv, word in ((["--model", "structured", "--samples", "5"], "--samples"),
                       (["--model", "nonsense"], "--model")):
        with pytest.raises(SystemExit) if word == "--model" else contextlib.nullcontext():
            rc = cli.main(["infer", str(run_dir), *argv])
            assert rc == 2
        err = capsys.readouterr().err
        assert word in err and len(err.strip().splitlines()) == 1
    # a run folder without sections.json
    (run_dir / "sections.json").rename(tmp_path / "sections.json")
    assert cli.main(["infer", str(run_dir), "--model", "structured", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "sections.json" in err and "mergeirl sections" in err
    (tmp_path / "sections.json").rename(run_dir / "sections.json")
    # and without the MDP
    (run_dir / "mdp.npz").rename(tmp_path / "mdp.npz")
    assert cli.main(["infer", str(run_dir), "--model", "structured", "--no-progress"]) == 2
    assert "mdp.npz" in capsys.readouterr().err
    (tmp_path / "mdp.npz").rename(run_dir / "mdp.npz")
    assert sorted(p.name for p in run_dir.iterdir()) == before
    # a config key that does not belong to the model
    from mergeirl.config import load_config

    bad = tmp_path / "bad.toml"
    bad.write_text('[infer]\nmodel = "structured"\n[infer.structured]\nsamples = 5\n')
    with pytest.raises(InputError, match="infer.structured.samples: unknown"):
        load_config(bad)



def test_only_the_thesis_nuts_runs_the_model_comparison():
    from mergeirl.inference import compare_options

    assert compare_options(resolve(model="thesis")) is not None
    assert compare_options(resolve()) is None  # the structured model compares at its mode
    cheap = compare_options(resolve(model="thesis", chains=3, draws=50))
    assert cheap.mcmc.chains == 1 and cheap.mcmc.draws == 30 and not cheap.mcmc.compare
    assert compare_options(resolve(method="lw")) is None
    assert compare_options(resolve(compare=False)) is None
    assert compare_options(resolve(model="structured")) is None


def _blas_threads() -> int:
    return max(blas_thread_counts())


def blas_build(data, options):
    """A Gaussian whose derive records how many threads BLAS may use while the chain runs."""
    density = gaussian_build(data, options)

    def derive(samples):
        out = density.derive(samples)
        return {**out, "blas_threads": np.full(len(out["x"]), _blas_threads())}

    return nuts.Density(potential=density.potential, init=density.init, derive=derive,
                        scale_names=density.scale_names)


def test_chains_run_with_one_blas_thread_and_give_the_threads_back():
    from threadpoolctl import threadpool_limits

    data = {"mu": np.array([0.0, 1.0]), "sd": np.array([1.0, 0.3])}
    settings = nuts.NUTSSettings(chains=2, warmup=10, draws=5, max_tree_depth=2)
    with threadpool_limits(limits=2, user_api="blas"):  # as on a machine with two cores
        before = _blas_threads()
        d = nuts.sample(blas_build, data, None, settings, seed=1, progress=False)
        after = _blas_threads()
    assert nuts.CHAIN_BLAS_THREADS == 1
    assert np.all(d.values["blas_threads"] == 1)
    assert after == before
