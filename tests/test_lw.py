"""Likelihood weighting: streamed statistics equal the batch formulas, determinism, resume, CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from scipy.special import logsumexp

from mergeirl import cli, solve
from mergeirl.dynamics import transition_model
from mergeirl.errors import InputError
from mergeirl.inference import checkpoint as ckpt
from mergeirl.inference import infer_run, lw
from mergeirl.inference.proposals import data_proposal, effective_counts
from mergeirl.inference.thesis import model
from mergeirl.io import save_npz, write_json, write_parquet
from mergeirl.runfolder import POSTERIOR_NPZ, SUMMARY_JSON, TRAJECTORY_COLUMNS
from mergeirl.statespace import StateSpace

REPO = Path(__file__).resolve().parents[1]


def small_statespace() -> StateSpace:
    """4 gap bins x 3 relvel bins = 12 states, 3 actions (brake, zero, accelerate)."""
    return StateSpace(np.array([0.0, 14.0, 28.0]), np.array([-5.0, 5.0]),
                      np.array([-0.6, 0.6]), gap_range=(-14.0, 42.0), relvel_range=(-15.0, 15.0),
                      accel_range=(-11.2, 11.2), name="small")


@pytest.fixture(scope="module")
def ss() -> StateSpace:
    return small_statespace()


@pytest.fixture(scope="module")
def T(ss: StateSpace) -> np.ndarray:
    return transition_model(ss, np.zeros(0), np.zeros(0), n_samples=400, seed=0)


def simulate(T: np.ndarray, n_traj: int, length: int, seed: int, c: float = 4.0
             ) -> pd.DataFrame:
    """Car-A-like trajectories from a softmax policy of a random reward, on the road 0-200 ft."""
    rng = np.random.default_rng(seed)
    S, A, _ = T.shape
    R = rng.dirichlet(np.full(A, 0.5), size=S)
    pi = solve.softmax_policy(solve.q_exact(T, R, 0.99), c)
    rows = []
    for t in range(n_traj):
        s = int(rng.integers(S))
        for k in range(length):
            a = int(rng.choice(A, p=pi[s]))
            rows.append((t, t, k, 200.0 * k / length, 40.0, 0.0, 0.0, 0.0, s, a))
            s = int(rng.choice(S, p=T[s, a]))
    return pd.DataFrame(rows, columns=list(TRAJECTORY_COLUMNS))


def counts(df: pd.DataFrame, S: int, A: int, bounds: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    from mergeirl.tasks import task_counts

    return task_counts(df, bounds, S, A)


@pytest.fixture(scope="module")
def data(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    df = simulate(T, 12, 30, seed=1)
    return counts(df, T.shape[0], T.shape[1], [[0.0, 100.0], [100.0, 200.0]])


def write_run(path: Path, ss: StateSpace, T: np.ndarray, df: pd.DataFrame,
              bounds: list[list[float]] | None) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    write_parquet(path / "trajectories.parquet", df)
    save_npz(path / "mdp.npz", T=T)
    write_json(path / "mdp.json", {"statespace": ss.to_dict(), "gamma": 0.99, "dt": 0.1})
    if bounds is not None:
        write_json(path / "sections.json", {"bounds": bounds})
    return path


def quiet_fit(*args, **kw):  # type: ignore[no-untyped-def]
    kw.setdefault("progress", False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", lw.LowESSWarning)
        return lw.fit(*args, **kw)


ARRAYS = ("reward_mean", "reward_sd", "c_mean", "c_sd", "alpha_mean", "policy", "policy_mean")


def same_numbers(a: lw.LWResult, b: lw.LWResult) -> None:
    for k in ARRAYS:
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    for k in ("ess", "max_weight", "log_evidence", "beta_mean"):
        assert getattr(a, k) == getattr(b, k), k
    for k in a.top:
        assert np.array_equal(a.top[k], b.top[k]), k


# ---------------------------------------------------------------------------------------------


def test_streamed_statistics_equal_the_batch_formulas(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    """Keep every sample (top_k = K): weights recomputed in numpy give the same means (Fig 4.4)."""
    N, n_traj = data
    K = 300
    r = quiet_fit(N, n_traj, T, samples=K, seed=5, block_size=64, top_k=K, threads=2, lazy=False)
    top = r.top
    assert sorted(top["index"].tolist()) == list(range(K))
    S, A = T.shape[0], T.shape[1]
    rho = top["reward"]
    assert np.allclose(rho.sum(-1), 1.0)
    Q = solve.q_exact_batch(T, rho.reshape(-1, S, A), 0.99).reshape(K, 2, S, A)
    ll = model.task_loglik(Q, top["c"], N, n_traj)  # divided by n_traj (Fig 4.5)
    lw_np = model.log_weight(ll)
    assert np.allclose(top["log_weight"], lw_np, rtol=1e-10, atol=1e-8)
    w = np.exp(lw_np - logsumexp(lw_np))
    assert np.allclose(r.reward_mean, np.einsum("k,kmsa->msa", w, rho), rtol=1e-9, atol=1e-13)
    assert np.allclose(r.c_mean, w @ top["c"], rtol=1e-9)
    assert np.allclose(r.alpha_mean, w @ top["alpha"], rtol=1e-9)
    assert r.beta_mean == pytest.approx(w @ top["beta"], rel=1e-9)
    pi = solve.softmax_policy(Q, top["c"])
    assert np.allclose(r.policy_mean, np.einsum("k,kmsa->msa", w, pi), rtol=1e-9, atol=1e-13)
    assert r.ess == pytest.approx(1.0 / np.sum(w ** 2), rel=1e-9)
    assert r.max_weight == pytest.approx(w.max(), rel=1e-9)
    assert r.log_evidence == pytest.approx(logsumexp(lw_np) - np.log(K), rel=1e-10)
    sd = np.sqrt(np.maximum(np.einsum("k,kmsa->msa", w, rho ** 2) - r.reward_mean ** 2, 0))
    assert np.allclose(r.reward_sd, sd, atol=1e-7)
    # the thesis's policy: softmax(mean c * Q(mean reward))
    Qm = solve.q_exact_batch(T, r.reward_mean, 0.99)
    assert np.allclose(r.policy, solve.softmax_policy(Qm, r.c_mean), atol=1e-12)


def laplace_c(Q: np.ndarray, N_eff: np.ndarray) -> tuple[float, float]:
    """numpy Newton for argmax_c sum N_eff log softmax(c Q) and minus the curvature there."""
    W = N_eff.sum(-1)
    keep = W > 0
    Qv, Nv, Wv = Q[keep], N_eff[keep], W[keep]
    g0 = float((Nv * Qv).sum())
    c = 1.0
    for _ in range(50):
        p = np.exp(c * Qv - (c * Qv).max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        mean = (p * Qv).sum(-1)
        var = np.maximum((p * Qv ** 2).sum(-1) - mean ** 2, 0)
        g, h = g0 - (Wv * mean).sum(), (Wv * var).sum()
        new = c + g / h
        new = max(0.5 * c, 1e-3) if new <= 1e-3 else (min(2 * c, 1e4) if new >= 1e4 else new)
        done = abs(new - c) <= 1e-8 * c
        c = new
        if done:
            break
    p = np.exp(c * Qv - (c * Qv).max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    mean = (p * Qv).sum(-1)
    return c, float((Wv * np.maximum((p * Qv ** 2).sum(-1) - mean ** 2, 0)).sum())


def test_data_proposal_weights_carry_the_density_ratio(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    """log w = log-likelihood + log p - log q, recomputed in numpy for every sample."""
    N, n_traj = data
    K = 120
    prior = model.Prior(eta_alpha=0.25)  # alpha ~ 4: log rho is exact from rho in numpy
    r = quiet_fit(N, n_traj, T, samples=K, seed=2, block_size=50, top_k=K, proposal="data",
                  prior=prior, threads=1)
    prop = data_proposal(N, n_traj)
    top = r.top
    S, A = T.shape[0], T.shape[1]
    rho = top["reward"]
    Q = solve.q_exact_batch(T, rho.reshape(-1, S, A), 0.99).reshape(K, 2, S, A)
    ll = model.log_weight(model.task_loglik(Q, top["c"], N, n_traj))
    N_eff = effective_counts(N, n_traj, True)
    log_ratio = np.zeros(K)
    for k in range(K):
        alpha = top["alpha"][k]
        for m in range(2):
            rows = prop.has_rows[m]
            lr = np.log(rho[k, m][rows])
            lp = model.log_dirichlet(lr, alpha[rows, None] * np.ones(A))
            lq = model.log_dirichlet(lr, alpha[rows, None] * prop.mult[m][rows])
            log_ratio[k] += (lp - lq).sum()
            chat, h = laplace_c(Q[k, m], N_eff[m])
            shape = max(chat ** 2 * h / prop.c_infl, 1.0)
            c, beta = top["c"][k, m], top["beta"][k]
            lpc = stats.expon.logpdf(c, scale=1 / beta)
            lqc = np.logaddexp(np.log(prop.c_mix) + lpc, np.log1p(-prop.c_mix)
                               + stats.gamma.logpdf(c, shape, scale=chat / shape))
            log_ratio[k] += lpc - lqc
    assert np.allclose(top["log_weight"], ll + log_ratio, rtol=1e-7, atol=1e-6)


def test_data_proposal_ratio_is_unbiased_without_likelihood(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    """With no likelihood, w = p / q: its mean is 1 and the means are the prior's."""
    N, n_traj = data
    A = T.shape[1]
    prop = data_proposal(N, n_traj)
    Tc = solve.SparseT.from_dense(T)
    job = lw.build_job(np.zeros_like(N), n_traj, Tc, samples=6000, seed=9, proposal=prop,
                       divide=True, prior=model.Prior(), block_size=1000, top_k=3, c_free=False)
    st = lw.run_job(job, threads=2)
    out = lw._finish(st, Tc, model.Prior(), False)
    assert abs(out["log_evidence"]) < 0.15  # log mean(p/q) ~ 0
    assert np.allclose(out["reward_mean"].mean(axis=-1), 1 / A)
    assert abs(out["reward_mean"].mean() - 1 / A) < 1e-12
    assert np.abs(out["reward_mean"] - 1 / A).max() < 0.12
    assert out["alpha_mean"].mean() == pytest.approx(0.1, rel=0.15)
    assert out["ess"] > 300


def test_no_data_gives_the_prior_exactly(T: np.ndarray) -> None:
    S, A = T.shape[0], T.shape[1]
    r = quiet_fit(np.zeros((1, S, A)), np.zeros(1, int), T, samples=4000, seed=1, block_size=500)
    assert r.ess == pytest.approx(4000.0, rel=1e-12)
    assert r.log_evidence == pytest.approx(0.0, abs=1e-12)
    assert r.max_weight == pytest.approx(1 / 4000, rel=1e-12)
    assert r.beta_mean == pytest.approx(0.2, rel=0.08)
    assert r.alpha_mean.mean() == pytest.approx(0.1, rel=0.05)
    assert np.abs(r.reward_mean - 1 / A).max() < 0.05
    assert r.warning is None


def test_same_numbers_whatever_batch_size_or_threads(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    kw = dict(samples=2600, seed=3, block_size=200)
    ref = quiet_fit(N, n_traj, T, threads=1, batch_blocks=1, **kw)
    for threads, batch in ((2, 1), (2, 4), (1, 13), (3, 2)):
        same_numbers(ref, quiet_fit(N, n_traj, T, threads=threads, batch_blocks=batch, **kw))
    for proposal in ("data",):
        a = quiet_fit(N, n_traj, T, threads=1, proposal=proposal, **kw)
        same_numbers(a, quiet_fit(N, n_traj, T, threads=2, batch_blocks=3, proposal=proposal,
                                  **kw))
    other = quiet_fit(N, n_traj, T, threads=2, **{**kw, "seed": 4})
    assert not np.array_equal(other.reward_mean, ref.reward_mean)


def test_lazy_evaluation_changes_no_number(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    """Samples whose weight is already exactly 0.0 skip their remaining solves: same numbers."""
    N, n_traj = data
    for divide in (True, False):
        kw = dict(samples=2000, seed=12, block_size=500, divide=divide, threads=2)
        lazy = quiet_fit(N, n_traj, T, **kw)
        full = quiet_fit(N, n_traj, T, lazy=False, **kw)
        same_numbers(lazy, full)
        assert full.n_lazy == 0
        if not divide:  # the full likelihood makes most weights negligible
            assert lazy.n_lazy > 200
        assert lazy.summary()["n_lazy"] == lazy.n_lazy


def test_same_numbers_on_dask_clusters(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    kw = dict(samples=1500, seed=8, block_size=200)
    ref = quiet_fit(N, n_traj, T, threads=1, **kw)
    r = quiet_fit(N, n_traj, T, workers=2, batch_blocks=2, **kw)
    same_numbers(ref, r)
    assert r.backend == "dask-local:2"
    # --scheduler ADDRESS: a cluster that is already running
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        r2 = quiet_fit(N, n_traj, T, scheduler=cluster.scheduler_address, batch_blocks=3, **kw)
    same_numbers(ref, r2)


class Stop(Exception):
    pass


def test_interrupt_and_resume_give_the_same_numbers(T: np.ndarray, data, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    kw = dict(samples=2400, seed=6, block_size=200, threads=2)
    ref = quiet_fit(N, n_traj, T, **kw)
    path = tmp_path / "ck.npz"

    def stop_at(k: int):  # type: ignore[no-untyped-def]
        def cb(done: int, total: int) -> None:
            assert total == 12
            if done == k:
                raise KeyboardInterrupt

        return cb

    with pytest.raises(KeyboardInterrupt):
        quiet_fit(N, n_traj, T, checkpoint=path, checkpoint_every=1e9, callback=stop_at(5), **kw)
    assert path.exists()
    chash = str(np.load(path)["config_hash"])
    blocks, _ = ckpt.load(path, chash)
    assert blocks == 5
    # interrupted again later, with periodic checkpoints (every block)
    with pytest.raises(Stop):
        def cb(done: int, total: int) -> None:
            if done == 9:
                raise Stop

        quiet_fit(N, n_traj, T, checkpoint=path, checkpoint_every=0.0, callback=cb, **kw)
    assert ckpt.load(path, chash)[0] == 9
    r = quiet_fit(N, n_traj, T, checkpoint=path, **kw)
    assert r.resumed_from_block == 9
    same_numbers(ref, r)
    assert not path.exists()  # removed at the end


def test_checkpoint_of_another_configuration_is_refused(T: np.ndarray, data, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    path = tmp_path / "ck.npz"
    kw = dict(samples=1200, block_size=200, threads=1)

    def cb(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        quiet_fit(N, n_traj, T, seed=1, checkpoint=path, callback=cb, **kw)
    with pytest.raises(InputError, match="--restart"):
        quiet_fit(N, n_traj, T, seed=2, checkpoint=path, **kw)
    with pytest.raises(InputError, match="--restart"):
        quiet_fit(N, n_traj, T, seed=1, checkpoint=path, divide=False, **kw)
    r = quiet_fit(N, n_traj, T, seed=2, checkpoint=path, restart=True, **kw)
    same_numbers(r, quiet_fit(N, n_traj, T, seed=2, **kw))
    path.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="cannot read checkpoint"):
        quiet_fit(N, n_traj, T, seed=2, checkpoint=path, **kw)


def test_sigterm_writes_the_checkpoint(T: np.ndarray, data, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    path = tmp_path / "ck.npz"
    before = signal.getsignal(signal.SIGTERM)

    def cb(done: int, total: int) -> None:
        if done == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    with lw.sigterm_as_interrupt(), pytest.raises(KeyboardInterrupt):
        quiet_fit(N, n_traj, T, samples=2000, seed=1, block_size=200, checkpoint=path,
                  checkpoint_every=1e9, callback=cb)
    assert ckpt.load(path, str(np.load(path)["config_hash"]))[0] == 3
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back


def test_no_nan_or_inf_with_huge_c_and_rewards_near_zero(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    """eta = 1e4: c ~ 1e4 (beta ~ 1e-4) and alpha ~ 1e-4 (reward entries ~ 0, underflowing)."""
    N, n_traj = data
    for proposal in ("prior", "data"):
        for divide in (True, False):
            r = quiet_fit(N, n_traj, T, samples=800, seed=4, block_size=200, proposal=proposal,
                          divide=divide, prior=model.Prior(eta_alpha=1e4, eta_beta=1e4))
            assert r.n_nonfinite == 0
            assert np.all(np.isfinite(r.top["log_weight"]))
            assert np.median(r.top["c"]) > 100 or proposal == "data"
            for k in ARRAYS:
                assert np.all(np.isfinite(getattr(r, k))), k
            for k in ("ess", "max_weight", "log_evidence", "beta_mean"):
                assert np.isfinite(getattr(r, k)), k
            assert np.allclose(r.policy.sum(-1), 1.0) and np.allclose(r.policy_mean.sum(-1), 1.0)
            assert np.allclose(r.reward_mean.sum(-1), 1.0)
    # the prior's own draws really are extreme
    ps = model.sample_prior(model.Prior(eta_alpha=1e4, eta_beta=1e4), np.random.default_rng(0),
                            2, 12, 3, 500)
    assert np.median(ps.c) > 1e3 and np.mean(ps.rho < 1e-300) > 0.3


def test_low_ess_warning_fires_on_degenerate_weights(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    with pytest.warns(lw.LowESSWarning, match="effective sample size"):
        r = lw.fit(10 * N, n_traj, T, samples=400, seed=0, divide=False, block_size=100,
                   progress=False)
    assert r.ess < lw.ESS_WARN
    assert "warning" in r.summary() and "proposal data" in r.summary()["warning"]


def test_c_free_policy_of_eq_5_2(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    r = quiet_fit(N, n_traj, T, samples=600, seed=1, block_size=200, c_free=True)
    Qm = solve.q_exact_batch(T, r.reward_mean, 0.99)
    assert np.allclose(r.policy, model.c_free_policy(Qm, r.reward_mean, 0.99), atol=1e-12)
    assert r.summary()["c_free"] is True
    # the c-free likelihood ignores c: with the same seed, the weights differ from softmax's
    r2 = quiet_fit(N, n_traj, T, samples=600, seed=1, block_size=200)
    assert not np.array_equal(r.top["log_weight"], r2.top["log_weight"])


def test_argument_checks(T: np.ndarray, data) -> None:  # type: ignore[no-untyped-def]
    N, n_traj = data
    tiny = quiet_fit(N, n_traj, T, samples=3, top_k=5)  # fewer samples than top slots
    assert np.all(np.diff(tiny.top["log_weight"]) <= 0)  # heaviest first
    assert sorted(tiny.top["index"].tolist()) == [0, 1, 2]
    json.dumps(tiny.summary(), allow_nan=False)
    for bad in ({"samples": 0}, {"samples": 10, "block_size": 0},
                {"samples": 10, "proposal": "magic"}, {"samples": 10, "top_k": 0}):
        with pytest.raises(InputError):
            lw.fit(N, n_traj, T, progress=False, **bad)
    with pytest.raises(InputError, match="shape"):
        lw.fit(N[:, :5], n_traj, T, samples=10, progress=False)
    with pytest.raises(InputError, match="n_traj"):
        lw.fit(N, np.array([0, 3]), T, samples=10, progress=False)


# --- run folder and command line ---------------------------------------------------------------

SUMMARY_KEYS = {"method", "samples", "seed", "ess", "max_weight", "log_evidence", "seconds",
                "samples_per_second", "proposal", "divide", "block_size", "bounds", "n_traj",
                "frames_per_task"}


def test_cli_writes_posterior_and_summary(ss: StateSpace, T: np.ndarray, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    df = simulate(T, 10, 30, seed=4)
    S, A = T.shape[0], T.shape[1]
    run = write_run(tmp_path / "whole", ss, T, df, bounds=None)  # whole road: one task
    rc = cli.main(["infer", str(run), "--method", "lw", "--samples", "700", "--seed", "3",
                   "--block-size", "128", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "effective sample size" in out and str(run / POSTERIOR_NPZ) in out
    with np.load(run / POSTERIOR_NPZ) as f:
        for k, shape in (("reward_mean", (1, S, A)), ("policy", (1, S, A)),
                         ("policy_mean", (1, S, A)), ("c_mean", (1,))):
            assert f[k].shape == shape, k
        assert np.allclose(f["policy"].sum(-1), 1.0)
        assert str(f["method"]) == "lw"
    summary = json.loads((run / SUMMARY_JSON).read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["method"] == "lw" and summary["samples"] == 700 and summary["seed"] == 3
    assert summary["divide"] is True and summary["proposal"] == "prior"
    assert summary["bounds"] == [[0.0, 1200.0]]
    assert not (run / lw.CHECKPOINT_NAME).exists()

    # with sections.json: one task per section; the data proposal; the full likelihood
    run2 = write_run(tmp_path / "sections", ss, T, df, bounds=[[0.0, 80.0], [80.0, 200.0]])
    rc = cli.main(["infer", str(run2), "--method", "lw", "--samples", "300", "--proposal", "data",
                   "--no-divide", "--eta-alpha", "2", "--no-progress"])
    assert rc == 0
    with np.load(run2 / POSTERIOR_NPZ) as f:
        assert f["policy"].shape == (2, S, A) and f["c_mean"].shape == (2,)
    s2 = json.loads((run2 / SUMMARY_JSON).read_text())
    assert s2["proposal"] == "data" and s2["divide"] is False and len(s2["n_traj"]) == 2
    assert s2["settings"]["proposal"] == "data" and s2["prior"]["eta_alpha"] == 2.0
    # the recorded options are fit's keywords: a later stage can refit with them
    again = quiet_fit(*counts(df, S, A, s2["bounds"]), T, **s2["settings"])
    with np.load(run2 / POSTERIOR_NPZ) as f:
        assert np.array_equal(again.policy, f["policy"])
    assert cli.main(["infer", str(run2), "--method", "lw", "--samples", "10", "--eta-beta", "-1",
                     "--no-progress"]) == 2


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["infer", str(tmp_path / "nope"), "--method", "lw"]) == 2
    err = capsys.readouterr().err
    assert "run folder not found" in err and len(err.strip().splitlines()) == 1
    # a bad value is refused before anything runs, naming the flag
    assert cli.main(["infer", str(tmp_path), "--method", "lw", "--samples", "0"]) == 2
    err = capsys.readouterr().err
    assert "--samples" in err and "at least 1" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_numbers(ss: StateSpace, T: np.ndarray,
                                                tmp_path: Path) -> None:
    """kill -9 mid-run, then rerun: the same posterior as an uninterrupted run."""
    df = simulate(T, 10, 30, seed=4)
    run = write_run(tmp_path / "a", ss, T, df, bounds=[[0.0, 100.0], [100.0, 200.0]])
    ref_run = tmp_path / "b"
    shutil.copytree(run, ref_run)
    K, B = 60_000, 1000
    args = [sys.executable, "-m", "mergeirl", "infer", str(run), "--method", "lw", "--samples",
            str(K), "--block-size", str(B), "--seed", "7", "--checkpoint-every", "0",
            "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ck = run / lw.CHECKPOINT_NAME
    deadline = time.monotonic() + 120
    blocks = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if ck.exists():
            try:
                blocks = int(np.load(ck)["blocks_done"])
            except Exception:  # being replaced
                blocks = 0
            if blocks >= 3:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.kill()
    proc.wait()
    assert ck.exists() and not (run / POSTERIOR_NPZ).exists()
    rc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr
    infer_run(ref_run, method="lw", samples=K, block_size=B, seed=7, progress=False)
    s = json.loads((run / SUMMARY_JSON).read_text())
    assert s["resumed_from_block"] >= 3
    with np.load(run / POSTERIOR_NPZ) as a, np.load(ref_run / POSTERIOR_NPZ) as b:
        for k in ("reward_mean", "policy", "policy_mean", "c_mean", "log_weights_top",
                  "log_evidence", "ess"):
            assert np.array_equal(a[k], b[k]), k


def test_low_ess_warning_is_given_once(ss: StateSpace, T: np.ndarray, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """infer_run warns Python callers once (no stderr copy); the command prints one line."""
    run = write_run(tmp_path / "whole", ss, T, simulate(T, 10, 30, seed=4), bounds=None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = infer_run(run, method="lw", samples=300, seed=0, divide=False,
                            block_size=100, progress=False)
    low = [w for w in caught if issubclass(w.category, lw.LowESSWarning)]
    assert summary["ess"] < lw.ESS_WARN and len(low) == 1
    assert capsys.readouterr().err.count("effective sample size") == 0
    rc = cli.main(["infer", str(run), "--method", "lw", "--samples", "300", "--seed", "0",
                   "--no-divide", "--block-size", "100", "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert err.count("effective sample size") == 1 and err.startswith("warning: ")
