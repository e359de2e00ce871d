"""Posterior inference for the hierarchical multitask IRL model (thesis Ch. 4 and beyond)."""
