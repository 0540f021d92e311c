"""Saving and loading b_sm models in safe formats: never pickle (architecture.md). A model file
is untrusted input: everything prediction relies on is checked on load.

- Trees (GBTBoost): one JSON document; each tree is its node arrays (``trees.py``).
- Network (NNBoost): a safetensors file (the weights, the feature standardisation and the
  baseline are tensors); the description is JSON in the safetensors metadata.

Both carry the same header: ``format`` ("bsm-ml-model"), ``format_version``, ``kind``,
``feature_schema`` (name + version of features.FEATURE_SCHEMA), ``features`` (names, in the
order the model's arrays use them), ``config`` (the estimator's parameters), ``data_hash``
(sha256 of the training arrays), ``metrics``, ``baseline``, ``domain`` (training range of
every feature, training set-up and selection; None where not recorded), ``versions`` (bsm_ml,
scikit-learn, torch, numpy, Python that wrote it) and ``content_sha256``: the sha256 of the
canonical JSON of the rest of the header (sorted keys) and, for a network, of every tensor's
name, dtype, shape and bytes. The hash catches a modified or damaged file; it is no signature
(anyone can recompute it), so the structure is checked as well:

- header: every key present with the right type; features known to the schema, without
  repeats, and allowed in the model's mode; the schema version this bsm-ml computes;
- trees: ``trees.check_tree`` (indices in range, acyclic, every node reachable, feature indices
  within the features, finite values, integer / float arrays of one length), and the baseline
  and every leaf value within the sane range ``|b| <= base.B_ABS_MAX`` (the b of a row is
  checked by ``predict``);
- network: exactly the tensors of the architecture in ``config`` (names, float32, shapes),
  all finite, a positive feature scale.

Anything else raises ModelFormatError naming the file and the reason.
"""

from __future__ import annotations

import hashlib
import json
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

from bsm_ml.atomic import write_bytes_atomic

from ..calibrate.selection import Selection
from .base import B_ABS_MAX
from .features import FEATURE_SCHEMA, FEATURES, check_features
from .gbt import GBTBoost
from .trees import TreeEnsemble

__all__ = ["save", "load", "ModelFormatError", "FORMAT", "FORMAT_VERSION", "content_hash"]

FORMAT = "bsm-ml-model"
FORMAT_VERSION = 2
#: Largest hidden layer accepted from a file (a guard against absurd allocations).
_MAX_HIDDEN = 4096
_HEADER_TYPES = {"format": str, "format_version": int, "kind": str, "feature_schema": dict,
                 "features": list, "config": dict, "data_hash": str, "metrics": dict,
                 "baseline": float, "versions": dict, "content_sha256": str}


class ModelFormatError(ValueError):
    """A file that is not a bsm-ml model, is corrupt, or does not fit this version."""


def _version(package):
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _versions() -> dict:
    return {"bsm_ml": _version("bsm-ml"), "scikit-learn": _version("scikit-learn"),
            "torch": _version("torch"), "numpy": np.__version__,
            "python": platform.python_version()}


def content_hash(header: dict, tensors=None) -> str:
    """sha256 of a header without its ``content_sha256`` (canonical JSON) and of the tensors
    (name, dtype, shape, bytes, in name order)."""
    h = hashlib.sha256()
    rest = {k: v for k, v in header.items() if k != "content_sha256"}
    h.update(json.dumps(rest, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for name in sorted(tensors or {}):
        a = tensors[name].detach().cpu().contiguous().numpy()
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _header(model) -> dict:
    config = {k: (list(v) if isinstance(v, tuple) else v)
              for k, v in model.get_params().items()}
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": model.kind,
            "feature_schema": dict(model.feature_schema_), "features": list(model.features_),
            "config": config, "data_hash": model.data_hash_, "metrics": model.metrics_,
            "baseline": float(model.baseline_), "domain": getattr(model, "domain_", None),
            "versions": _versions()}


def save(model, path) -> str:
    """Write a fitted GBTBoost (JSON) or NNBoost (safetensors) to ``path`` atomically; returns
    the file's ``content_sha256``, also recorded on the model as ``content_sha256_`` (the
    identity a training table refers to, bsm_ml.surrogate.training_table)."""
    path = Path(path)
    if not hasattr(model, "features_"):
        raise ValueError(f"save: {type(model).__name__} is not fitted")
    if not model.schema_features_:
        raise ValueError(f"save: {type(model).__name__} was fitted on unnamed features; a "
                         f"model file needs the feature names of {FEATURE_SCHEMA['name']}")
    header = _header(model)
    if model.kind == "gbt":
        header["trees"] = [t.to_lists() for t in model.ensemble_.trees]
        header["n_iter"] = model.n_iter_
        header["n_trees"] = model.n_trees_
        header["content_sha256"] = content_hash(header)
        write_bytes_atomic(path, json.dumps(header, allow_nan=False).encode())
        model.content_sha256_ = header["content_sha256"]
        return header["content_sha256"]
    elif model.kind == "nn":
        from safetensors.torch import save as st_save
        header["best_epoch"] = model.best_epoch_
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.net_.state_dict().items()}
        header["content_sha256"] = content_hash(header, tensors)
        write_bytes_atomic(path, st_save(tensors, metadata={"bsm_ml": json.dumps(
            header, allow_nan=False)}))
        model.content_sha256_ = header["content_sha256"]
        return header["content_sha256"]
    else:
        raise ValueError(f"save: not a bsm-ml model: {type(model).__name__}")


def _check_header(header):
    """Raises ValueError for a header this version cannot trust (module docstring)."""
    if header.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"model format version {header.get('format_version')}, this bsm-ml "
                         f"reads version {FORMAT_VERSION} (re-save or retrain the model)")
    for key, typ in _HEADER_TYPES.items():
        value = header.get(key)
        if not (isinstance(value, typ) and not isinstance(value, bool)
                or typ is float and type(value) is int):
            raise ValueError(f"header key {key!r}: expected {typ.__name__}, got "
                             f"{type(value).__name__}")
    schema = header["feature_schema"]
    want = (FEATURE_SCHEMA["name"], FEATURE_SCHEMA["version"])
    if (schema.get("name"), schema.get("version")) != want:
        raise ValueError(f"model trained with feature schema {schema.get('name')} "
                         f"v{schema.get('version')}, but this bsm-ml computes {want[0]} "
                         f"v{want[1]}; retrain the model (or use the bsm-ml version it was "
                         "made with)")
    features = header["features"]
    if not all(isinstance(f, str) and f in FEATURES for f in features):
        raise ValueError(f"features {features} are not all names of {want[0]} v{want[1]}")
    mode = header["config"].get("mode")
    check_features(features, mode)
    if header["config"].get("features") not in (None, features):
        raise ValueError(f"config features {header['config'].get('features')} differ from "
                         f"the model's features {features}")
    if not np.isfinite(header["baseline"]):
        raise ValueError(f"baseline {header['baseline']} is not finite")
    domain = header.get("domain")
    if domain is not None:
        ranges = domain.get("features") if isinstance(domain, dict) else None
        if ranges is not None and (set(ranges) != set(features) or not all(
                isinstance(v, list) and len(v) == 2 and all(type(x) in (int, float)
                                                            and np.isfinite(x) for x in v)
                for v in ranges.values())):
            raise ValueError("domain: feature ranges must be [min, max] of finite numbers for "
                             "exactly the model's features")
        selection = domain.get("selection") if isinstance(domain, dict) else None
        if selection is not None:
            # predict() applies it to judge the training range: a bad one must fail here
            if not isinstance(selection, dict):
                raise ValueError(f"domain: selection must be a mapping, got {selection!r}")
            try:
                Selection.from_dict(selection)
            except (TypeError, ValueError) as err:
                raise ValueError(f"domain: selection: {err}") from None


def _build(cls, config):
    config = dict(config)
    if "hidden" in config:
        config["hidden"] = tuple(config["hidden"])
    try:
        model = cls(**config)
    except TypeError as err:
        raise ValueError(f"config: {err}") from err
    if set(model.get_params()) != set(config):
        raise ValueError(f"config keys {sorted(config)} differ from {cls.__name__}'s "
                         f"{sorted(model.get_params())}")
    return model


#: Fitting parameters of the trees' former learner (a numpy histogram boosting, to
#: 2026-12-17): recorded in the config of model files it wrote, they do not enter prediction
#: and are dropped when such a file is read.
_FORMER_GBT_PARAMS = ("max_bins", "l2_regularization")


def _rebuild_gbt(header):
    config = {k: v for k, v in header["config"].items() if k not in _FORMER_GBT_PARAMS}
    # files written before ``subsample`` existed (2026-12-17) fitted every tree on the whole
    # training split
    config.setdefault("subsample", 1.0)
    model = _build(GBTBoost, config)
    n_features = len(header["features"])
    trees = header.get("trees")
    if not isinstance(trees, list) or header.get("n_trees") != len(trees):
        raise ValueError("trees must be a list of n_trees trees")
    if not (type(header.get("n_iter")) is int and header["n_iter"] >= max(len(trees), 1)):
        raise ValueError(f"n_iter {header.get('n_iter')!r}: expected an integer >= the number "
                         "of trees (and >= 1)")
    ensemble = TreeEnsemble(header["baseline"], trees, n_features)   # checks every tree
    # The baseline and every leaf within the sane range. Not the sum of the trees' extreme
    # leaves: leaves of different trees are not reached together, and that loose bound leaves
    # the range for a sound model (the Euclid-like trees of 2026-12-17: [-6.8, 17.1] over 419
    # trees). The b a row gets is checked by predict (base.BoostModel).
    lo, hi = ensemble.leaf_range()
    if not (abs(ensemble.baseline) <= B_ABS_MAX and -B_ABS_MAX <= lo and hi <= B_ABS_MAX):
        raise ValueError(f"baseline {ensemble.baseline:.4g} and leaves in [{lo:.4g}, {hi:.4g}]: "
                         f"outside the sane range |b| <= {B_ABS_MAX:g}")
    model.ensemble_ = ensemble
    model.n_iter_ = header["n_iter"]
    model.n_trees_ = len(ensemble.trees)
    return model


def _rebuild_nn(header, tensors):
    import torch

    from .nn import BoostNet, NNBoost
    hidden = header["config"].get("hidden")
    if not (isinstance(hidden, list) and all(type(h) is int and 0 < h <= _MAX_HIDDEN
                                             for h in hidden)):
        raise ValueError(f"config hidden {hidden!r}: expected a list of layer widths 1 .. "
                         f"{_MAX_HIDDEN}")
    model = _build(NNBoost, header["config"])
    net = BoostNet(len(header["features"]), tuple(hidden))
    want = net.state_dict()
    if set(tensors) != set(want):
        raise ValueError(f"tensors {sorted(tensors)} differ from the architecture's "
                         f"{sorted(want)}")
    for name, ref in want.items():
        got = tensors[name]
        if got.dtype != ref.dtype or tuple(got.shape) != tuple(ref.shape):
            raise ValueError(f"tensor {name}: {got.dtype} {tuple(got.shape)}, expected "
                             f"{ref.dtype} {tuple(ref.shape)}")
        if not bool(torch.isfinite(got).all()):
            raise ValueError(f"tensor {name} has non-finite values")
    if not bool((tensors["std"] > 0).all()):
        raise ValueError("tensor std (the feature scale) must be > 0")
    if float(tensors["baseline"]) != header["baseline"]:
        raise ValueError("tensor baseline differs from the header's baseline")
    if type(header.get("best_epoch")) is not int:
        raise ValueError("best_epoch must be an integer")
    net.load_state_dict(tensors)
    model.net_ = net.eval()
    model.best_epoch_ = header["best_epoch"]
    return model


def _read(data):
    """(header, tensors or None) from the bytes of a model file."""
    if data[:1] == b"{":
        return json.loads(data), None
    from safetensors.torch import load as st_load
    tensors = st_load(data)
    # safetensors layout: 8-byte little-endian header length, then the JSON header
    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8:8 + n]).get("__metadata__") or {}
    return json.loads(meta.get("bsm_ml", "null")), tensors


def load(path):
    """Read a model written by ``save``; raises ModelFormatError for anything else (module
    docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    try:
        header, tensors = _read(path.read_bytes())
    except Exception as err:  # any parse failure means: not a (complete) model file
        raise ModelFormatError(f"{path}: not a readable bsm-ml model ({err})") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFormatError(f"{path}: not a bsm-ml model file")
    try:
        if header.get("content_sha256") != content_hash(header, tensors):
            raise ModelFormatError(f"{path}: content hash mismatch: the file was modified or "
                                   "damaged after it was saved; refusing it (re-save or "
                                   "retrain the model)")
    except (TypeError, ValueError) as err:  # a header JSON cannot serialise canonically
        if isinstance(err, ModelFormatError):
            raise
        raise ModelFormatError(f"{path}: corrupt bsm-ml model ({err})") from err
    try:
        _check_header(header)
        if header["kind"] == "gbt":
            model = _rebuild_gbt(header)
        elif header["kind"] == "nn":
            if tensors is None:
                raise ValueError("a network model must be a safetensors file")
            model = _rebuild_nn(header, tensors)
        else:
            raise ValueError(f"unknown model kind {header['kind']!r}")
        model.features_ = tuple(header["features"])
        model.schema_features_ = True
        model.n_features_in_ = len(model.features_)
        model.feature_schema_ = header["feature_schema"]
        model.data_hash_ = header["data_hash"]
        model.metrics_ = header["metrics"]
        model.baseline_ = float(header["baseline"])
        model.domain_ = header.get("domain")
        model.versions_ = header["versions"]
        model.content_sha256_ = header["content_sha256"]
    except ModelFormatError:
        raise
    except Exception as err:
        raise ModelFormatError(f"{path}: corrupt bsm-ml model ({err})") from err
    return model
