"""Checkpoints: exact round trip, and refusal of tampered, missing or mismatched files."""

import json
import struct

import numpy as np
import pytest
import torch

from blends import __version__
from blends.config import BlendsConfig
from blends.learning.checkpoint import (
    META_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    load_checkpoint,
    metadata_digest,
    save_checkpoint,
)
from blends.learning.dataset import synthetic_sample
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.network import BlendsModel
from blends.learning.training import predict

CFG = BlendsConfig(d_model=32, num_layers=1, num_heads=4, dim_feedforward=64, window_len=128,
                   window_overlap=32, dropout=0.0)


@pytest.fixture(scope="module")
def sample():
    return synthetic_sample(np.random.default_rng(3), k=300)


@pytest.fixture()
def saved(tmp_path, sample):
    torch.manual_seed(1)
    norm = FeatureNormalizer.fit([compute_features(sample, CFG)], CFG.feature_clip)
    model = BlendsModel(CFG, feature_names("paper"), norm)
    with torch.no_grad():
        for head in (model.net.head_sf, model.net.head_sb, model.net.head_c):
            head.weight.normal_(0.0, 0.3)
    save_checkpoint(model, tmp_path / "ckpt", extra={"note": "test", "loss": float("nan")})
    return model, tmp_path / "ckpt"


def _rewrite(path, edit):
    """Edit the JSON and re-seal its content hash (a deliberate, consistent edit)."""
    meta = json.loads((path / META_FILE).read_text())
    edit(meta)
    meta["metadata_sha256"] = metadata_digest(meta)
    (path / META_FILE).write_text(json.dumps(meta))


def test_round_trip_identical(saved, sample):
    model, path = saved
    loaded = load_checkpoint(path, expected_feature_set="paper")
    a = predict(model, sample)
    b = predict(loaded, sample)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert np.abs(a[0]).max() > 0.0
    np.testing.assert_array_equal(loaded.normalizer.mean, model.normalizer.mean)
    np.testing.assert_array_equal(loaded.normalizer.std, model.normalizer.std)
    assert loaded.config == CFG and loaded.feature_names == feature_names("paper")
    meta = json.loads((path / META_FILE).read_text())
    assert meta["package_version"] == __version__ and meta["feature_set"] == "paper"
    assert meta["extra"] == {"note": "test", "loss": None}
    assert len(meta["weights_sha256"]) == 64


def test_weights_file_is_safetensors_not_pickle(saved):
    _, path = saved
    raw = (path / WEIGHTS_FILE).read_bytes()
    assert not raw.startswith(b"\x80")  # pickle protocol marker
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    assert header["__metadata__"]["format"] == "blends-checkpoint"
    assert "head_c.weight" in header


def test_flipped_byte_in_weights_refused(saved):
    _, path = saved
    raw = bytearray((path / WEIGHTS_FILE).read_bytes())
    raw[-100] ^= 0x01
    (path / WEIGHTS_FILE).write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="SHA-256 mismatch"):
        load_checkpoint(path)


def test_edited_json_refused(saved):
    _, path = saved
    meta = json.loads((path / META_FILE).read_text())
    meta["normalization"]["mean"][20] += 0.5
    (path / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="edited"):
        load_checkpoint(path)
    (path / META_FILE).write_text("{ not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)


def test_other_format_version_refused(saved):
    _, path = saved
    _rewrite(path, lambda m: m.update(format_version=2))
    with pytest.raises(CheckpointError, match="format version 2"):
        load_checkpoint(path)


def test_missing_files_refused(saved, tmp_path):
    _, path = saved
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path / "nowhere")
    (path / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match="weights missing"):
        load_checkpoint(path)


def test_feature_set_and_shape_mismatch_refused(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="feature set 'paper'"):
        load_checkpoint(path, expected_feature_set="context")
    _rewrite(path, lambda m: m["config"].update(feature_set="context"))
    with pytest.raises(CheckpointError, match="disagrees"):
        load_checkpoint(path)
    _rewrite(path, lambda m: m["config"].update(feature_set="paper", d_model=64))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(path)
    _rewrite(path, lambda m: (m["config"].update(d_model=32),
                              m["feature_names"].__setitem__(0, "renamed")))
    with pytest.raises(CheckpointError, match="feature names"):
        load_checkpoint(path)
    _rewrite(path, lambda m: (m.update(feature_names=feature_names("paper")),
                              m["normalization"]["std"].pop()))
    with pytest.raises(CheckpointError, match="normalization"):
        load_checkpoint(path)
