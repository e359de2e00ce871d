"""One NUTS driver for every model: a model is a log density plus a start.

A model module provides two functions (in the spirit of blackjax's ``init`` / ``step``):

* ``prepare(N, n_traj, mdp, options) -> data`` -- checks the inputs and returns what the
  density needs as plain numpy arrays (picklable: it travels to Dask workers);
* ``build(data, options) -> Density`` -- called once per chain, where the chain runs.

:func:`sample` runs the chains through :mod:`mergeirl.inference.backends` (in this
process, on a local Dask cluster, or on a remote one) and returns :class:`Draws`: every
quantity the model's ``derive`` computes, per chain and draw, and NUTS's statistics.  Each
chain depends only on ``(seed, chain)``: its start is drawn from
``SeedSequence(seed, spawn_key=(chain, 1))`` and its NUTS key from :func:`chain_seed`, so the
same seed gives the same draws whatever runs them.  Adding a model needs no edit here.

References: Hoffman & Gelman (2014), *The No-U-Turn Sampler*; numpyro's NUTS (Phan et al.
2019); blackjax's model/kernel split (Cabezas et al. 2024).
"""

from __future__ import annotations

import functools
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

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
    """JAX in double precision on the CPU, one host device (set before JAX is first used)."""
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platform_name", "cpu")
    return jax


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
    jax = jax_cpu()
    import jax.numpy as jnp
    from numpyro.infer import MCMC, NUTS

    density = build(data, options)
    kernel = NUTS(potential_fn=density.potential, max_tree_depth=settings.max_tree_depth,
                  target_accept_prob=settings.target_accept, dense_mass=settings.dense_mass)
    mc = MCMC(kernel, num_warmup=settings.warmup, num_samples=settings.draws, num_chains=1,
              progress_bar=progress, chain_method="sequential")
    init = jax.tree_util.tree_map(jnp.asarray, density.init(start_rng(seed, chain)))
    mc.run(jax.random.PRNGKey(chain_seed(seed, chain)), init_params=init,
           extra_fields=STAT_FIELDS)
    samples = mc.get_samples()
    stats = {k: np.asarray(v) for k, v in mc.get_extra_fields().items()}
    return {"values": density.derive(samples), "stats": stats,
            "scale_names": tuple(density.scale_names)}


def _map_chains(job: Callable[..., Any], n: int, *, workers: int | None, scheduler: str | None,
                progress: bool) -> Iterator[tuple[int, Any]]:
    """Run chains through the shared backend, in order.  In-process, the chains run on one
    thread per core (JAX releases the GIL; each chain is a function of its own seed only, so
    the draws are the same however many run at once) and every chain that starts a thread's
    turn shows numpyro's bar."""
    from mergeirl.inference.backends import available_cores, map_blocks

    if (workers is None or workers <= 1) and scheduler is None:
        threads = max(1, min(n, available_cores()))
        if threads == 1:
            for i in range(n):
                yield i, job(i, progress=progress)
            return
        yield from map_blocks(lambda i: job(i, progress=progress and i % threads == 0), n,
                              threads=threads, in_flight=threads, progress=False)
        return
    yield from map_blocks(job, n, workers=workers, scheduler=scheduler, progress=progress,
                          desc="mcmc chains")


def sample(build: Callable[[Any, Any], Density], data: Any, options: Any,
           settings: NUTSSettings, *, seed: int = 0, workers: int | None = None,
           scheduler: str | None = None, progress: bool = True) -> Draws:
    """Run ``settings.chains`` NUTS chains of the model ``build(data, options)``.

    ``build`` must be a module-level function (it is pickled to Dask workers with ``data``
    and ``options``).  ``workers``/``scheduler`` change where chains run, not what they
    return.
    """
    t0 = time.perf_counter()
    job = functools.partial(run_chain, build=build, data=data, options=options,
                            settings=settings, seed=seed)
    results = [r for _, r in _map_chains(job, settings.chains, workers=workers,
                                         scheduler=scheduler, progress=progress)]
    # every chain compiled its own density's closures, which no later call can reuse; JAX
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
