"""Saving and loading b_sm models in safe formats: never pickle (architecture.md).

- Trees (GBTBoost): one JSON document. Each tree is stored as its node arrays (feature index,
  numerical threshold, missing-value side, children, leaf flag, value); loading rebuilds
  scikit-learn's tree predictors from them, so predictions are bit-identical.
- Network (NNBoost): a safetensors file (the weights, the feature standardisation and the
  baseline are tensors); the description is JSON in the safetensors metadata.

Both carry the same header: ``format`` ("bsm-ml-model"), ``format_version``, ``kind``,
``feature_schema`` (name + version of features.FEATURE_SCHEMA), ``features``, ``config`` (the
estimator's parameters), ``data_hash`` (sha256 of the training arrays) and ``metrics``.
Loading a file that is not such a model, is corrupt, or was made with another feature schema
raises ModelFormatError naming the file and the reason.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bsm_ml.atomic import write_bytes_atomic

from .features import FEATURE_SCHEMA
from .gbt import GBTBoost

__all__ = ["save", "load", "ModelFormatError", "FORMAT", "FORMAT_VERSION"]

FORMAT = "bsm-ml-model"
FORMAT_VERSION = 1
#: Node fields stored per tree (the ones prediction reads); the others are rebuilt as zeros.
_NODE_FIELDS = ("value", "feature_idx", "num_threshold", "missing_go_to_left", "left",
                "right", "is_leaf")


class ModelFormatError(ValueError):
    """A file that is not a bsm-ml model, is corrupt, or does not fit this version."""


def _header(model) -> dict:
    config = {k: (list(v) if isinstance(v, tuple) else v)
              for k, v in model.get_params().items()}
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": model.kind,
            "feature_schema": dict(model.feature_schema_), "features": list(model.features_),
            "config": config, "data_hash": model.data_hash_, "metrics": model.metrics_,
            "baseline": model.baseline_}


def save(model, path) -> None:
    """Write a fitted GBTBoost (JSON) or NNBoost (safetensors) to ``path`` atomically."""
    path = Path(path)
    if not hasattr(model, "features_"):
        raise ValueError(f"save: {type(model).__name__} is not fitted")
    header = _header(model)
    if model.kind == "gbt":
        header["trees"] = [{f: tree.nodes[f].tolist() for f in _NODE_FIELDS}
                           for tree in model.trees_]
        header["best_iteration"] = model.n_iter_
        write_bytes_atomic(path, json.dumps(header, allow_nan=False).encode())
    elif model.kind == "nn":
        from safetensors.torch import save as st_save
        header["best_epoch"] = model.best_epoch_
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.net_.state_dict().items()}
        write_bytes_atomic(path, st_save(tensors, metadata={"bsm_ml": json.dumps(header)}))
    else:
        raise ValueError(f"save: not a bsm-ml model: {type(model).__name__}")


def _check_header(header, path):
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFormatError(f"{path}: not a bsm-ml model file")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFormatError(f"{path}: model format version {header.get('format_version')}, "
                               f"this bsm-ml reads version {FORMAT_VERSION}")
    schema = header.get("feature_schema") or {}
    want = (FEATURE_SCHEMA["name"], FEATURE_SCHEMA["version"])
    if (schema.get("name"), schema.get("version")) != want:
        raise ModelFormatError(
            f"{path}: model trained with feature schema {schema.get('name')} "
            f"v{schema.get('version')}, but this bsm-ml computes {want[0]} v{want[1]}; "
            "retrain the model (or use the bsm-ml version it was made with)")


def _rebuild_gbt(header):
    from sklearn.ensemble._hist_gradient_boosting.common import PREDICTOR_RECORD_DTYPE
    from sklearn.ensemble._hist_gradient_boosting.predictor import TreePredictor
    model = GBTBoost(**header["config"])
    trees = []
    for tree in header["trees"]:
        nodes = np.zeros(len(tree["value"]), dtype=PREDICTOR_RECORD_DTYPE)
        for f in _NODE_FIELDS:
            nodes[f] = tree[f]
        trees.append(TreePredictor(nodes, np.zeros((0, 8), np.uint32),
                                   np.zeros((0, 8), np.uint32)))
    model.trees_ = trees
    model.n_iter_ = header["best_iteration"]
    model.estimator_ = None
    return model


def _rebuild_nn(header, tensors):
    from .nn import BoostNet, NNBoost
    config = dict(header["config"])
    config["hidden"] = tuple(config["hidden"])
    model = NNBoost(**config)
    net = BoostNet(len(header["features"]), config["hidden"])
    net.load_state_dict(tensors)
    model.net_ = net.eval()
    model.best_epoch_ = header["best_epoch"]
    return model


def load(path):
    """Read a model written by ``save``; raises ModelFormatError for anything else."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    data = path.read_bytes()
    try:
        if data[:1] == b"{":
            header, tensors = json.loads(data), None
        else:
            from safetensors.torch import load as st_load
            tensors = st_load(data)
            # safetensors layout: 8-byte little-endian header length, then the JSON header
            n = int.from_bytes(data[:8], "little")
            meta = json.loads(data[8:8 + n]).get("__metadata__") or {}
            header = json.loads(meta.get("bsm_ml", "null"))
    except Exception as err:  # any parse failure means: not a (complete) model file
        raise ModelFormatError(f"{path}: not a readable bsm-ml model ({err})") from err
    _check_header(header, path)
    try:
        if header["kind"] == "gbt":
            model = _rebuild_gbt(header)
        elif header["kind"] == "nn":
            model = _rebuild_nn(header, tensors)
        else:
            raise ModelFormatError(f"{path}: unknown model kind {header['kind']!r}")
        model.features_ = tuple(header["features"])
        model.n_features_in_ = len(model.features_)
        model.feature_schema_ = header["feature_schema"]
        model.data_hash_ = header["data_hash"]
        model.metrics_ = header["metrics"]
        model.baseline_ = header["baseline"]
    except ModelFormatError:
        raise
    except Exception as err:
        raise ModelFormatError(f"{path}: corrupt bsm-ml model ({err})") from err
    return model
