"""Judging boosts on catalogues (docs/method.md 8, "Uses"): any boost -- the scalar b_sm or a
learned b_sm(x) -- on held-out simulated fields (``evaluate``), and the data-trained against the
simulation-trained b(x) on the observed catalogue (``compare``). Figures and Markdown of both
are in ``bsm_ml.report.validate``.

    from bsm_ml.validate import compare, evaluate_boosts
    report = compare(data_catalogue, sim_catalogue)   # data- vs simulation-trained b(x)
    print(report.summary())
"""

from .comparison import CompareReport, TrainingSet, compare, compare_models
from .evaluate import correction_response, evaluate_boosts, truth_residuals

__all__ = ["compare", "compare_models", "CompareReport", "TrainingSet", "evaluate_boosts",
           "correction_response", "truth_residuals"]
