"""Training: learns a systematic offset the TFS cannot remove, is reproducible, keeps the
best validation state, leaves global torch state alone, and writes a loadable checkpoint."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from blends.config import BlendsConfig, Config
from blends.learning.checkpoint import load_checkpoint
from blends.learning.dataset import synthetic_sample
from blends.learning.loss import LossScales
from blends.learning.training import checkpoint_score, evaluate, predict, tfs_fusion, train

TINY = BlendsConfig(d_model=32, num_layers=1, num_heads=4, dim_feedforward=64, window_len=128,
                    window_overlap=32, dropout=0.0, epochs=6, learning_rate=3e-3,
                    lambda_c=0.01, lambda_nll=0.1, batch_size=1)
BIAS = np.array([0.8, -0.6, 0.4])  # metres, NED


def biased_samples(seed, n, k=300):
    """Label = TFS estimate minus a constant NED position offset (the RTK datum case)."""
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        s = synthetic_sample(rng, k=k, outage=(rng.uniform(10.0, k / 5 - 20.0), 10.0),
                             name=f"f{seed}_{i}")
        dx_tfs, _ = tfs_fusion(s)
        label = dx_tfs.copy()
        label[:, :3] -= BIAS
        out.append(dataclasses.replace(s, d_label=label))
    return out


@pytest.fixture(scope="module")
def data():
    return biased_samples(1, 8), biased_samples(2, 3)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    calls = []
    out = tmp_path_factory.mktemp("run")
    res = train(data[0], data[1], TINY, out_dir=out,
                progress=lambda e, a, b: calls.append((e, a, b)), seed=3)
    return res, calls, out


def test_learns_systematic_offset(data, trained):
    res, _, _ = trained
    val = data[1]
    ev = evaluate(res.model, val, LossScales(**res.summary["loss_scales"]))
    tfs_rmse = ev["tfs"]["pos_rmse_m"]
    assert tfs_rmse == pytest.approx(np.linalg.norm(BIAS), rel=1e-6)
    print(f"\n[blends] val pos RMSE TFS {tfs_rmse:.3f} m -> BLENDS {ev['blends']['pos_rmse_m']:.3f}"
          f" m; val score 0 -> {res.best_val_criterion:.3f}; "
          f"{res.steps_per_second:.1f} steps/s")
    assert ev["blends"]["pos_rmse_m"] < 0.5 * tfs_rmse
    # The score is ln(MSE / the TFS's) (plus overconfidence): at least a halved RMSE.
    assert res.history[0]["val"]["criterion"] == 0.0
    assert res.best_val_criterion < math.log(0.25)
    assert ev["blends"]["loss"] == pytest.approx(res.history[res.best_epoch]["val"]["loss"],
                                                 rel=1e-6, abs=1e-9)
    # The correction learned is the offset, in metres.
    dx_s, _ = predict(res.model, val[0])
    dx_t, _ = tfs_fusion(val[0])
    np.testing.assert_allclose(np.median(dx_s[:, :3] - dx_t[:, :3], axis=0), -BIAS, atol=0.3)


def test_progress_history_and_best_state(trained):
    res, calls, _ = trained
    assert [c[0] for c in calls] == list(range(0, TINY.epochs + 1))
    assert all(math.isfinite(a) and math.isfinite(b) for _, a, b in calls)
    vals = [h["val"]["criterion"] for h in res.history]
    assert res.history[0]["epoch"] == 0 and len(vals) == TINY.epochs + 1
    assert res.best_epoch == int(np.argmin(vals)) and res.best_val_criterion == min(vals)
    assert [c[2] for c in calls] == vals
    assert res.steps == TINY.epochs * 8 and res.steps_per_second > 0


def test_checkpoint_written_and_identical(data, trained):
    res, _, out = trained
    loaded = load_checkpoint(out, expected_feature_set="paper")
    a, pa = predict(res.model, data[1][0])
    b, pb = predict(loaded, data[1][0])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)


def test_same_seed_same_weights_and_global_state_untouched(data):
    cfg = dataclasses.replace(TINY, epochs=2, dropout=0.1)
    tr, va = data[0][:3], data[1][:1]
    threads = torch.get_num_threads()
    det = torch.are_deterministic_algorithms_enabled()
    rng_state = torch.random.get_rng_state()
    a = train(tr, va, Config(blends=cfg), seed=5).model.net.state_dict()
    b = train(tr, va, cfg, seed=5).model.net.state_dict()
    c = train(tr, va, cfg, seed=6).model.net.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == det
    assert torch.equal(torch.random.get_rng_state(), rng_state)


def test_no_validation_keeps_final_and_inputs_checked(data):
    cfg = dataclasses.replace(TINY, epochs=1)
    res = train(data[0][:2], [], cfg, seed=0)
    assert res.best_epoch == 1 and math.isnan(res.best_val_criterion)
    unlabeled = dataclasses.replace(data[0][0], d_label=None)
    with pytest.raises(ValueError, match="no label"):
        train([unlabeled], [], cfg)
    with pytest.raises(ValueError, match="no training samples"):
        train([], data[1], cfg)


def test_context_feature_set_trains(data):
    cfg = dataclasses.replace(TINY, epochs=1, feature_set="context")
    res = train(data[0][:2], data[1][:1], cfg, seed=0)
    assert res.model.feature_set == "context" and len(res.model.feature_names) == 282
    dx_s, _ = predict(res.model, data[1][0])
    assert np.all(np.isfinite(dx_s))


def test_early_stopping_keeps_initial_tfs_when_nothing_improves(data):
    # A zero learning rate cannot improve on epoch 0 (the TFS): stop after `patience` epochs.
    cfg = dataclasses.replace(TINY, epochs=6, learning_rate=0.0, patience_epochs=2)
    res = train(data[0][:2], data[1][:1], cfg, seed=0)
    assert res.best_epoch == 0 and len(res.history) - 1 == 2
    dx_s, P_s = predict(res.model, data[1][0])
    dx_t, P_t = tfs_fusion(data[1][0])
    np.testing.assert_array_equal(dx_s, dx_t)
    np.testing.assert_array_equal(P_s, P_t)


def test_torch_settings_restores_determinism_and_inference_skips_inductor():
    """Training forces determinism and restores the caller's setting; inference leaves it
    alone, since any call to use_deterministic_algorithms imports torch._inductor (seconds
    of a smooth command's start-up)."""
    import subprocess
    import sys

    from blends.learning.training import torch_settings

    before = torch.are_deterministic_algorithms_enabled()
    with torch_settings(1, deterministic=True):
        assert torch.are_deterministic_algorithms_enabled()
    assert torch.are_deterministic_algorithms_enabled() == before
    code = ("import sys\nfrom blends.learning.training import torch_settings\n"
            "with torch_settings(1):\n    pass\n"
            "print('torch._inductor' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[-1] == "False"


def _zones(mse, nees):
    return {z: {"pos_mse_m2": m, "nees_position": n} for z, (m, n) in
            enumerate(zip(mse, nees, strict=True))}


BASE = _zones([4.0, 9.0], [8.0, 2.0])  # zone 0 overconfident (NEES 8), zone 1 honest


def test_checkpoint_score_position_gain_with_honest_covariance_wins():
    # 20 % lower MSE in both zones, P shrunk with it (NEES unchanged), or kept (NEES falls).
    for nees in ([8.0, 2.0], [6.4, 1.6]):
        score, per_zone = checkpoint_score(_zones([3.2, 7.2], nees), BASE, 1.0)
        assert score == pytest.approx(math.log(0.8)) and set(per_zone) == {0, 1}
    # Zone 1's NEES may rise up to 3 (consistent) without penalty.
    assert checkpoint_score(_zones([3.2, 7.2], [8.0, 3.0]), BASE, 1.0)[0] < 0.0


def test_checkpoint_score_gain_bought_with_collapsed_covariance_loses():
    # The same 20 % gain with P 10x smaller: NEES 8 -> 64 and 2 -> 16.
    score, per_zone = checkpoint_score(_zones([3.2, 7.2], [64.0, 16.0]), BASE, 1.0)
    assert score > 0.0
    assert per_zone[0] == pytest.approx(math.log(0.8) + math.log(64.0 / 8.0))
    assert per_zone[1] == pytest.approx(math.log(0.8) + math.log(16.0 / 3.0))
    # Without the penalty the collapse would have won: the weight is what stops it.
    assert checkpoint_score(_zones([3.2, 7.2], [64.0, 16.0]), BASE, 0.0)[0] < 0.0


def test_checkpoint_score_without_gain_keeps_the_base():
    assert checkpoint_score(BASE, BASE, 1.0)[0] == 0.0
    # An honest P (lower NEES) alone is no position gain: the base is not beaten.
    assert checkpoint_score(_zones([4.0, 9.0], [3.0, 1.0]), BASE, 1.0)[0] == 0.0
    # A gain in one zone paid for by a larger loss in the other does not win either: each
    # zone counts alike, whatever its number of validation epochs.
    assert checkpoint_score(_zones([2.4, 18.0], [8.0, 2.0]), BASE, 1.0)[0] > 0.0


def test_batch_order_does_not_follow_the_string_hash_seed():
    """The same seed must give the same batches in every process: iterating a set of
    flight names follows PYTHONHASHSEED, which differs per process (two trainings of the
    same campaign and seed diverged from epoch 1)."""
    import os
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from blends.learning.training import batch_order\n"
            "names = [f'mars_{i % 7}' for i in range(40)]\n"
            "print(batch_order(names, np.random.default_rng(3)).tolist())\n")
    orders = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True, env=dict(os.environ, PYTHONHASHSEED=str(h))
                             ).stdout for h in (0, 1, 2, 3)}
    assert len(orders) == 1
