"""The BLENDS ensemble: starts as tfs+offset, averages members with their spread in P,
shrinks out of distribution, and round-trips through its folder (tampering refused)."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from blends.config import BlendsConfig
from blends.learning.checkpoint import CheckpointError
from blends.learning.dataset import synthetic_sample
from blends.learning.ensemble import BlendsEnsemble, fit_offset, train_ensemble
from blends.learning.training import tfs_fusion

TINY = BlendsConfig(d_model=32, num_layers=1, num_heads=4, dim_feedforward=64, window_len=128,
                    window_overlap=32, dropout=0.0, epochs=2, learning_rate=3e-3)

ZONE_BIAS = {1: np.array([0.8, -0.6, 0.4]), 2: np.array([-0.5, 0.3, 0.9])}


def zone_samples(seed, n_per_zone, k=200):
    out = []
    for zone, bias in ZONE_BIAS.items():
        for i in range(n_per_zone):
            rng = np.random.default_rng([seed, zone, i])
            s = synthetic_sample(rng, k=k, outage=(rng.uniform(10.0, k / 5 - 20.0), 10.0),
                                 name=f"z{zone}_{seed}_{i}")
            dx, _ = tfs_fusion(s)
            label = dx.copy()
            label[:, :3] += bias + rng.normal(0.0, 0.1, 3)
            out.append(dataclasses.replace(s, d_label=label, zone=zone))
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tr, va = zone_samples(1, 3), zone_samples(2, 1)
    offset = fit_offset({s.name: (s.zone, [s]) for s in tr})
    cfg = dataclasses.replace(TINY, epochs=2)
    out = tmp_path_factory.mktemp("ens")
    res = train_ensemble(tr, va, cfg, offset, out_dir=out, members=2)
    return res, va, out


def test_untrained_ensemble_is_tfs_plus_offset(trained):
    res, va, _ = trained
    cfg = dataclasses.replace(TINY, epochs=1, learning_rate=0.0)
    tr = zone_samples(1, 2)
    offset = fit_offset({s.name: (s.zone, [s]) for s in tr})
    ens = train_ensemble(tr, va[:1], cfg, offset, members=2).ensemble
    pred = ens.predict(va[0])
    # Where the offset is kept (features seen in training), BLENDS starts as tfs+offset.
    kept = pred.offset_weight > 1.0 - 1e-12
    assert np.mean(kept) > 0.9
    np.testing.assert_allclose(pred.blends[0][kept], pred.offset[0][kept], atol=1e-9)
    np.testing.assert_allclose(pred.blends[1][kept], pred.offset[1][kept], rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(pred.spread_m, 0.0, atol=1e-12)


def test_members_average_and_spread_enter_p(trained, tmp_path):
    _, va, _ = trained
    # Without validation flights each member keeps its last epoch, so the members differ
    # (on these samples no checkpoint beats tfs+offset on position: all would keep epoch 0).
    tr = zone_samples(1, 3)
    res = train_ensemble(tr, [], TINY, fit_offset({s.name: (s.zone, [s]) for s in tr}),
                         members=2, out_dir=tmp_path)
    ens = res.ensemble
    # Saved although its criterion is NaN (no validation), and loads back the same.
    assert BlendsEnsemble.load(tmp_path).training["members"][0]["best_val_criterion"] is None
    dx_m, P_mean, _, _, _ = ens.member_outputs(va[0])
    assert dx_m.shape[0] == 2 and not np.allclose(dx_m[0], dx_m[1])
    # Without shrinkage, BLENDS is the members' mean and P holds their spread.
    free = BlendsEnsemble(ens.members, ens.offset, {"feature_score_q": np.inf,
                                                    "spread_q_m": np.inf})
    pred = free.predict(va[0])
    full = pred.weight > 1.0 - 1e-12
    assert np.all(full)
    np.testing.assert_allclose(pred.blends[0][full], dx_m.mean(0)[full], atol=1e-9)
    spread = np.var(dx_m[:, full, 0], axis=0, ddof=1)
    extra = pred.blends[1][full, 0, 0] - P_mean[full, 0, 0]
    np.testing.assert_allclose(extra, spread, rtol=1e-6, atol=1e-12)
    assert len(res.members) == 2 and all("history" in m for m in res.members)


def test_out_of_distribution_features_shrink_to_the_base(trained):
    res, va, _ = trained
    s = va[0]
    # Inputs unlike training: both filters a hundred times less certain, backward far off.
    far = dataclasses.replace(s, dx_b=s.dx_b * 1e3, P_f=s.P_f * 1e4, P_b=s.P_b * 1e4)
    pred = res.ensemble.predict(far)
    assert np.max(pred.weight) < 1e-6 and np.max(pred.offset_weight) < 0.9
    # Network off; the offset fades towards the TFS: blends = tfs + w_off * offset.
    dx_t = tfs_fusion(far)[0]
    c = pred.offset[0][0, :3] - dx_t[0, :3]
    np.testing.assert_allclose(pred.blends[0][:, :3] - dx_t[:, :3],
                               pred.offset_weight[:, None] * c, atol=1e-6)
    assert np.min(res.ensemble.predict(s).weight) > 0.5  # in distribution: learned part used


def test_round_trip_and_tampering(trained, tmp_path):
    res, va, out = trained
    loaded = BlendsEnsemble.load(out)
    a, b = res.ensemble.predict(va[0]), loaded.predict(va[0])
    np.testing.assert_array_equal(a.blends[0], b.blends[0])
    np.testing.assert_array_equal(a.offset[1], b.offset[1])
    doc = json.loads((out / "ensemble.json").read_text())
    doc["calibration"]["feature_score_q"] *= 2
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    (bad / "ensemble.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="edited"):
        BlendsEnsemble.load(bad)
    with pytest.raises(CheckpointError, match="neither"):
        BlendsEnsemble.load(tmp_path)
