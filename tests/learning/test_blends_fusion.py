"""BLENDS fusion: equals the classical TFS at D = I, c = 0; literal and information paths
agree; gradients are correct; diffuse and singular backward covariances are safe."""

import numpy as np
import pytest
import torch

from blends.config import BlendsConfig
from blends.learning import fusion as np_fusion
from blends.learning.dataset import synthetic_sample
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.fusion import information_from_covariance, to_state
from blends.learning.fusion_torch import blends_fusion, blends_fusion_cov
from blends.learning.network import BlendsModel
from blends.learning.training import predict, smooth_sample, torch_settings
from blends.navigation.state import boxminus


def tfs_reference(dx_f, P_f, dx_b, P_b):
    """DESIGN §5 in numpy: P_s = inv(inv(P_f) + inv(P_b)), dx_s = P_s (I_f dx_f + I_b dx_b)."""
    I_f = np.linalg.inv(P_f)
    I_b = np.linalg.inv(P_b)
    P_s = np.linalg.inv(I_f + I_b)
    rhs = np.einsum("kij,kj->ki", I_f, dx_f) + np.einsum("kij,kj->ki", I_b, dx_b)
    return np.einsum("kij,kj->ki", P_s, rhs), P_s


def scaled_errors(dx, P, dx_ref, P_ref):
    """Errors in units of the reference sigmas (state) and sigma_i sigma_j (covariance)."""
    sd = np.sqrt(np.diagonal(P_ref, axis1=-2, axis2=-1))
    e_dx = np.abs(dx - dx_ref) / sd
    e_P = np.abs(P - P_ref) / (sd[..., :, None] * sd[..., None, :])
    return e_dx.max(), e_P.max()


def make_model(sample, config=None, seed=0):
    config = config or BlendsConfig()
    torch.manual_seed(seed)
    norm = FeatureNormalizer.fit([compute_features(sample, config)], config.feature_clip)
    return BlendsModel(config, feature_names(config.feature_set), norm)


@pytest.fixture(scope="module")
def sample():
    # Diffuse backward covariance at the end: sigma x 1e5, variances ~1e10.
    return synthetic_sample(np.random.default_rng(11), k=700, outage=(60.0, 20.0),
                            diffuse_ratio=1e5)


def test_sample_is_realistic(sample):
    pb = np.diagonal(sample.P_b, axis1=1, axis2=2)
    assert pb[-1, :3].min() > 1e9  # diffuse at the end
    assert pb[0, :3].max() < 10.0
    # Forward sigma grows inside the outage
    assert np.sqrt(sample.P_f[~sample.gnss_available, 0, 0]).max() > 10.0


@pytest.mark.parametrize("window_len", [1024, 128])
def test_initial_blends_equals_tfs(sample, window_len):
    model = make_model(sample, BlendsConfig(window_len=window_len, window_overlap=32))
    dx_s, P_s = predict(model, sample)
    dx_ref, P_ref = tfs_reference(sample.dx_f, sample.P_f, sample.dx_b, sample.P_b)
    e_dx, e_P = scaled_errors(dx_s, P_s, dx_ref, P_ref)
    assert e_dx < 1e-9 and e_P < 1e-9
    # At the diffuse end the smoother is the forward filter.
    np.testing.assert_allclose(P_s[-1], sample.P_f[-1], rtol=1e-6, atol=0)


def test_initial_blends_equals_tfs_with_nonzero_forward_error(sample):
    rng = np.random.default_rng(3)
    dx_f = 0.3 * rng.normal(size=sample.dx_f.shape) * np.sqrt(
        np.diagonal(sample.P_f, axis1=1, axis2=2))
    s2 = type(sample)(**{**sample.__dict__, "dx_f": dx_f})
    dx_s, P_s = predict(make_model(s2), s2)
    dx_ref, P_ref = tfs_reference(s2.dx_f, s2.P_f, s2.dx_b, s2.P_b)
    assert max(scaled_errors(dx_s, P_s, dx_ref, P_ref)) < 1e-9


def test_smooth_sample_boxplus(sample):
    model = make_model(sample)
    x_s, P_s = smooth_sample(model, sample)
    dx_s, _ = predict(model, sample)
    assert x_s.shape == (len(sample), 16) and P_s.shape == (len(sample), 15, 15)
    np.testing.assert_allclose(boxminus(x_s, sample.x_ref), dx_s, atol=1e-6)
    np.testing.assert_array_equal(x_s, to_state(sample.x_ref, dx_s))


def test_tfs_insensitive_to_diffuse_scale(sample):
    """100x on the diffuse part of P_b changes nothing visible (DESIGN §4)."""
    diffuse = np.diagonal(sample.P_b, axis1=1, axis2=2)[:, 0] > 1e8
    assert 5 < diffuse.sum() < len(sample) // 2
    P_b = sample.P_b.copy()
    P_b[diffuse] *= 100.0
    b = type(sample)(**{**sample.__dict__, "P_b": P_b})
    model = make_model(sample)
    dx_a, P_a = predict(model, sample)
    dx_b, P_b = predict(model, b)
    e_dx, e_P = scaled_errors(dx_b, P_b, dx_a, P_a)
    assert e_dx < 1e-6 and e_P < 1e-6


def _random_problem(rng, k, n=15):
    def spd():
        a = rng.normal(size=(k, n, n))
        scale = np.exp(rng.uniform(-4, 2, size=(k, n)))
        p = a @ a.transpose(0, 2, 1) + n * np.eye(n)
        return scale[:, :, None] * p * scale[:, None, :]

    return (rng.normal(size=(k, n)), spd(), rng.normal(size=(k, n)), spd())


def test_literal_and_information_paths_agree():
    rng = np.random.default_rng(0)
    dx_f, P_f, dx_b, P_b = _random_problem(rng, 20)
    s_f, s_b, c = (torch.as_tensor(rng.normal(scale=0.7, size=(20, 15))) for _ in range(3))
    a = blends_fusion(dx_f, information_from_covariance(P_f), dx_b,
                      information_from_covariance(P_b), s_f, s_b, c)
    b = blends_fusion_cov(dx_f, P_f, dx_b, P_b, s_f, s_b, c)
    # Literal definition in numpy: P~ = D P D, plain inverses.
    d_f, d_b = np.exp(s_f.numpy()), np.exp(s_b.numpy())
    pt_f = d_f[:, :, None] * P_f * d_f[:, None, :]
    pt_b = d_b[:, :, None] * P_b * d_b[:, None, :]
    dx_ref, P_ref = tfs_reference(dx_f, pt_f, dx_b, pt_b)
    dx_ref = dx_ref + c.numpy()
    # The numpy fusion (inference) too.
    n = np_fusion.blends_fusion(dx_f, information_from_covariance(P_f), dx_b,
                                information_from_covariance(P_b), s_f.numpy(), s_b.numpy(),
                                c.numpy())
    for dx_s, P_s in (a, b, n):
        assert max(scaled_errors(np.asarray(dx_s), np.asarray(P_s), dx_ref, P_ref)) < 1e-9


@pytest.mark.parametrize("n", [15, 18], ids=["nav", "gnss_error"])
def test_ensemble_fusion_is_each_members_fusion_and_their_mean_p(n):
    """One pass over the shared information matrices for M members (with the 18 states, s
    and c on the first 15 and a diagonal information added) gives each member's own
    fusion and the mean of their P; a member whose fused information is not positive
    definite is refused."""
    rng = np.random.default_rng(4)
    k, members = 30, 3
    dx_f, P_f, dx_b, P_b = _random_problem(rng, k, n)
    I_f, I_b = information_from_covariance(P_f), information_from_covariance(P_b)
    s_f, s_b, c = (rng.normal(scale=0.7, size=(members, k, 15)) for _ in range(3))
    info_add, vec_add = rng.uniform(0.1, 2.0, size=n), rng.normal(size=(k, n))
    dx_m, P_mean = np_fusion.ensemble_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add,
                                             vec_add)
    assert dx_m.shape == (members, k, n) and P_mean.shape == (k, n, n)
    alone = [np_fusion.blends_fusion(dx_f, I_f, dx_b, I_b, s_f[m], s_b[m], c[m], info_add,
                                     vec_add) for m in range(members)]
    for m, (dx, _) in enumerate(alone):
        np.testing.assert_array_equal(dx_m[m], dx)
    np.testing.assert_allclose(P_mean, np.mean([P for _, P in alone], axis=0), rtol=1e-14)
    assert np.abs(dx_m[0] - dx_m[1]).max() > 0.1  # the members differ
    bad = I_b.copy()
    bad[7] = -1e6 * I_f[7]  # a negative diagonal at one epoch, for every member
    with pytest.raises(np.linalg.LinAlgError, match="at 1 epochs"):
        np_fusion.ensemble_fusion(dx_f, I_f, dx_b, bad, s_f, s_b, c)


def test_scaling_semantics():
    """Inflating the backward covariance hands the estimate to the forward filter."""
    rng = np.random.default_rng(1)
    dx_f, P_f, dx_b, P_b = _random_problem(rng, 4)
    zeros = torch.zeros(4, 15, dtype=torch.float64)
    big = torch.full((4, 15), 20.0, dtype=torch.float64)
    I_f, I_b = information_from_covariance(P_f), information_from_covariance(P_b)
    dx_s, P_s = blends_fusion(dx_f, I_f, dx_b, I_b, zeros, big, zeros)
    np.testing.assert_allclose(dx_s.numpy(), dx_f, atol=1e-6)
    dx_s, _ = blends_fusion(dx_f, I_f, dx_b, I_b, big, zeros, zeros)
    np.testing.assert_allclose(dx_s.numpy(), dx_b, atol=1e-6)
    c = torch.as_tensor(rng.normal(size=(4, 15)))
    dx_c, _ = blends_fusion(dx_f, I_f, dx_b, I_b, zeros, zeros, c)
    dx_0, _ = blends_fusion(dx_f, I_f, dx_b, I_b, zeros, zeros, zeros)
    np.testing.assert_allclose((dx_c - dx_0).numpy(), c.numpy(), atol=1e-12)


@pytest.mark.parametrize("n, fast", [(6, False), (15, True)])
def test_fusion_gradcheck(n, fast):
    """Full Jacobians for a small state; random projections (fast mode) for the 15 states."""
    rng = np.random.default_rng(2)
    k = 2
    dx_f, P_f, dx_b, P_b = _random_problem(rng, k, n)

    def t(x):
        return torch.tensor(x, dtype=torch.float64, requires_grad=True)

    inputs = (t(dx_f), t(dx_b), t(0.3 * rng.normal(size=(k, n))),
              t(0.3 * rng.normal(size=(k, n))), t(rng.normal(size=(k, n))))
    I_f = information_from_covariance(P_f)
    I_b = information_from_covariance(P_b)

    def f_info(dxf, dxb, sf, sb, c):
        return blends_fusion(dxf, I_f, dxb, I_b, sf, sb, c)

    def f_cov(dxf, dxb, sf, sb, c):
        return blends_fusion_cov(dxf, P_f, dxb, P_b, sf, sb, c)

    with torch_settings(1):
        for f in (f_info, f_cov):
            assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4,
                                            fast_mode=fast)


def test_information_of_diffuse_and_singular_covariances():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(15, 15))
    r = a @ a.T + 15 * np.eye(15)
    sig = np.r_[np.ones(3), 1e6 * np.ones(12)]  # sigma 1e6: variance 1e12
    P = sig[:, None] * r * sig[None, :]
    info = information_from_covariance(P[None])[0]
    ref = np.linalg.inv(r) / np.outer(sig, sig)
    np.testing.assert_allclose(info, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    # Rank-deficient (one exactly dependent state) and slightly indefinite: bounded, no error.
    P_sing = r.copy()
    P_sing[:, 1] = P_sing[:, 0]
    P_sing[1, :] = P_sing[0, :]
    P_neg = r - (np.linalg.eigvalsh(r)[0] + 1e-9) * np.eye(15)
    out = information_from_covariance(np.stack([P_sing, P_neg, r]))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, out.transpose(0, 2, 1), rtol=0, atol=0)
    np.testing.assert_allclose(out[2], np.linalg.inv(r), rtol=1e-10, atol=1e-14)
    assert np.abs(out[:2]).max() < 1e14  # capped by the eigenvalue floor
    # Still a (numerically) positive semi-definite information matrix.
    w = np.linalg.eigvalsh(out[0])
    assert w.min() > -1e-6 * w.max()
