"""Scoring against the truth: a model on scenes, a map against true objects, baselines."""
