"""The learned boost b_sm(x) (docs/method.md section 8): features, null-bias losses, the tree and
network models, and safe storage. Judging a boost on catalogues (held-out evaluation, the
data-vs-simulation comparison) is the next stage, ``bsm_ml.validate``.

    from bsm_ml.surrogate import GBTBoost, NNBoost, save, load, training_sample
    model = GBTBoost(mode="data").fit_catalogue(catalogue)   # noshear rows + selection
    X, y, w, groups = training_sample(catalogue)     # or the scikit-learn form:
    model = GBTBoost().fit(X, y, sample_weight=w)    # y = t / s, weight s
    b = model.predict(catalogue)                      # b per row, any mcal_type
    corrected = apply_model(model, catalogue)         # b_sm, chi_corr, flags: bsm-ml predict
    save(model, "b_gbt.json"); model = load("b_gbt.json")
    write_training_table("b_gbt.train.parquet", model, catalogue)   # for compare --sim-train

NNBoost (torch, Lightning) is imported lazily, so using the trees never imports torch.
"""

from .apply import apply_model
from .base import training_sample
from .features import FEATURE_SCHEMA, FEATURES, SAFE_FEATURES, feature_table, psf_frame
from .gbt import GBTBoost
from .store import ModelFormatError, load, save
from .training_table import read_training_table, write_training_table
from .truth import psf_sign_truth

__all__ = ["FEATURE_SCHEMA", "FEATURES", "SAFE_FEATURES", "feature_table", "psf_frame",
           "GBTBoost", "NNBoost", "save", "load", "ModelFormatError", "psf_sign_truth",
           "training_sample", "apply_model", "read_training_table", "write_training_table"]


def __getattr__(name):
    if name == "NNBoost":
        from .nn import NNBoost
        return NNBoost
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
