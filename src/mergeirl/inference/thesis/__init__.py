"""The thesis's model (Ch. 4): its prior and likelihood, and the charts NUTS samples it in.

* :mod:`.model` -- the hierarchical prior (beta, alpha, c, Dirichlet rewards), the policy
  ``softmax(c Q*)`` and its likelihood, the c-free policy of Eq 5.2, and the inverse
  Bellman map from a policy back to a reward;
* :mod:`.logreward` -- the posterior in log-Gamma reward coordinates (the default chart);
* :mod:`.logits` -- the posterior in policy-logit coordinates;
* :mod:`.mcmc` -- the model's side of the shared NUTS driver and its result.

Likelihood weighting of the same model is an algorithm of its own,
:mod:`mergeirl.inference.lw`.
"""
