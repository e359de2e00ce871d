"""mergeirl: Bayesian multitask inverse reinforcement learning of drivers near an on-ramp.

Implements, and goes beyond, *Likelihood Weighting Bayesian Multitask Inverse
Reinforcement Learning* (master's thesis; NGSIM I-80, lane 6).  Stages are plain
functions; the ``mergeirl`` command is a thin layer over them.
"""

__version__ = "0.1.0"

from mergeirl.errors import InputError

__all__ = ["InputError", "__version__"]
