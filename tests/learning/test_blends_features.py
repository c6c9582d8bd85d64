"""Sample interface and features: validation, bounded scale-free covariance features,
context switch, and normalization fitted on training data only."""

import dataclasses

import numpy as np
import pytest

from blends.config import BlendsConfig, Config, ConfigError
from blends.learning.dataset import (
    BlendsSample,
    SampleError,
    context_from_fixes,
    label_from_state,
    sample_from_states,
    synthetic_sample,
)
from blends.learning.features import (
    FeatureNormalizer,
    compute_features,
    covariance_features,
    feature_names,
)
from blends.navigation.state import boxminus, boxplus


@pytest.fixture(scope="module")
def sample():
    return synthetic_sample(np.random.default_rng(0), k=400, outage=(30.0, 15.0))


def test_feature_names_and_shapes(sample):
    paper, ctx = feature_names("paper"), feature_names("context")
    assert len(paper) == 2 * 15 + 2 * (15 + 105) == 270
    assert len(ctx) == 282 and ctx[:270] == paper
    assert len(set(ctx)) == len(ctx)
    f = compute_features(sample, BlendsConfig())
    assert f.shape == (400, 270) and f.dtype == np.float64
    g = compute_features(sample, BlendsConfig(feature_set="context"))
    np.testing.assert_array_equal(g[:, :270], f)
    with pytest.raises(ValueError):
        feature_names("everything")


def test_covariance_features_bounded_and_scale_free(sample):
    cfg = BlendsConfig(feature_log_sigma_max=9.0)
    scale = np.asarray(cfg.correction_scale_si)
    # Diffuse to the point of overflow-prone values: 1e24 variance, and a tiny one.
    P = sample.P_b.copy()
    P[-1] *= 1e14
    P[0] *= 1e-30
    f = covariance_features(P, scale, 9.0)
    assert np.all(np.isfinite(f))
    assert np.abs(f[:, :15]).max() <= 9.0 and np.abs(f[:, 15:]).max() <= 1.0
    assert np.all(f[-1, :15] == 9.0) and np.all(f[0, :15] == -9.0)
    # Correlations do not change under per-state rescaling; log sigma shifts by ln(a).
    a = np.exp(np.random.default_rng(1).uniform(-2, 2, 15))
    f1 = covariance_features(sample.P_f, scale, 50.0)
    f2 = covariance_features(a[:, None] * sample.P_f * a[None, :], scale, 50.0)
    np.testing.assert_allclose(f2[:, 15:], f1[:, 15:], atol=1e-12)
    np.testing.assert_allclose(f2[:, :15] - f1[:, :15], np.broadcast_to(np.log(a), (400, 15)),
                               atol=1e-12)
    # Upper-triangle order: (0,1) first, (13,14) last.
    i, j = 2, 7
    name = feature_names("paper")[30 + 15 + [(r, c) for r in range(15)
                                              for c in range(r + 1, 15)].index((i, j))]
    assert name == "P_f.rho.dp_d.psi_e"
    rho = sample.P_f[:, i, j] / np.sqrt(sample.P_f[:, i, i] * sample.P_f[:, j, j])
    np.testing.assert_allclose(f1[:, 15 + [(r, c) for r in range(15)
                                            for c in range(r + 1, 15)].index((i, j))], rho)


def test_dx_features_signed_log(sample):
    cfg = BlendsConfig()
    big = dataclasses.replace(sample, dx_b=sample.dx_b * 1e6)
    f = compute_features(big, cfg)
    assert np.abs(f[:, 15:30]).max() < 40.0  # asinh: logarithmic for outliers
    small = compute_features(sample, cfg)[:, 15:30]
    np.testing.assert_allclose(small, np.arcsinh(sample.dx_b / np.asarray(
        cfg.correction_scale_si)))


def test_context_features(sample):
    cfg = BlendsConfig(feature_set="context", context_time_since_fix_max_s=5.0,
                       context_gnss_sigma_max_m=50.0)
    s = dataclasses.replace(sample, time_since_fix=sample.time_since_fix.copy())
    s.time_since_fix[:3] = np.inf  # before the first fix
    f = compute_features(s, cfg)[:, 270:]
    names = feature_names("context")[270:]
    col = {n: f[:, i] for i, n in enumerate(names)}
    np.testing.assert_allclose(col["ctx.v_n"], s.x_ref[:, 3])
    np.testing.assert_allclose(col["ctx.sin_yaw"] ** 2 + col["ctx.cos_yaw"] ** 2, 1.0)
    np.testing.assert_array_equal(col["ctx.gnss_available"], s.gnss_available.astype(float))
    assert col["ctx.log1p_time_since_fix"].max() == pytest.approx(np.log1p(5.0))
    out = ~s.gnss_available
    assert np.all(col["ctx.log_gnss_sigma_n"][out] == pytest.approx(np.log(50.0)))
    np.testing.assert_allclose(col["ctx.log_gnss_sigma_d"][~out], np.log(s.gnss_sigma[~out, 2]))


def test_normalizer_fit_on_train_only(sample):
    cfg = BlendsConfig()
    other = synthetic_sample(np.random.default_rng(9), k=300)
    ftr = [compute_features(sample, cfg), compute_features(other, cfg)]
    norm = FeatureNormalizer.fit(ftr, clip=10.0)
    allf = np.concatenate(ftr)
    varying = allf.std(0) > 1e-6
    np.testing.assert_allclose(norm.mean, allf.mean(0))
    np.testing.assert_allclose(norm.std[varying], allf.std(0)[varying])
    assert np.all(norm.std[:15] == 1.0)  # dx_f == 0: constant, centred, not amplified
    z = norm.apply(allf)
    np.testing.assert_allclose(z[:, varying].mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(z[:, varying].std(0), 1.0, atol=1e-6)
    shifted = allf.copy()
    shifted[:, :15] = 1e3
    assert norm.apply(shifted).max() == 10.0
    with pytest.raises(ValueError):
        norm.apply(allf[:, :100])
    with pytest.raises(ValueError):
        FeatureNormalizer.fit([], clip=10.0)


def test_sample_validation(sample):
    base = dict(sample.__dict__)
    bad_shape = dict(base, P_b=base["P_b"][:, :14, :14])
    with pytest.raises(SampleError, match="P_b"):
        BlendsSample(**bad_shape)
    t = base["t"].copy()
    t[5] = t[4]
    with pytest.raises(SampleError, match="increasing"):
        BlendsSample(**dict(base, t=t))
    P_b = base["P_b"].copy()
    P_b[-1, 0, 0] = np.inf
    with pytest.raises(SampleError, match="non-finite"):
        BlendsSample(**dict(base, P_b=P_b))
    P_f = base["P_f"].copy()
    P_f[3, 4, 4] = 0.0
    with pytest.raises(SampleError, match="variances"):
        BlendsSample(**dict(base, P_f=P_f))
    with pytest.raises(SampleError, match="d_label"):
        BlendsSample(**dict(base, d_label=np.zeros((3, 15))))
    s = BlendsSample(**dict(base, d_label=None, gnss_available=base["gnss_available"].astype(int)))
    assert s.gnss_available.dtype == bool and not s.has_label and len(s) == 400


def test_label_and_state_helpers(sample):
    rng = np.random.default_rng(2)
    d = sample.d_label
    x_label = boxplus(sample.x_ref, d)
    np.testing.assert_allclose(label_from_state(x_label, sample.x_ref), d, atol=1e-8)
    x_b = boxplus(sample.x_ref, sample.dx_b)
    built = sample_from_states(sample.t, sample.x_ref, sample.P_f, x_b, sample.P_b,
                               sample.gnss_available, sample.time_since_fix, sample.gnss_sigma,
                               x_label=x_label, name="n", outages=sample.outages)
    np.testing.assert_array_equal(built.dx_f, 0.0)
    np.testing.assert_allclose(built.dx_b, boxminus(x_b, sample.x_ref))
    np.testing.assert_allclose(built.d_label, d, atol=1e-8)
    used = rng.random(10) < 0.5
    used[0] = False
    used[1] = True
    t = np.arange(10) * 0.2
    sig = rng.uniform(1, 2, (10, 3))
    avail, since, gs = context_from_fixes(t, used, sig)
    assert since[0] == np.inf and since[1] == 0.0
    for k in range(1, 10):
        last = max(i for i in range(k + 1) if used[i])
        assert since[k] == pytest.approx(t[k] - t[last])
    assert np.all(np.isnan(gs[~used])) and np.all(gs[used] == sig[used])


def test_config_section():
    c = Config.from_dict({"blends": {"feature_set": "context", "d_model": 32}})
    assert c.blends.feature_set == "context" and c.blends.d_model == 32
    assert Config().blends == BlendsConfig()
    with pytest.raises(ConfigError, match="feature_set"):
        Config.from_dict({"blends": {"feature_set": "all"}})
    with pytest.raises(ConfigError, match="unknown key"):
        Config.from_dict({"blends": {"d_modle": 32}})
    with pytest.raises(ConfigError):
        BlendsConfig(window_len=100, window_overlap=60)
    scale = BlendsConfig(correction_attitude_deg=1.0).correction_scale_si
    assert len(scale) == 15 and scale[6] == pytest.approx(np.pi / 180)


def test_window_mean_over_irregular_epochs():
    from blends.learning.features import window_mean

    t = np.array([0.0, 1.0, 1.5, 4.0, 10.0])
    x = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    valid = np.array([True, True, False, True, True])
    got = window_mean(t, x, valid, 1.0)[:, 0]
    np.testing.assert_allclose(got, [1.5, 1.5, 2.0, 4.0, 5.0])
    assert window_mean(t, x, np.zeros(5, bool), 1.0).tolist() == [[0.0]] * 5


def test_flight_feature_set_groups_and_ablation():
    import dataclasses as dc

    from blends.config import BlendsConfig
    from blends.learning.dataset import synthetic_sample
    from blends.learning.features import CONTEXT_GROUPS, compute_features, feature_names

    rng = np.random.default_rng(3)
    s = synthetic_sample(rng, k=300, outage=(20.0, 10.0))
    inno = rng.normal(0.0, 1.0, (300, 3)) + [2.0, 0.0, 0.0]  # a biased residual along north
    s = dc.replace(s, innovation=np.where(s.gnss_available[:, None], inno, np.nan),
                   innovation_sigma=np.where(s.gnss_available[:, None], np.ones((300, 3)), np.nan))
    full = BlendsConfig(feature_set="flight")
    names = feature_names("flight", full.context_groups)
    f = compute_features(s, full)
    assert f.shape == (300, len(names)) and np.all(np.isfinite(f))
    assert len(names) == len(feature_names("context")) + sum(
        len(CONTEXT_GROUPS[g]) for g in full.context_groups)
    col = names.index("resid.flight.n")
    assert np.allclose(f[:, col], np.arcsinh(inno[s.gnss_available, 0].mean()))
    for group in full.context_groups:  # each ablation drops exactly its columns
        kept = tuple(g for g in full.context_groups if g != group)
        cfg = BlendsConfig(feature_set="flight", context_groups=kept)
        assert compute_features(s, cfg).shape[1] == len(names) - len(CONTEXT_GROUPS[group])
    # The configuration knows the groups the features have, in their order.
    from blends.config import CONTEXT_GROUP_NAMES

    assert tuple(CONTEXT_GROUPS) == CONTEXT_GROUP_NAMES


def test_accuracy_step_level_reads_the_error_steps_at_accuracy_jumps():
    from blends.learning.features import accuracy_step_level

    t = np.arange(0.0, 40.0, 0.2)
    sigma = np.ones((t.size, 3))
    worse = (t >= 10.0) & (t < 20.0)  # a satellite lost: accuracy and error step together
    sigma[worse] *= 1.3
    inno = np.zeros((t.size, 3))
    step = np.array([0.8, -0.5, 1.2])
    inno[worse] = step  # a filter trusting its inertial solution: the innovation steps
    used = np.ones(t.size, dtype=bool)
    used[(t >= 30.0) & (t < 33.0)] = False  # an outage: no step is read across it
    sigma[t >= 33.0] *= 1.5
    inno[np.flatnonzero(t >= 33.0)[0]] = [9.0, 9.0, 9.0]  # its drift
    level = accuracy_step_level(t, inno, used, sigma)
    np.testing.assert_allclose(level[worse], np.broadcast_to(step, (worse.sum(), 3)))
    np.testing.assert_allclose(level[~worse], 0.0, atol=1e-12)
    # the slow wander of the accuracy alone reads as no step
    wander = np.exp(0.005 * np.sin(t))[:, None] * np.ones((1, 3))
    assert np.all(accuracy_step_level(t, np.ones((t.size, 3)), used, wander) == 0.0)


def test_steps_group_adds_the_step_level_and_its_flight_mean(sample):
    from blends.learning.features import CONTEXT_GROUPS, accuracy_step_level

    k = len(sample)
    sig = np.where(sample.gnss_available[:, None], 1.0, np.nan) * np.ones((k, 3))
    sig[k * 3 // 4:] *= 1.2  # one satellite-set change, after the outage
    inno = np.where(sample.gnss_available[:, None], 0.0, np.nan) * np.ones((k, 3))
    inno[k * 3 // 4:] += [0.5, 0.0, -1.0]
    s = dataclasses.replace(sample, innovation=inno, gnss_sigma=sig,
                            innovation_sigma=np.where(np.isnan(inno), np.nan, 1.0))
    groups = ("accuracy", "steps")
    cfg = BlendsConfig(feature_set="flight", context_groups=groups)
    names = feature_names("flight", groups)
    f = compute_features(s, cfg)
    assert f.shape[1] == len(feature_names("flight", ("accuracy",))) + len(CONTEXT_GROUPS["steps"])
    level = accuracy_step_level(s.t, inno, s.gnss_available, sig)
    assert np.abs(level).max() > 0.4  # the change is read
    np.testing.assert_allclose(f[:, names.index("step.d")], np.arcsinh(level[:, 2]))
    whole = level[s.gnss_available].mean(axis=0)
    np.testing.assert_allclose(f[:, names.index("step.flight.n")], np.arcsinh(whole[0]))
