"""The options of the infer stage: one frozen record per (model, method), the single source
of their defaults (:mod:`mergeirl.options`).

``[infer]`` of the run configuration holds ``model``, ``method`` and ``seed`` and one
sub-table per method: ``[infer.lw]`` (:class:`LWOptions`, the thesis's likelihood weighting)
and ``[infer.mcmc]`` (:class:`MCMCOptions`, NUTS over the thesis's posterior).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from mergeirl.options import OptionError, Options, option

# (model, method) pairs that exist, and the [infer.*] table of each one's options
MODELS = ("thesis", "structured")
METHODS = ("mcmc", "lw")
PAIRS = {("thesis", "mcmc"): "mcmc", ("thesis", "lw"): "lw", ("structured", "mcmc"): "structured"}
# the structured model converges on the demo (R-hat <= 1.01, ESS >= 400 over every visited
# state's policy entries); the thesis's stays one --model thesis away
DEFAULT_MODEL = "structured"
DEFAULT_METHOD = "mcmc"

PROPOSALS = ("prior", "data")
CHARTS = ("rewards", "logits")
# 2^15 - 1 leapfrog steps (~50 s) a draw is already far past any useful run.
MAX_TREE_DEPTH = 15


@dataclass(frozen=True)
class ThesisPrior(Options):
    """The rates of the thesis's hyperpriors (Sections 4.2.2, 4.2.4), shared by its methods."""

    eta_alpha: float = option(10.0, gt=0, metavar="RATE",
                              help="rate of the reward hyperprior Exp (Sec 4.2.4)")
    eta_beta: float = option(5.0, gt=0, metavar="RATE",
                             help="rate of the softmax hyperprior Exp (Sec 4.2.2)")


@dataclass(frozen=True)
class Backend(Options):
    """Where the work runs (:mod:`mergeirl.inference.backends`); never what it returns."""

    workers: int | None = option(None, ge=1, metavar="N",
                                 help="run on a local Dask cluster of N worker processes")
    scheduler: str | None = option(None, metavar="ADDRESS",
                                   help="run on the Dask cluster at ADDRESS (tcp://host:8786)")


@dataclass(frozen=True)
class LWOptions(ThesisPrior, Backend):
    """Likelihood weighting from the prior (thesis Figs 4.4-4.6)."""

    TABLE = "infer.lw"

    samples: int = option(500_000, ge=1, metavar="K",
                          help="lw: number of prior samples (the thesis's 500,000)")
    proposal: str = option("prior", choices=PROPOSALS,
                           help="lw: sample from the prior (the thesis) or a data-informed "
                                "proposal (Ch. 5 'implicit sampling')")
    divide: bool = option(True, help="divide each task's log-likelihood by its number of "
                                     "trajectories (the thesis's)")
    c_free: bool = option(False, help="lw: the c-free policy of Eq 5.2 instead of softmax(c Q)")
    block_size: int = option(1024, ge=1, metavar="B",
                             help="lw: samples per block (a property of the run)")
    threads: int | None = option(None, ge=1, metavar="N",
                                 help="lw: threads in this process (unset: all cores)")
    checkpoint_every: float = option(10.0, ge=0, metavar="SECONDS",
                                     help="lw: seconds between checkpoints (0: every block)")


@dataclass(frozen=True)
class NUTSOptions(Backend):
    """How long and how the NUTS chains run (:class:`mergeirl.inference.nuts.NUTSSettings`);
    the defaults are the thesis model's, a model's record may override them."""

    chains: int = option(2, ge=1, help="number of chains")
    warmup: int = option(150, ge=1, help="warm-up iterations per chain")
    draws: int = option(100, ge=4, help="draws per chain")
    max_tree_depth: int = option(5, ge=1, le=MAX_TREE_DEPTH, metavar="D",
                                 help="NUTS tree depth, up to 2^D - 1 leapfrog steps a draw "
                                      "(deeper mixes better, docs/inference.md)")
    target_accept: float = option(0.8, gt=0, lt=1, cli=False,
                                  help="NUTS's target acceptance probability")

    def nuts_settings(self) -> Any:
        from mergeirl.inference.nuts import NUTSSettings

        return NUTSSettings(chains=self.chains, warmup=self.warmup, draws=self.draws,
                            max_tree_depth=self.max_tree_depth, target_accept=self.target_accept)


@dataclass(frozen=True)
class MCMCOptions(ThesisPrior, NUTSOptions):
    """NUTS over the thesis's posterior (:mod:`mergeirl.inference.thesis`)."""

    TABLE = "infer.mcmc"

    chart: str = option("rewards", choices=CHARTS,
                        help="mcmc: NUTS over log-Gamma rewards or policy logits")
    divide: bool = option(False, help="divide each task's log-likelihood by its number of "
                                      "trajectories (the thesis's; off: the full likelihood)")
    # log|det(I - gamma P_greedy)| is piecewise constant: it jumps whenever a state's greedy
    # action changes, which breaks the leapfrog integrator; off by default (docs/inference.md).
    exact_jacobian: bool = option(False, cli=False,
                                  help="logits chart: keep the piecewise-constant Jacobian factor")
    init_jitter: float = option(0.1, ge=0, cli=False, help="sd of the seeded jitter of the start")
    init_c_factor: float = option(0.1, gt=0, cli=False,
                                  help="rewards chart: the start's c as a multiple of c_min "
                                       "of the smoothed empirical policy")
    fisher_pseudo: float = option(1.0, ge=0, cli=False,
                                  help="logits chart: pseudo-count of the Fisher whitening")
    fisher_ridge: float = option(0.1, ge=0, cli=False,
                                 help="logits chart: ridge of the Fisher whitening")
    compare: bool = option(True, help="score 1-4 sections by held-out likelihood "
                                      "(summary.json model_comparison)")
    compare_warmup: int = option(60, ge=1, cli=False,
                                 help="warm-up iterations of each model-comparison fit")
    compare_draws: int = option(30, ge=4, cli=False, help="draws of each model-comparison fit")


SCALE_MODES = ("fixed", "sample")
DISPERSIONS = ("estimate", "none")
WHITEN_DTYPES = ("float64", "float32")
ACTION_PRIORS = ("exchangeable", "ordered")


@dataclass(frozen=True)
class StructuredOptions(NUTSOptions):
    """The structured value-space model under NUTS (:mod:`mergeirl.inference.structured`):
    its prior and likelihood options, and the sampler's settings."""

    TABLE = "infer.structured"

    # 1,000 draws a chain: the folded (tail) half of the rank-normalised R-hat needs them
    # to stay below 1.01 over every visited state's policy entries (docs/inference.md)
    chains: int = option(4, ge=1, help="number of chains")
    draws: int = option(1000, ge=4, help="draws per chain")
    max_tree_depth: int = option(8, ge=1, le=MAX_TREE_DEPTH, metavar="D",
                                 help="NUTS tree depth, up to 2^D - 1 leapfrog steps a draw")
    soft: bool = option(True, cli=False,
                        help="structured: the MaxEnt reward derivation u = V - logsumexp l "
                             "(false: u = V - max l, the Bellman optimality form)")
    temper: float = option(1.0, gt=0, le=1, cli=False,
                           help="structured: power of the likelihood (1: the full one)")
    dispersion: str = option("estimate", choices=DISPERSIONS, cli=False,
                             help="structured: divide the likelihood's power by the frames' "
                                  "overdispersion, estimated from the vehicles (estimate; "
                                  "mergeirl.calibration.dispersion), or treat frames as "
                                  "independent (none)")
    compare: bool = option(True, cli=False,
                           help="structured: compare 1, 2, 3, 4 sections by held-out score "
                                "(fits at the Laplace mode, no sampling)")
    phi: float = option(1.0, ge=1, cli=False,
                        help="structured: the frames' overdispersion that dispersion = "
                             "\"estimate\" divides the likelihood's power by (set from the "
                             "frames by infer and evaluate)")
    values: bool = option(True, cli=False,
                          help="structured: the look-ahead gamma T V in the logits (false: "
                               "smooth behaviour cloning, the ablation smooth_bc)")
    hold_frames: int = option(1, ge=1, le=100, cli=False,
                              help="structured: frames an action is held in the look-ahead "
                                   "gamma^k T^k V (mergeirl.mdp.held; 1: the thesis's "
                                   "one-frame step)")
    ridge: float = option(0.01, gt=0, cli=False,
                          help="structured: the grid field's ridge, relative to a neighbour's "
                               "weight")
    scale_prior: float = option(1.0, gt=0, cli=False,
                                help="structured: sd of every scale's half-normal prior")
    scales: str = option("fixed", choices=SCALE_MODES, cli=False,
                         help="structured: the scales set by empirical Bayes (fixed) or "
                              "sampled with the field (sample; does not mix)")
    eb_maxiter: int = option(12, ge=1, cli=False,
                             help="structured: iterations of the empirical-Bayes search")
    derive_seed: int = option(0, ge=0, cli=False,
                              help="structured: mixed into the seed of the conditional draws")
    # 8: on the demo's unseen cells the score's Monte Carlo error stops falling at 4 (the
    # NUTS draws' share is what is left), and 8 cost ~1 ms a draw (docs/inference.md)
    predictive_draws: int = option(8, ge=0, cli=False,
                                   help="structured: conditional draws (in antithetic pairs) "
                                        "of every unvisited cell's logits per NUTS draw for "
                                        "the posterior predictive mean (Rao-Blackwellised; "
                                        "0: the posterior draws' own)")
    whiten_dtype: str = option("float32", choices=WHITEN_DTYPES, cli=False,
                               help="structured: precision of the stored whitening matrix "
                                    "(float32: 2.4x faster, exact for the density it computes)")
    action_prior: str = option("ordered", choices=ACTION_PRIORS, cli=False,
                               help="structured: the action preferences' prior across actions: "
                                    "one scale pair for every direction (exchangeable), or "
                                    "one per degree of the orthonormal polynomials in the "
                                    "actions' accelerations (ordered: smooth in the "
                                    "acceleration where the data say so)")
    anisotropy: float | None = option(None, gt=0, cli=False,
                                      help="structured: how much more the grid field's "
                                           "neighbours along gap agree than those along "
                                           "relvel (rho of the random walk's weights "
                                           "rho^(1/2), rho^(-1/2)); \"auto\": chosen by "
                                           "empirical Bayes with the scales (scales = "
                                           "\"sample\": 1)")
    scale_values: tuple[float, ...] | None = option(None, cli=False,
                                                    help="structured: the scales by hand "
                                                         "instead of empirical Bayes (six; "
                                                         "ordered: 2 (A + 1))")

    @property
    def power(self) -> float:
        """The likelihood's power: ``temper / phi`` with ``dispersion = "estimate"``."""
        return self.temper / self.phi if self.dispersion == "estimate" else self.temper

    def nuts_settings(self) -> Any:
        # scales = "fixed" samples Laplace-whitened coordinates (posterior close to N(0, I)):
        # the identity mass matrix there; on the demo's counts 15 leapfrog steps a draw
        # instead of 31 with numpyro's adapted diagonal, ~25% less time, the same R-hat
        # below 1.01 (docs/inference.md)
        return dataclasses.replace(super().nuts_settings(), adapt_mass=self.scales == "sample")

    def check(self) -> None:
        if not self.values and self.scales == "sample":
            raise OptionError("values", "false needs scales = \"fixed\" (smooth_bc samples "
                                        "only the visited logits)")
        if self.action_prior == "ordered" and self.scales == "sample":
            raise OptionError("action_prior", "\"ordered\" needs scales = \"fixed\" (scales = "
                                              "\"sample\" samples the exchangeable prior: set "
                                              "action_prior = \"exchangeable\")")
        if self.scale_values is not None:
            vals = tuple(float(v) for v in self.scale_values)
            # the count depends on the number of actions: prepare checks it against the MDP
            if (self.action_prior == "exchangeable" and len(vals) != 6) or len(vals) < 6 \
                    or len(vals) % 2 or not all(v > 0 for v in vals):
                want = ("6 positive numbers" if self.action_prior == "exchangeable"
                        else "2 (A + 1) positive numbers")
                raise OptionError("scale_values", f"must be {want}, got {vals}")
            object.__setattr__(self, "scale_values", vals)


@dataclass(frozen=True)
class InferOptions(Options):
    """``[infer]``: which model and method, the seed, and each method's options."""

    TABLE = "infer"

    model: str = option(DEFAULT_MODEL, choices=MODELS, help="reward model")
    method: str = option(DEFAULT_METHOD, choices=METHODS,
                         help="inference method (lw: the thesis's likelihood weighting, which fits only "
                              "the thesis's model and so selects it)")
    seed: int = option(0, ge=0, help="random seed")
    lw: LWOptions = option(LWOptions(), cli=False, help="likelihood weighting")
    mcmc: MCMCOptions = option(MCMCOptions(), cli=False, help="NUTS")
    structured: StructuredOptions = option(StructuredOptions(), cli=False,
                                           help="the structured model under NUTS")
    beside: str = option("", metavar="MODEL,...",
                         help="also fit these models (by NUTS) to the same sections, for the "
                              "report's side-by-side comparison; posterior.npz stays the main "
                              "model's")
    second_process: bool = option(True, help="fit the beside models in a second process while "
                                             "the main one is fitted (the same numbers; needs "
                                             "two cores)")

    def check(self) -> None:
        if self.method == "lw" and self.model == "structured":
            # likelihood weighting fits only the thesis's model: method = "lw" selects it
            object.__setattr__(self, "model", "thesis")
        bad = [m for m in self.beside_models() if m not in MODELS]
        if bad:
            raise OptionError("beside", f"unknown model {bad[0]!r} (models: {', '.join(MODELS)})")
        if (self.model, self.method) not in PAIRS:
            raise OptionError("method", f"model {self.model!r} has no method {self.method!r} "
                                        f"(pairs: {', '.join('/'.join(p) for p in PAIRS)})")

    def beside_models(self) -> tuple[str, ...]:
        """The models of ``beside`` other than the main one, in order."""
        names = [m.strip() for m in self.beside.split(",") if m.strip()]
        return tuple(m for m in dict.fromkeys(names) if m != self.model)

    @property
    def table(self) -> str:
        """The sub-table holding the options of this (model, method)."""
        return PAIRS[(self.model, self.method)]

    def method_options(self) -> Options:
        """The record of this (model, method)'s options."""
        return getattr(self, self.table)
