"""Diagnostics of the experiments (galaxy-matched noise budgets, Delta m sources, cross-validation
of the early-stopping split). Not estimators: the library never matches galaxies."""
