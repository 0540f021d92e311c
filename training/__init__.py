"""Experiment configurations and the scripts that train, evaluate and diagnose models (run from
the repository root: ``python -m training.diagnostics.m_noise_budget ...``)."""
