"""Network: exact identity at initialization, windowing equal to the full sequence where a
window covers it, padding masks, continuity across seams, absolute-time invariance and
inference speed."""


import numpy as np
import pytest
import torch

from blends.config import BlendsConfig
from blends.learning.dataset import synthetic_sample
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.inference import window_plan, window_weights
from blends.learning.network import BlendsModel
from blends.learning.training import predict, tfs_fusion

SMALL = BlendsConfig(d_model=32, num_layers=2, num_heads=4, dim_feedforward=64,
                     window_len=128, window_overlap=32, dropout=0.0)


def make_model(samples, config=SMALL, seed=0, random_heads=False):
    torch.manual_seed(seed)
    norm = FeatureNormalizer.fit([compute_features(s, config) for s in samples],
                                 config.feature_clip)
    model = BlendsModel(config, feature_names(config.feature_set), norm)
    if random_heads:
        with torch.no_grad():
            for head in (model.net.head_sf, model.net.head_sb, model.net.head_c):
                head.weight.normal_(0.0, 0.5)
                head.bias.normal_(0.0, 0.1)
    model.net.eval()
    return model


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(0)
    return [synthetic_sample(rng, k=k, outage=(20.0, 10.0), name=f"s{k}")
            for k in (120, 200, 992)]


def test_initial_outputs_exactly_identity(samples):
    model = make_model(samples)
    with torch.no_grad():
        raw = model.raw_outputs([model.prepare(s) for s in samples])
        s_f, s_b, c = model.heads(raw)
    assert raw.shape == (sum(len(s) for s in samples), 45)
    assert torch.all(raw == 0.0) and torch.all(torch.exp(s_f) == 1.0)
    assert torch.all(torch.exp(s_b) == 1.0) and torch.all(c == 0.0)
    dx_s, P_s = predict(model, samples[2])
    dx_t, P_t = tfs_fusion(samples[2])
    np.testing.assert_array_equal(dx_s, dx_t)
    np.testing.assert_array_equal(P_s, P_t)


def test_window_covering_sequence_equals_full(samples):
    cfg = BlendsConfig(**{**SMALL.__dict__, "window_len": 256, "window_overlap": 64})
    m = make_model(samples, cfg, random_heads=True)
    p = m.prepare(samples[1])  # 200 epochs: one window
    assert p.windows == [(0, 200)]
    with torch.no_grad():
        windowed = m.raw_outputs([p])
        full = m.net(torch.as_tensor(p.u[None]), torch.as_tensor(p.t - p.t[0])[None]
                     )[0].to(torch.float64)
    np.testing.assert_allclose(windowed.numpy(), full.numpy(), rtol=0, atol=1e-6)
    assert float(full.abs().max()) > 0.1  # the heads are live


def test_padded_batch_equals_single_runs(samples):
    cfg = BlendsConfig(**{**SMALL.__dict__, "window_len": 256, "window_overlap": 64})
    model = make_model(samples, cfg, random_heads=True)
    prep = [model.prepare(s) for s in samples[:2]]  # 120 and 200 epochs: padding needed
    with torch.no_grad():
        together = model.raw_outputs(prep)
        apart = torch.cat([model.raw_outputs([p]) for p in prep])
        dx_b, P_b = model.fuse(prep)
        dx_a = torch.cat([model.fuse([p])[0] for p in prep])
    np.testing.assert_allclose(together.numpy(), apart.numpy(), rtol=0, atol=2e-5)
    np.testing.assert_allclose(dx_b.numpy(), dx_a.numpy(), rtol=1e-4, atol=1e-6)


def test_window_plan_and_weights():
    assert window_plan(100, 128, 32) == [(0, 100)]
    plan = window_plan(992, 128, 32)
    assert plan[0] == (0, 128) and plan[-1] == (864, 992)
    assert all(b[0] - a[0] == 96 for a, b in zip(plan[:-1], plan[1:], strict=True))
    w = window_weights(plan, 992, 32)
    total = np.zeros(992)
    for (s, e), wi in zip(plan, w, strict=True):
        assert np.all(wi > 0.0) and np.all(wi <= 1.0)
        total[s:e] += wi
    np.testing.assert_allclose(total, 1.0, atol=1e-12)  # regular plan: a partition of unity
    irregular = window_plan(1000, 128, 32)
    assert irregular[-1] == (872, 1000)
    cover = np.zeros(1000)
    for (s, e), wi in zip(irregular, window_weights(irregular, 1000, 32), strict=True):
        cover[s:e] += wi
    assert cover.min() > 0.5


def test_outputs_continuous_across_seams(samples):
    model = make_model(samples, random_heads=True)
    p = model.prepare(samples[2])  # 992 epochs, 10 windows of 128 sharing 32
    with torch.no_grad():
        y = model.raw_outputs([p]).numpy()
        per_window = [model.net(torch.as_tensor(p.u[None, s:e]),
                                torch.as_tensor(p.t[s:e] - p.t[s])[None])[0].double().numpy()
                      for s, e in p.windows]
    intra = max(np.abs(np.diff(w, axis=0)).max() for w in per_window)
    gaps, hard = [], []
    pairs = list(zip(p.windows, per_window, strict=True))
    for (a, wa), (b, wb) in zip(pairs[:-1], pairs[1:], strict=True):
        lo, hi = b[0], a[1]  # overlap
        ya, yb = wa[lo - a[0]:hi - a[0]], wb[:hi - lo]
        gaps.append(np.abs(ya - yb).max())
        # blended output lies between the two windows' outputs
        assert np.all(y[lo:hi] <= np.maximum(ya, yb) + 1e-9)
        assert np.all(y[lo:hi] >= np.minimum(ya, yb) - 1e-9)
        mid = (hi - lo) // 2
        hard.append(np.abs(yb[mid] - ya[mid - 1]).max())
    # |dy| <= intra-window step + (max ramp increment) x (window disagreement)
    bound = intra + np.pi / (2 * 32) * max(gaps) * 1.01
    assert np.abs(np.diff(y, axis=0)).max() <= bound
    # Windows disagree enough that a hard switch would break the bound: the test can fail.
    assert max(hard) > bound


def test_absolute_time_offset_invariance(samples):
    model = make_model(samples, random_heads=True)
    s = samples[2]
    shifted = type(s)(**{**s.__dict__, "t": s.t + 1.7e9})  # INSANE: absolute Unix time
    pa, ps = model.prepare(s), model.prepare(shifted)
    # Relative times survive the offset to float64 rounding of 1.7e9 s (2.4e-7 s) ...
    np.testing.assert_allclose(ps.t - ps.t[0], pa.t - pa.t[0], atol=5e-7)
    a, P = predict(model, s)
    b, _ = predict(model, shifted)
    # ... so the outputs agree to a tiny fraction of sigma (the heads are random, large).
    sd = np.sqrt(np.diagonal(P, axis1=1, axis2=2))
    assert np.abs((a - b) / sd).max() < 1e-3
    assert np.abs(a / sd).max() > 1.0


def test_inference_on_a_one_hour_flight():
    # Timing lives in benchmarks/bench_blends.py; here: the windows cover 18000 epochs.
    cfg = BlendsConfig()  # default size and windows
    big = synthetic_sample(np.random.default_rng(7), k=18000, outage=(1000.0, 60.0))
    model = make_model([big], cfg, random_heads=True)
    dx_s, P_s = predict(model, big)
    assert dx_s.shape == (18000, 15) and np.all(np.isfinite(P_s))


def test_chunked_inference_equals_one_batch():
    cfg = BlendsConfig(**{**SMALL.__dict__, "window_len": 32, "window_overlap": 8})
    s = synthetic_sample(np.random.default_rng(4), k=600)
    model = make_model([s], cfg, random_heads=True)
    p = model.prepare(s)
    assert len(p.windows) > 16  # more than one inference chunk
    with torch.no_grad():
        chunked = model.raw_outputs([p])
    one_batch = model.raw_outputs([p]).detach()  # with gradients: all windows at once
    np.testing.assert_allclose(chunked.numpy(), one_batch.numpy(), rtol=0, atol=1e-5)
