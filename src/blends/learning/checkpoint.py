"""BLENDS checkpoints: safetensors weights plus one JSON description. Never pickle.

A checkpoint is a folder holding

* ``blends_weights.safetensors``: the network's tensors (no code, no pickle);
* ``blends_model.json``: format and format version, package version, the BlendsConfig,
  the feature set and feature names, the normalization statistics, the tensor names and
  shapes, an optional training summary, the SHA-256 of the weights file, and a SHA-256
  of the JSON content itself (every key but that one, canonically serialized).

:func:`load_checkpoint` refuses, with :class:`CheckpointError`, missing or unreadable
files, another format or format version, an edited JSON, a weights file whose hash
differs, a feature set other than the one expected, feature names the current code
no longer produces, and tensors whose names or shapes do not fit the configured network.
The hashes detect accidents and naive edits; they are not a signature. Reading and writing
go through numpy (no torch): a checkpoint loads as an
:class:`blends.learning.inference.InferenceModel`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from blends import __version__
from blends.config import BlendsConfig, ConfigError
from blends.learning.features import FeatureNormalizer, feature_names
from blends.learning.inference import InferenceModel, tensor_mismatch, tensor_shapes

FORMAT = "blends-checkpoint"
FORMAT_VERSION = 1
WEIGHTS_FILE = "blends_weights.safetensors"
META_FILE = "blends_model.json"


class CheckpointError(Exception):
    """A checkpoint that is missing, tampered with, or does not fit this code."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def metadata_digest(meta: dict) -> str:
    """SHA-256 of the description without its own hash, canonically serialized."""
    body = {k: v for k, v in meta.items() if k != "metadata_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _jsonable(obj: Any) -> Any:
    """Plain JSON values; NaN/inf become None (JSON has no such numbers)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def save_checkpoint(model, directory: str | Path, extra: dict | None = None) -> Path:
    """Write the checkpoint folder of ``model`` (an InferenceModel, or training's BlendsModel:
    anything with ``inference()``); returns the JSON path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    model = model.inference()
    tensors = model.weights
    weights_path = directory / WEIGHTS_FILE
    save_file(tensors, str(weights_path), metadata={"format": FORMAT,
                                                    "format_version": str(FORMAT_VERSION)})
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "config": dataclasses.asdict(model.config),
        "feature_set": model.feature_set,
        "feature_names": list(model.feature_names),
        "n_features": len(model.feature_names),
        # repr-exact floats: json writes the shortest string that reads back identically.
        "normalization": {
            "mean": [float(v) for v in model.normalizer.mean],
            "std": [float(v) for v in model.normalizer.std],
            "clip": float(model.normalizer.clip),
        },
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": _sha256(weights_path),
        "extra": _jsonable(extra or {}),
    }
    meta["metadata_sha256"] = metadata_digest(meta)
    meta_path = directory / META_FILE
    meta_path.write_text(json.dumps(meta, indent=1, allow_nan=False) + "\n")
    return meta_path


def read_description(path: Path, fmt: str, version: int) -> dict:
    """A JSON description (a checkpoint's or an ensemble's) after its format, version and
    content-hash checks."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable {fmt} description: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise CheckpointError(f"{path}: not a {fmt} description")
    if doc.get("format_version") != version:
        raise CheckpointError(f"{path}: format version {doc.get('format_version')!r}, this "
                              f"code reads version {version}")
    try:
        digest = metadata_digest(doc)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: malformed {fmt} description: {exc}") from exc
    if digest != doc.get("metadata_sha256"):
        raise CheckpointError(f"{path}: content hash mismatch; the description was edited")
    return doc


def read_metadata(directory: str | Path) -> dict:
    """The checkpoint's JSON, after the format, version and integrity checks."""
    directory = Path(directory)
    meta_path = directory / META_FILE
    if not meta_path.is_file():
        raise CheckpointError(f"{meta_path}: checkpoint description missing")
    meta = read_description(meta_path, FORMAT, FORMAT_VERSION)
    weights_path = directory / str(meta.get("weights_file", WEIGHTS_FILE))
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path}: checkpoint weights missing")
    if _sha256(weights_path) != meta.get("weights_sha256"):
        raise CheckpointError(f"{weights_path}: SHA-256 mismatch; the weights file was altered")
    return meta


def load_checkpoint(directory: str | Path, expected_feature_set: str | None = None
                    ) -> InferenceModel:
    """The model saved by :func:`save_checkpoint`; see the module docstring."""
    directory = Path(directory)
    meta = read_metadata(directory)
    where = directory / META_FILE
    try:
        config = BlendsConfig(**meta["config"])
    except (KeyError, TypeError, ConfigError) as exc:
        raise CheckpointError(f"{where}: configuration not usable here: {exc}") from exc
    fset = meta.get("feature_set")
    if fset != config.feature_set:
        raise CheckpointError(f"{where}: feature_set {fset!r} disagrees with its config")
    if expected_feature_set is not None and fset != expected_feature_set:
        raise CheckpointError(
            f"{where}: trained on feature set {fset!r}, {expected_feature_set!r} requested"
        )
    names = feature_names(fset, config.context_groups)
    if meta.get("feature_names") != names or meta.get("n_features") != len(names):
        raise CheckpointError(
            f"{where}: feature names/count differ from what this code computes for {fset!r}"
        )
    norm = meta.get("normalization") or {}
    try:
        normalizer = FeatureNormalizer(norm["mean"], norm["std"], norm["clip"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: bad normalization statistics: {exc}") from exc
    if normalizer.size != len(names):
        raise CheckpointError(f"{where}: normalization has {normalizer.size} features, "
                              f"expected {len(names)}")
    weights_path = directory / str(meta.get("weights_file", WEIGHTS_FILE))
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{weights_path}: unreadable weights: {exc}") from exc
    found = {k: tuple(v.shape) for k, v in tensors.items()}
    problem = tensor_mismatch(tensor_shapes(len(names), config), found)
    if problem is not None:
        raise CheckpointError(f"{weights_path}: {problem}")
    if {k: list(v) for k, v in found.items()} != meta.get("tensors"):
        raise CheckpointError(f"{where}: tensor list disagrees with the weights file")
    return InferenceModel(config, names, normalizer, tensors)
