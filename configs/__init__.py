"""Experiment configs, one per experiment (installed as ``vocal_jax.configs``)."""
