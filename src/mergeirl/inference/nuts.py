"""One NUTS driver for every model: a model is a log density plus a start.

A model module provides two functions (in the spirit of blackjax's ``init`` / ``step``):

* ``prepare(N, n_traj, mdp, options) -> data`` -- checks the inputs and returns what the
  density needs as plain numpy arrays (picklable: it travels to Dask workers);
* ``build(data, options) -> Density`` -- called once per chain, where the chain runs.

:func:`sample` runs the chains in this process (:func:`run_chains`: one after another
through one compiled sampler) or, through :mod:`mergeirl.inference.backends`, on a local
Dask cluster or a remote one, and returns :class:`Draws`: every
quantity the model's ``derive`` computes, per chain and draw, and NUTS's statistics.  Each
chain depends only on ``(seed, chain)``: its start is drawn from
``SeedSequence(seed, spawn_key=(chain, 1))`` and its NUTS key from :func:`chain_seed`, so the
same seed gives the same draws whatever runs them.  A chain runs with the BLAS libraries
(numpy's and scipy's OpenBLAS, MKL) held to one thread (:data:`CHAIN_BLAS_THREADS`, through
threadpoolctl): a potential that calls numpy (the thesis's likelihood callbacks) rounds
differently with more threads, and NUTS's trajectories amplify a last-bit difference into
other draws, so without the limit a chain's draws would depend on the machine's cores and
on whether it ran here or on a Dask worker (whose nanny starts it with one).  Adding a model
needs no edit here.

References: Hoffman & Gelman (2014), *The No-U-Turn Sampler*; numpyro's NUTS (Phan et al.
2019); blackjax's model/kernel split (Cabezas et al. 2024).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# BLAS threads while a chain runs (module docstring): one, as on a Dask worker
CHAIN_BLAS_THREADS = 1
# NUTS's per-draw statistics kept for the diagnostics (numpyro's extra fields).
STAT_FIELDS = ("accept_prob", "diverging", "num_steps", "adapt_state.step_size", "energy")


@dataclass(frozen=True)
class Density:
    """A model as NUTS sees it.

    ``potential(params)`` is minus the log density of a pytree of parameters (JAX-traceable;
    a host callback with a custom gradient is fine); ``init(rng)`` a seeded start (numpy
    arrays, same pytree); ``derive(samples)`` turns the draws of one chain (leading axis:
    draw) into the quantities the model reports, as numpy arrays with the draw axis first
    (``policy`` and ``reward``, (draws, M, S, A), at least).
    """

    potential: Callable[[Any], Any]
    init: Callable[[np.random.Generator], dict[str, Any]]
    derive: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]
    scale_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class NUTSSettings:
    """How long and how the chains run (not what they sample)."""

    chains: int = 2
    warmup: int = 150
    draws: int = 100
    max_tree_depth: int = 5
    target_accept: float = 0.8
    dense_mass: bool = False
    # False: the identity mass matrix, for densities already whitened (a diagonal estimated
    # in numpyro's one 25-draw window of a 150-draw warm-up only adds noise to it)
    adapt_mass: bool = True


@dataclass(frozen=True)
class Draws:
    """What :func:`sample` returns: ``values[name]`` (chains, draws, ...) of every derived
    quantity, ``stats[name]`` (chains, draws) of NUTS's statistics, and the wall time."""

    values: dict[str, np.ndarray]
    stats: dict[str, np.ndarray]
    settings: NUTSSettings
    seed: int
    seconds: float
    scale_names: tuple[str, ...] = field(default=())

    def chain_means(self, name: str) -> np.ndarray:
        """Per-chain posterior means of ``values[name]`` (chains, ...)."""
        v = self.values[name]
        return np.stack([v[c].mean(axis=0) for c in range(v.shape[0])])

    def mean(self, name: str) -> np.ndarray:
        """The posterior mean: the mean of the per-chain means (chains have equal length)."""
        return self.chain_means(name).mean(axis=0)


def jax_cpu() -> Any:
    """JAX in double precision on the CPU, one host device (set before JAX is first used),
    with a compilation cache (:func:`compilation_cache`)."""
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platform_name", "cpu")
    compilation_cache(jax)
    return jax


_CACHE_DIR: list[str] = []
# programs that compile faster than this are not written: a sampler's few large programs
# (1-3 s each) are what the cache is for, and writing every small one cost more than it saved
# over many small fits (0: the SBC test 109 s instead of 88 s without a cache; 0.3: 92 s)
CACHE_MIN_COMPILE_S = 0.3


def compilation_cache(jax: Any) -> str | None:
    """Turn on JAX's persistent compilation cache for this process; returns its folder.

    numpyro compiles a chain's sampler again for every chain (fresh closures), some 100 XLA
    programs and about 3 s a chain; the programs are the same for every chain of a fit, so
    with the cache every chain after the first loads them.  The folder is a temporary one, removed when the process exits, unless the
    environment variable ``MERGEIRL_JAX_CACHE`` names a lasting one (``off``: no cache); a
    cache folder the user has configured for JAX is left as it is.  Loaded programs are the
    compiled ones: the draws are the same with and without the cache.
    """
    if _CACHE_DIR:
        return _CACHE_DIR[0] or None
    path = os.environ.get("MERGEIRL_JAX_CACHE", "")
    if jax.config.jax_compilation_cache_dir or path == "off":
        _CACHE_DIR.append("")
        return None
    import atexit
    import shutil
    import tempfile

    if path:
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as exc:
            from mergeirl.errors import InputError

            raise InputError(f"MERGEIRL_JAX_CACHE={path}: cannot create the folder ({exc})"
                             ) from None
    else:
        path = tempfile.mkdtemp(prefix="mergeirl-jax-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    _CACHE_DIR.append(path)
    return path


def chain_seed(seed: int, chain: int) -> int:
    """The chain's PRNG seed: depends only on (seed, chain), not on how chains are run."""
    return int(np.random.SeedSequence(seed, spawn_key=(chain,)).generate_state(1)[0])


def start_rng(seed: int, chain: int) -> np.random.Generator:
    """The generator of the chain's start (independent of its NUTS key)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(chain, 1)))


def run_chain(chain: int, *, build: Callable[[Any, Any], Density], data: Any, options: Any,
              settings: NUTSSettings, seed: int, progress: bool = False
              ) -> dict[str, Any]:
    """One chain: ``{"values": derived draws, "stats": NUTS statistics}`` (draws first)."""
    return _chains(build, data, options, [chain], settings, seed, progress)[0]


def run_chains(n: int, *, build: Callable[[Any, Any], Density], data: Any, options: Any,
               settings: NUTSSettings, seed: int, progress: bool = False
               ) -> list[dict[str, Any]]:
    """Chains ``0 .. n - 1`` one after another in this process, as :func:`run_chain` runs each
    (same starts, keys and draws), but through one density and one compiled sampler: building
    and compiling a chain's sampler costs several seconds, more than running a chain on
    another thread saves (JAX already spreads one chain's linear algebra over the cores, and
    a Python potential holds the GIL)."""
    return _chains(build, data, options, list(range(n)), settings, seed, progress)


@contextlib.contextmanager
def blas_threads(n: int = CHAIN_BLAS_THREADS) -> Iterator[None]:
    """Hold every BLAS library loaded (numpy's and scipy's OpenBLAS, MKL) to ``n`` threads
    inside the block, through threadpoolctl; the caller's settings come back after it."""
    import scipy.linalg  # noqa: F401  (scipy's OpenBLAS, numba's too: loaded before the limit)
    from threadpoolctl import threadpool_limits

    # threadpoolctl limits the libraries loaded when the block starts
    with threadpool_limits(limits=n, user_api="blas"):
        yield


def _chains(build: Callable[[Any, Any], Density], data: Any, options: Any, chains: list[int],
            settings: NUTSSettings, seed: int, progress: bool) -> list[dict[str, Any]]:
    """The given chains of ``build(data, options)`` through one numpyro MCMC (sequential),
    with BLAS held to :data:`CHAIN_BLAS_THREADS` threads (restored after)."""
    with blas_threads(CHAIN_BLAS_THREADS):
        return _chains_here(build, data, options, chains, settings, seed, progress)


def _chains_here(build: Callable[[Any, Any], Density], data: Any, options: Any,
                 chains: list[int], settings: NUTSSettings, seed: int, progress: bool
                 ) -> list[dict[str, Any]]:
    jax = jax_cpu()  # before the model is built: its arrays must be made in double precision
    import jax.numpy as jnp
    from numpyro.infer import MCMC, NUTS

    density = build(data, options)
    # compiled: numpyro evaluates the start's value and gradient outside its sampler, which
    # for a plain potential compiles some 100 one-operation programs (5-6 s a structured fit)
    kernel = NUTS(potential_fn=jax.jit(density.potential),
                  max_tree_depth=settings.max_tree_depth,
                  target_accept_prob=settings.target_accept, dense_mass=settings.dense_mass,
                  adapt_mass_matrix=settings.adapt_mass)
    n = len(chains)
    mc = MCMC(kernel, num_warmup=settings.warmup, num_samples=settings.draws, num_chains=n,
              progress_bar=progress, chain_method="sequential")
    starts = [jax.tree_util.tree_map(jnp.asarray, density.init(start_rng(seed, c)))
              for c in chains]
    keys = [jax.random.PRNGKey(chain_seed(seed, c)) for c in chains]
    if n == 1:  # numpyro takes one chain's key and start unbatched
        mc.run(keys[0], init_params=starts[0], extra_fields=STAT_FIELDS)
    else:
        mc.run(jnp.stack(keys), init_params=jax.tree_util.tree_map(
            lambda *xs: jnp.stack(xs), *starts), extra_fields=STAT_FIELDS)
    samples = mc.get_samples(group_by_chain=True)
    fields = mc.get_extra_fields(group_by_chain=True)
    return [{"values": density.derive(jax.tree_util.tree_map(lambda v, i=i: v[i], samples)),
             "stats": {k: np.asarray(v[i]) for k, v in fields.items()},
             "scale_names": tuple(density.scale_names)} for i in range(n)]


def sample(build: Callable[[Any, Any], Density], data: Any, options: Any,
           settings: NUTSSettings, *, seed: int = 0, workers: int | None = None,
           scheduler: str | None = None, progress: bool = True) -> Draws:
    """Run ``settings.chains`` NUTS chains of the model ``build(data, options)``.

    ``build`` must be a module-level function (it is pickled to Dask workers with ``data``
    and ``options``).  ``workers``/``scheduler`` change where chains run, not what they
    return.
    """
    from mergeirl.inference.backends import map_blocks

    t0 = time.perf_counter()
    if (workers is None or workers <= 1) and scheduler is None:
        results = run_chains(settings.chains, build=build, data=data, options=options,
                             settings=settings, seed=seed, progress=progress)
    else:
        job = functools.partial(run_chain, build=build, data=data, options=options,
                                settings=settings, seed=seed)
        results = [r for _, r in map_blocks(job, settings.chains, workers=workers,
                                            scheduler=scheduler, progress=progress,
                                            desc="mcmc chains")]
    # every fit compiles its own density's closures, which no later call can reuse; JAX
    # keeps them cached, and over the many fits of an evaluation (learning curve, unseen
    # cells) that grows by gigabytes.  No chain is running here.  (Chains that ran on Dask
    # workers compiled nothing in this process: JAX is not imported just to clear it.)
    jax = sys.modules.get("jax")
    if jax is not None:
        jax.clear_caches()
    values = {k: np.stack([r["values"][k] for r in results]) for k in results[0]["values"]}
    stats = {k: np.stack([r["stats"][k] for r in results]) for k in results[0]["stats"]}
    scale_names = results[0]["scale_names"]
    return Draws(values=values, stats=stats, settings=settings, seed=int(seed),
                 seconds=time.perf_counter() - t0, scale_names=scale_names)


def run_model(prepare: Callable[..., Any], build: Callable[[Any, Any], Density], N: Any,
              n_traj: Any, mdp: Any, options: Any, *, seed: int = 0,
              workers: int | None = None, scheduler: str | None = None,
              progress: bool = True) -> tuple[Any, Draws]:
    """A model module's ``prepare`` on the counts, then :func:`sample` of its ``build`` with
    the record's NUTS settings (``options.nuts_settings()``) and backend (``workers`` /
    ``scheduler`` given here win over the record's); returns ``(data, draws)``."""
    data = prepare(N, n_traj, mdp, options)
    draws = sample(build, data, options, options.nuts_settings(), seed=seed,
                   workers=workers if workers is not None else options.workers,
                   scheduler=scheduler if scheduler is not None else options.scheduler,
                   progress=progress)
    return data, draws
