"""Evaluation of fusion_jax on TUM RGB-D (and the embedded synthetic default): the paper's tables."""
