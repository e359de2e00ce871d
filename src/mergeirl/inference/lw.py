"""Likelihood weighting for the multitask IRL model (thesis Figs 4.4-4.6), streamed.

Fig 4.4 keeps all K samples (500,000 x 3 x 154 x 7 floats, about 13 GB) and normalises the
weights at the end.  Here the K samples are cut into fixed blocks of ``block_size``; block b
draws its randomness from ``numpy.random.SeedSequence(seed, spawn_key=(b,))`` (the b-th child
of ``SeedSequence(seed).spawn``) and returns sufficient statistics with its own log-sum-exp
shift: the largest log weight, ``sum exp(lw - max)`` and its square, the weighted sums of
rho, rho^2, pi, c, c^2, beta, alpha, and its few heaviest samples.  Blocks are folded into
the running total strictly in block order, so memory does not grow with K and the numbers
are bit-identical whatever the batch size, thread count or Dask cluster.

One sample (Fig 4.5, WeightedMCSample), drawn in a compiled kernel:
beta ~ Exp(eta_beta); alpha[s] ~ Exp(eta_alpha); per task c_m ~ Exp(beta) and
rho_m[s, :] ~ Dir(alpha[s] 1) (gammas in log space: exact for tiny alpha); Q_m exact by
policy iteration (:mod:`mergeirl.solve`; the thesis's value iteration agrees within its
eps); log w = sum_m sum_{s,a} N_m[s,a] log softmax(c_m Q_m)(a|s) / n_traj_m (the division is
Fig 4.5's, optional).  With the ``data`` proposal (:mod:`.proposals`, the thesis's Ch. 5
"implicit sampling") the replaced parts add ``log p - log q`` to log w.  With the prior
proposal the tasks are evaluated lazily, the most informative first: a sample whose partial
log weight is already 750 below the block's running maximum (and below its lightest kept
sample) has weight exactly 0.0 in double precision whatever its other tasks give
(log-likelihoods are <= 0), so they are not solved; every number is the same as with
``lazy=False`` (tests/test_lw.py).

Outputs (Fig 4.4): the weighted means of rho_m and c_m, the thesis's policy
``softmax(mean c_m Q(mean rho_m))``, and the posterior mean policy E[pi_m]; diagnostics:
Kish's effective sample size ``(sum w)^2 / sum w^2``, the largest normalised weight, the
log marginal likelihood estimate ``log mean w`` and the heaviest samples.
"""

from __future__ import annotations

import functools
import math
import signal
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.inference import checkpoint as ckpt
from mergeirl.inference.backends import available_cores, backend_name, map_blocks
from mergeirl.inference.lw_kernel import OUTPUTS, lw_block
from mergeirl.inference.options import PROPOSALS
from mergeirl.inference.proposals import Proposal, make_proposal
from mergeirl.inference.thesis.model import Prior, log_c_free_policy
from mergeirl.mdp import MDP
from mergeirl.solve import SparseT, q_exact_batch, softmax_policy

KERNEL_VERSION = 1  # bump when the kernel's numbers change (invalidates checkpoints)
DEFAULT_BLOCK = 1024
DEFAULT_TOP = 5
ESS_WARN = 10.0  # warn when the effective sample size is below this
CHECKPOINT_NAME = "lw_checkpoint.npz"
CHECKPOINT_EVERY = 10.0  # seconds between periodic checkpoints


class LowESSWarning(UserWarning):
    """The effective sample size is so small that the posterior means rest on a few samples."""


# --------------------------------------------------------------------------------------------
# sufficient statistics and their fold


@dataclass
class Stats:
    """Sufficient statistics of a set of samples, sums relative to ``exp(max_lw)``."""

    n: int
    n_bad: int
    n_lazy: int
    max_lw: float
    s1: float
    s2: float
    w_rho: np.ndarray
    w_rho2: np.ndarray
    w_pi: np.ndarray
    w_c: np.ndarray
    w_c2: np.ndarray
    w_beta: float
    w_alpha: np.ndarray
    top_lw: np.ndarray
    top_idx: np.ndarray
    top_c: np.ndarray
    top_beta: np.ndarray
    top_alpha: np.ndarray
    top_rho: np.ndarray

    COUNTS = ("n", "n_bad", "n_lazy")
    SCALARS = ("max_lw", "s1", "s2", "w_beta")
    # weighted sums, rescaled when the running maximum moves (s2 by its square)
    SUMS = ("s1", "w_rho", "w_rho2", "w_pi", "w_c", "w_c2", "w_beta", "w_alpha")
    TOP = ("top_c", "top_beta", "top_alpha", "top_rho")

    @classmethod
    def empty(cls, M: int, S: int, A: int, top_k: int) -> Stats:
        z = np.zeros
        return cls(0, 0, 0, -np.inf, 0.0, 0.0, z((M, S, A)), z((M, S, A)), z((M, S, A)), z(M),
                   z(M), 0.0, z(S), np.full(top_k, -np.inf), np.full(top_k, -1, np.int64),
                   z((top_k, M)), z(top_k), z((top_k, S)), z((top_k, M, S, A)))

    def to_state(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray]) -> Stats:
        kw: dict[str, Any] = {}
        for k in cls.__dataclass_fields__:
            v = np.array(state[k])
            kw[k] = int(v) if k in cls.COUNTS else float(v) if k in cls.SCALARS else v
        return cls(**kw)


def _sort_top(lw: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """Positions of the k heaviest, by weight then by sample index (empty slots last)."""
    key_idx = np.where(idx < 0, np.iinfo(np.int64).max, idx)
    order = np.lexsort((key_idx, -lw))
    return order[:k]


def fold(a: Stats, b: Stats) -> Stats:
    """The statistics of the union of two disjoint sets of samples (a first, then b)."""
    m = max(a.max_lw, b.max_lw)
    fa = math.exp(a.max_lw - m) if a.s1 > 0 else 0.0
    fb = math.exp(b.max_lw - m) if b.s1 > 0 else 0.0
    k = a.top_lw.size
    lw = np.concatenate([a.top_lw, b.top_lw])
    idx = np.concatenate([a.top_idx, b.top_idx])
    sel = _sort_top(lw, idx, k)
    sums = {k: fa * getattr(a, k) + fb * getattr(b, k) for k in Stats.SUMS}
    return Stats(
        **{k: getattr(a, k) + getattr(b, k) for k in Stats.COUNTS},
        max_lw=m if (a.s1 > 0 or b.s1 > 0) else -np.inf,
        s2=fa * fa * a.s2 + fb * fb * b.s2, **sums, top_lw=lw[sel], top_idx=idx[sel],
        **{k: np.concatenate([getattr(a, k), getattr(b, k)])[sel] for k in Stats.TOP})


# --------------------------------------------------------------------------------------------
# one block, as a picklable job


@dataclass(frozen=True)
class Job:
    """Everything a block needs (picklable: plain values and numpy arrays)."""

    seed: int
    samples: int
    block_size: int
    top_k: int
    prior: Prior
    tk: tuple[np.ndarray, ...]
    lu_nnz: int
    obs_ptr: np.ndarray
    obs_s: np.ndarray
    obs_a: np.ndarray
    obs_w: np.ndarray
    ost_ptr: np.ndarray
    ost_s: np.ndarray
    ost_w: np.ndarray
    proposal: Proposal
    c_free: bool
    order: np.ndarray  # task evaluation order (prior proposal): most informative first
    lazy: bool = True  # skip the solves of samples whose weight is already exactly 0

    @property
    def n_blocks(self) -> int:
        return -(-self.samples // self.block_size)

    def block_range(self, b: int) -> tuple[int, int]:
        lo = b * self.block_size
        return lo, min(lo + self.block_size, self.samples)


def block_rng(seed: int, b: int) -> np.random.Generator:
    """Block b's generator: PCG64 of ``SeedSequence(seed, spawn_key=(b,))`` (= spawn()[b])."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(b,))))


def run_block(job: Job, b: int) -> Stats:
    """The statistics of block b (depends only on the job and b)."""
    lo, hi = job.block_range(b)
    p = job.proposal
    out = lw_block(block_rng(job.seed, b), hi - lo, lo, job.prior.eta_alpha, job.prior.eta_beta,
                    job.prior.gamma, job.tk, job.lu_nnz, job.obs_ptr, job.obs_s, job.obs_a,
                    job.obs_w, job.ost_ptr, job.ost_s, job.ost_w, not p.is_prior, p.mult, p.add,
                    p.has_rows, p.row_mix, p.c_cond, p.c_mix, p.c_infl, job.c_free, job.top_k,
                    job.order, job.lazy)
    st = dict(zip(OUTPUTS, out, strict=True))
    sel = _sort_top(st["top_lw"], st["top_idx"], job.top_k)
    for k in ("top_lw", "top_idx", *Stats.TOP):
        st[k] = st[k][sel]
    for k in ("n_bad", "n_lazy"):
        st[k] = int(st[k])
    for k in Stats.SCALARS:
        st[k] = float(st[k])
    return Stats(n=hi - lo, **st)


def run_batch(i: int, *, job: Job, first: int, per: int) -> list[Stats]:
    """Blocks ``first + i per, ...`` (at most ``per``, not past the last block), in order."""
    lo = first + i * per
    return [run_block(job, b) for b in range(lo, min(lo + per, job.n_blocks))]


# --------------------------------------------------------------------------------------------
# result


@dataclass(frozen=True)
class LWResult:
    """Posterior summaries (tasks x states x actions unless noted) and diagnostics."""

    reward_mean: np.ndarray
    reward_sd: np.ndarray
    c_mean: np.ndarray  # (M,)
    c_sd: np.ndarray  # (M,)
    beta_mean: float
    alpha_mean: np.ndarray  # (S,)
    policy: np.ndarray  # softmax(mean c Q(mean reward)) (Fig 4.4), or Eq 5.2 when c_free
    policy_mean: np.ndarray  # E[pi]
    q_of_mean: np.ndarray  # Q(mean reward)
    ess: float
    max_weight: float
    log_evidence: float
    top: dict[str, np.ndarray]  # heaviest samples: log_weight, index, c, beta, alpha, reward
    samples: int
    seed: int
    proposal: dict[str, Any]
    divide: bool
    c_free: bool
    block_size: int
    prior: Prior
    n_nonfinite: int
    n_lazy: int  # samples whose remaining tasks were not solved (weight exactly 0)
    seconds: float
    samples_per_second: float
    resumed_from_block: int
    backend: str
    warning: str | None = None
    n_traj: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    extra: dict[str, Any] = field(default_factory=dict)

    model = "thesis"
    method = "lw"

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": self.model,
            "method": self.method,
            "samples": int(self.samples),
            "seed": int(self.seed),
            "ess": float(self.ess),
            "max_weight": float(self.max_weight),
            "log_evidence": float(self.log_evidence),
            "seconds": float(self.seconds),
            "samples_per_second": float(self.samples_per_second),
            "proposal": self.proposal["kind"],
            "proposal_options": self.proposal,
            "divide": bool(self.divide),
            "c_free": bool(self.c_free),
            "block_size": int(self.block_size),
            "prior": self.prior.to_dict(),
            "c_mean": self.c_mean.tolist(),
            "beta_mean": float(self.beta_mean),
            "n_nonfinite": int(self.n_nonfinite),
            "n_lazy": int(self.n_lazy),
            "resumed_from_block": int(self.resumed_from_block),
            "backend": self.backend,
            "top_log_weights": self.top["log_weight"].tolist(),
            "top_indices": self.top["index"].tolist(),
            "settings": {"samples": int(self.samples), "seed": int(self.seed),
                         "proposal": self.proposal["kind"], "divide": bool(self.divide),
                         "c_free": bool(self.c_free), "block_size": int(self.block_size),
                         "eta_alpha": self.prior.eta_alpha, "eta_beta": self.prior.eta_beta},
            **self.extra,
        }
        if self.warning:
            out["warning"] = self.warning
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``posterior.npz``."""
        return {"reward_mean": self.reward_mean, "reward_sd": self.reward_sd,
                "policy": self.policy, "policy_mean": self.policy_mean, "c_mean": self.c_mean,
                "c_sd": self.c_sd, "alpha_mean": self.alpha_mean,
                "beta_mean": np.array(self.beta_mean), "q_of_mean": self.q_of_mean,
                "n_traj": self.n_traj,
                "log_weights_top": self.top["log_weight"], "top_index": self.top["index"],
                "top_c": self.top["c"], "top_beta": self.top["beta"],
                "top_reward": self.top["reward"], "ess": np.array(self.ess),
                "max_weight": np.array(self.max_weight),
                "log_evidence": np.array(self.log_evidence), "seed": np.array(self.seed),
                "samples": np.array(self.samples)}


def _finish(st: Stats, T: SparseT, prior: Prior, c_free: bool) -> dict[str, Any]:
    if st.s1 <= 0.0:
        raise RuntimeError("likelihood weighting: no sample has a finite weight")
    s1 = st.s1
    keep = st.top_idx >= 0  # fewer samples than top_k leave empty slots
    reward_mean = st.w_rho / s1
    c_mean = st.w_c / s1
    Q = q_exact_batch(T, reward_mean, prior.gamma)
    if c_free:
        policy = np.exp(log_c_free_policy(Q, reward_mean, prior.gamma))
    else:
        policy = softmax_policy(Q, c_mean)
    return {
        "reward_mean": reward_mean,
        "reward_sd": np.sqrt(np.maximum(st.w_rho2 / s1 - reward_mean ** 2, 0.0)),
        "c_mean": c_mean,
        "c_sd": np.sqrt(np.maximum(st.w_c2 / s1 - c_mean ** 2, 0.0)),
        "beta_mean": st.w_beta / s1,
        "alpha_mean": st.w_alpha / s1,
        "policy": policy,
        "policy_mean": st.w_pi / s1,
        "q_of_mean": Q,
        "ess": s1 * s1 / st.s2,
        "max_weight": 1.0 / s1,
        "log_evidence": st.max_lw + math.log(s1) - math.log(st.n),
        "top": {"log_weight": st.top_lw[keep], "index": st.top_idx[keep], "c": st.top_c[keep],
                "beta": st.top_beta[keep], "alpha": st.top_alpha[keep],
                "reward": st.top_rho[keep]},
    }


def ess_warning(ess: float, samples: int, max_weight: float, proposal: str = "prior"
                ) -> str | None:
    """The warning text when the effective sample size is below :data:`ESS_WARN`."""
    if ess >= ESS_WARN:
        return None
    hint = ("try --proposal data, more samples, or --method mcmc" if proposal == "prior"
            else "try more samples or --method mcmc")
    return (f"likelihood weighting: effective sample size {ess:.2f} of {samples} samples "
            f"(largest normalised weight {max_weight:.3f}): the posterior means rest on a "
            f"handful of samples; {hint}")


# --------------------------------------------------------------------------------------------
# fit


def observations(N: np.ndarray, n_traj: np.ndarray, divide: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per task, the observed (s, a) and their likelihood weights N (/ n_traj when divided)."""
    M = N.shape[0]
    ptr = [0]
    ss, aa, ww = [], [], []
    for m in range(M):
        s, a = np.nonzero(N[m])
        w = N[m, s, a].astype(np.float64)
        if divide and n_traj[m] > 0:
            w = w / float(n_traj[m])
        ss.append(s)
        aa.append(a)
        ww.append(w)
        ptr.append(ptr[-1] + s.size)
    return (np.asarray(ptr, np.int64), np.concatenate(ss).astype(np.int64),
            np.concatenate(aa).astype(np.int64), np.concatenate(ww).astype(np.float64))


def observed_states(N: np.ndarray, n_traj: np.ndarray, divide: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per task, the visited states and their total likelihood weight (for the c proposal)."""
    ptr = [0]
    ss, ww = [], []
    for m in range(N.shape[0]):
        tot = N[m].sum(axis=1)
        s = np.nonzero(tot)[0]
        w = tot[s].astype(np.float64)
        if divide and n_traj[m] > 0:
            w = w / float(n_traj[m])
        ss.append(s)
        ww.append(w)
        ptr.append(ptr[-1] + s.size)
    return (np.asarray(ptr, np.int64), np.concatenate(ss).astype(np.int64),
            np.concatenate(ww).astype(np.float64))


def _check_inputs(N: Any, n_traj: Any, S: int, A: int) -> tuple[np.ndarray, np.ndarray]:
    N = np.asarray(N, dtype=np.float64)
    if N.ndim != 3 or N.shape[1:] != (S, A):
        raise InputError(f"counts must have shape (tasks, {S}, {A}), got {N.shape}")
    if not np.all(np.isfinite(N)) or np.any(N < 0):
        raise InputError("counts must be finite and non-negative")
    n_traj = np.asarray(n_traj, dtype=np.int64).reshape(-1)
    if n_traj.shape != (N.shape[0],) or np.any(n_traj < 0):
        raise InputError(f"n_traj must be {N.shape[0]} non-negative integers, got {n_traj}")
    if np.any((n_traj == 0) & (N.sum(axis=(1, 2)) > 0)):
        raise InputError("a task with counts has n_traj = 0")
    return N, n_traj


def _as_sparse_mdp(mdp: MDP | np.ndarray | SparseT) -> tuple[SparseT, float | None]:
    if isinstance(mdp, MDP):
        return SparseT.from_dense(mdp.T), float(mdp.gamma)
    return (mdp if isinstance(mdp, SparseT) else SparseT.from_dense(mdp)), None


def build_job(N: np.ndarray, n_traj: np.ndarray, T: SparseT, *, samples: int, seed: int,
              proposal: Proposal, divide: bool, prior: Prior, block_size: int, top_k: int,
              c_free: bool, lazy: bool = True) -> Job:
    """The picklable description of a run (counts already checked)."""
    obs = observations(N, n_traj, divide)
    ost = observed_states(N, n_traj, divide)
    # the task whose likelihood weight is largest first: it rules out most samples
    weight = np.array([obs[3][obs[0][m]:obs[0][m + 1]].sum() for m in range(N.shape[0])])
    order = np.argsort(-weight, kind="stable").astype(np.int64)
    return Job(seed=int(seed), samples=int(samples), block_size=int(block_size),
               top_k=int(top_k), prior=prior, tk=T.kernel_args(), lu_nnz=T.lu_nnz,
               obs_ptr=obs[0], obs_s=obs[1], obs_a=obs[2], obs_w=obs[3], ost_ptr=ost[0],
               ost_s=ost[1], ost_w=ost[2], proposal=proposal, c_free=bool(c_free), order=order,
               lazy=bool(lazy))


def run_job(job: Job, *, start_block: int = 0, state: Stats | None = None,
            workers: int | None = None, scheduler: str | None = None, threads: int = 1,
            batch_blocks: int = 1, progress: bool | str = False,
            on_block: Callable[[int, Stats], None] | None = None) -> Stats:
    """Fold blocks ``start_block, ...`` of a job into ``state`` (strictly in block order).

    ``on_block(blocks_done, state)`` is called after each fold (checkpointing, callbacks);
    whatever it raises stops the run.
    """
    M, S, A = job.proposal.mult.shape
    state = state if state is not None else Stats.empty(M, S, A, job.top_k)
    n_blocks = job.n_blocks
    per = int(batch_blocks)
    n_items = -(-(n_blocks - start_block) // per)

    def size(i: int) -> int:
        lo = start_block + i * per
        return sum(job.block_range(b)[1] - job.block_range(b)[0]
                   for b in range(lo, min(lo + per, n_blocks)))

    fn = functools.partial(run_batch, job=job, first=start_block, per=per)
    done = start_block
    before = sum(job.block_range(b)[1] - job.block_range(b)[0] for b in range(start_block))
    results = map_blocks(fn, n_items, workers=workers, scheduler=scheduler, threads=threads,
                         progress=progress, desc="lw", unit="sample",
                         sizes=[size(i) for i in range(n_items)], initial=before)
    with closing(results):  # type: ignore[type-var]
        for _, block_stats in results:
            for st in block_stats:
                state = fold(state, st)
                done += 1
                if on_block is not None:
                    on_block(done, state)
    return state


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP | np.ndarray | SparseT, *, samples: int,
        seed: int = 0, proposal: str = "prior", divide: bool = True, prior: Prior | None = None,
        block_size: int = DEFAULT_BLOCK, batch_blocks: int | None = None,
        workers: int | None = None, scheduler: str | None = None, threads: int | None = None,
        checkpoint: Path | str | None = None, checkpoint_every: float = CHECKPOINT_EVERY,
        restart: bool = False, progress: bool | str = True, c_free: bool = False,
        top_k: int = DEFAULT_TOP, proposal_options: dict[str, Any] | None = None,
        eta_alpha: float | None = None, eta_beta: float | None = None, lazy: bool = True,
        callback: Callable[[int, int], None] | None = None) -> LWResult:
    """Likelihood weighting over ``samples`` draws (Figs 4.4-4.6), streamed (module doc).

    ``N`` (M, S, A) per-task state-action counts, ``n_traj`` (M,) trajectories per task;
    ``mdp`` an :class:`MDP` (or T itself, dense or :class:`SparseT`).  ``prior`` defaults to
    ``Prior(gamma=mdp.gamma)``; ``eta_alpha``/``eta_beta`` override its rates.  ``proposal``: ``"prior"`` (the thesis) or ``"data"``
    (:mod:`.proposals`, options in ``proposal_options``).  ``divide``: divide each task's
    log-likelihood by n_traj (Fig 4.5).  ``c_free``: the policy of Eq 5.2 (c is still drawn
    and reported but does not enter the likelihood).

    Where it runs: ``threads`` in-process threads (default: all cores), or ``workers`` local
    Dask processes, or the Dask cluster at ``scheduler``; ``batch_blocks`` blocks per
    submitted task.  None of these changes the numbers.  ``checkpoint``: a file where the
    folded state is saved every ``checkpoint_every`` seconds and on interruption; a later
    call with the same configuration resumes from it (``restart`` discards it), and it is
    removed when the run completes.  ``callback(blocks_done, n_blocks)`` is called after each
    folded block.  ``lazy`` (prior proposal): do not solve the remaining tasks of a sample
    whose weight is already exactly 0.0 (see the kernel); the numbers are the same.
    """
    t0 = time.perf_counter()
    T, gamma = _as_sparse_mdp(mdp)
    prior = prior if prior is not None else Prior(gamma=gamma if gamma is not None else 0.99)
    if eta_alpha is not None or eta_beta is not None:
        try:
            prior = Prior(eta_alpha=prior.eta_alpha if eta_alpha is None else eta_alpha,
                          eta_beta=prior.eta_beta if eta_beta is None else eta_beta,
                          gamma=prior.gamma)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    N, n_traj = _check_inputs(N, n_traj, T.n_states, T.n_actions)
    if int(samples) < 1:
        raise InputError(f"--samples must be at least 1, got {samples}")
    if int(block_size) < 1:
        raise InputError(f"block size must be at least 1, got {block_size}")
    if proposal not in PROPOSALS:
        raise InputError(f"--proposal must be one of {', '.join(PROPOSALS)}, got {proposal!r}")
    if int(top_k) < 1:
        raise InputError(f"top_k must be at least 1, got {top_k}")
    if batch_blocks is not None and int(batch_blocks) < 1:
        raise InputError(f"batch_blocks must be at least 1, got {batch_blocks}")
    prop = make_proposal(proposal, N, n_traj, divide=divide, c_free=bool(c_free),
                         **(proposal_options or {}))
    job = build_job(N, n_traj, T, samples=samples, seed=seed, proposal=prop, divide=divide,
                    prior=prior, block_size=block_size, top_k=top_k, c_free=c_free,
                    lazy=lazy)
    config = {"kernel": KERNEL_VERSION, "samples": job.samples, "seed": job.seed,
              "block_size": job.block_size, "top_k": job.top_k, "prior": prior.to_dict(),
              "divide": bool(divide), "c_free": bool(c_free), "proposal": prop.kind,
              "proposal_arrays": [prop.mult, prop.add, prop.has_rows],
              "proposal_options": prop.options, "N": N, "n_traj": n_traj,
              "T": [T.nxt, T.prob]}
    chash = ckpt.config_hash(config)

    state, start_block = None, 0
    if checkpoint is not None:
        loaded = ckpt.load(checkpoint, chash, restart=restart)
        if loaded is not None:
            start_block, saved = loaded
            state = Stats.from_state(saved)
    in_process = not scheduler and (workers is None or workers <= 1)
    n_threads = (threads or available_cores()) if in_process else 1
    per = int(batch_blocks) if batch_blocks else (1 if in_process else 4)
    last: dict[str, Any] = {"done": start_block, "state": state, "saved": time.monotonic()}

    def on_block(done: int, st: Stats) -> None:
        last["done"], last["state"] = done, st
        if callback is not None:
            callback(done, job.n_blocks)
        if checkpoint is not None and time.monotonic() - last["saved"] >= checkpoint_every:
            ckpt.save(checkpoint, chash, done, st.to_state())
            last["saved"] = time.monotonic()

    try:
        final = run_job(job, start_block=start_block, state=state, workers=workers,
                        scheduler=scheduler, threads=n_threads, batch_blocks=per,
                        progress=progress, on_block=on_block)
    except BaseException:
        if checkpoint is not None and last["done"] > start_block and last["state"] is not None:
            ckpt.save(checkpoint, chash, last["done"], last["state"].to_state())
        raise
    seconds = time.perf_counter() - t0
    out = _finish(final, T, prior, bool(c_free))
    if checkpoint is not None:
        ckpt.remove(checkpoint)
    n_new = final.n - sum(job.block_range(b)[1] - job.block_range(b)[0]
                          for b in range(start_block))
    warning = ess_warning(out["ess"], job.samples, out["max_weight"], prop.kind)
    if warning:
        warnings.warn(warning, LowESSWarning, stacklevel=2)
    return LWResult(**out, samples=job.samples, seed=job.seed, proposal=prop.to_dict(),
                    divide=bool(divide), c_free=bool(c_free), block_size=job.block_size,
                    prior=prior, n_nonfinite=final.n_bad, n_lazy=final.n_lazy, seconds=seconds,
                    samples_per_second=n_new / max(seconds, 1e-9),
                    resumed_from_block=start_block,
                    backend=backend_name(workers, scheduler, n_threads), warning=warning,
                    n_traj=n_traj)


# --------------------------------------------------------------------------------------------
# run folder


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (``kill``) into KeyboardInterrupt so the checkpoint is written (main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
