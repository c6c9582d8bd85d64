"""Loss terms: zero at the label, growing with the error, correct SO(3) geometry, finite
gradients at zero rotation, Gaussian NLL and NEES against independent references."""

import dataclasses

import mpmath
import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from blends.config import BlendsConfig
from blends.learning.loss import (
    LossScales,
    bcl_loss,
    gaussian_nll_t,
    loss_terms,
    nees,
    rotation_error_sq_t,
    rotation_error_vec,
    rotation_error_vec_t,
)
from blends.navigation.rotation import so3_exp, so3_log


def _cov(rng, k, n=15):
    a = rng.normal(size=(k, n, n))
    return torch.as_tensor(a @ a.transpose(0, 2, 1) / n + 0.1 * np.eye(n))


def test_terms_zero_at_label_and_growing():
    rng = np.random.default_rng(0)
    label = torch.as_tensor(rng.normal(scale=0.3, size=(50, 15)))
    P = _cov(rng, 50)
    at_label = loss_terms(label, label.clone(), P)
    for key in ("Lp", "Lv", "LR"):
        assert float(at_label[key].abs().max()) < 1e-20, key
    direction = torch.as_tensor(rng.normal(size=(50, 15)))
    prev = {key: 0.0 for key in ("Lp", "Lv", "LR")}
    for step in (0.01, 0.05, 0.2, 0.5):
        terms = loss_terms(label, label + step * direction, P)
        for key in prev:
            value = float(terms[key].mean())
            assert value > prev[key], (key, step)
            prev[key] = value
    # Squared errors exactly where they can be computed by hand.
    est = label + step * direction
    np.testing.assert_allclose(terms["Lp"].numpy(),
                               ((label[:, :3] - est[:, :3]) ** 2).sum(-1).numpy(), rtol=1e-14)
    np.testing.assert_allclose(terms["Lv"].numpy(),
                               ((label[:, 3:6] - est[:, 3:6]) ** 2).sum(-1).numpy(), rtol=1e-14)
    np.testing.assert_allclose(terms["Lc"].numpy(),
                               torch.diagonal(P, dim1=1, dim2=2).sum(-1).numpy(), rtol=1e-14)


def test_rotation_term_known_rotation():
    # 0.3 rad about down: the whole error
    a = torch.tensor([[0.0, 0.0, 0.3]], dtype=torch.float64)
    z = torch.zeros(1, 3, dtype=torch.float64)
    assert float(rotation_error_sq_t(a, z)) == pytest.approx(0.09, rel=1e-14)
    assert float(rotation_error_sq_t(z, a)) == pytest.approx(0.09, rel=1e-14)
    # Same axis: angles subtract.
    b = torch.tensor([[0.0, 0.0, 0.1]], dtype=torch.float64)
    assert float(rotation_error_sq_t(a, b)) == pytest.approx(0.04, rel=1e-12)
    # 170 deg + 170 deg the other way round: the shortest way is 20 deg, not 340.
    big = torch.tensor([[np.deg2rad(170.0), 0.0, 0.0]], dtype=torch.float64)
    assert float(rotation_error_sq_t(big, -big)) == pytest.approx(np.deg2rad(20.0) ** 2,
                                                                   rel=1e-10)


def test_rotation_error_matches_matrix_definition():
    rng = np.random.default_rng(1)
    pa = rng.normal(scale=1.0, size=(200, 3))
    pb = rng.normal(scale=1.0, size=(200, 3))
    ref = so3_log(so3_exp(pa) @ np.swapaxes(so3_exp(pb), -1, -2))
    got = rotation_error_vec_t(torch.as_tensor(pa), torch.as_tensor(pb)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-12)
    np.testing.assert_allclose(rotation_error_vec(pa, pb), ref, atol=1e-12)
    sq = rotation_error_sq_t(torch.as_tensor(pa), torch.as_tensor(pb)).numpy()
    np.testing.assert_allclose(sq, (ref**2).sum(-1), rtol=1e-10, atol=1e-15)
    # Non-commuting: differs from the naive vector difference for large angles.
    assert np.abs(ref - (pa - pb)).max() > 0.1


def test_rotation_gradients_finite_and_correct_near_zero():
    rng = np.random.default_rng(2)
    base = rng.normal(scale=0.5, size=(3, 3))
    for offset in (0.0, 1e-9, 1e-4, 0.3):
        a = torch.tensor(base + offset * rng.normal(size=(3, 3)), requires_grad=True)
        b = torch.tensor(base, requires_grad=True)
        loss = rotation_error_sq_t(a, b).sum()
        ga, gb = torch.autograd.grad(loss, (a, b))
        assert torch.all(torch.isfinite(ga)) and torch.all(torch.isfinite(gb))
    # Equal inputs: exactly zero error and zero gradient.
    a = torch.tensor(base, requires_grad=True)
    loss = rotation_error_sq_t(a, a.detach().clone()).sum()
    (g,) = torch.autograd.grad(loss, a)
    assert loss.item() == pytest.approx(0.0, abs=1e-28) and float(g.abs().max()) < 1e-12
    for scale in (1e-5, 0.7):
        pa = torch.tensor(rng.normal(scale=scale, size=(2, 3)), requires_grad=True)
        pb = torch.tensor(rng.normal(scale=scale, size=(2, 3)), requires_grad=True)
        assert torch.autograd.gradcheck(rotation_error_sq_t, (pa, pb), eps=1e-7, atol=1e-7)
        assert torch.autograd.gradcheck(rotation_error_vec_t, (pa, pb), eps=1e-7, atol=1e-7)


def test_gaussian_nll_matches_scipy():
    rng = np.random.default_rng(3)
    d = torch.as_tensor(np.exp(rng.uniform(-6, 3, size=(10, 9))))  # mixed units
    P = d[:, :, None] * _cov(rng, 10, 9) * d[:, None, :]
    # Errors drawn from P (as in use): scipy's eigen-route is then accurate enough to compare.
    e = torch.einsum("kij,kj->ki", torch.linalg.cholesky(P), torch.as_tensor(
        rng.normal(size=(10, 9))))
    got = gaussian_nll_t(e, P).numpy()
    ref = np.array([-multivariate_normal(np.zeros(9), P[i].numpy()).logpdf(e[i].numpy())
                    for i in range(10)]) - 0.5 * 9 * np.log(2 * np.pi)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8)
    # 50-digit reference for one badly scaled case
    mpmath.mp.dps = 50
    Pm, em = mpmath.matrix(P[2].tolist()), mpmath.matrix(e[2].tolist())
    exact = 0.5 * ((em.T * mpmath.inverse(Pm) * em)[0] + mpmath.log(mpmath.det(Pm)))
    assert got[2] == pytest.approx(float(exact), rel=1e-12, abs=1e-12)


def test_bcl_total_is_the_weighted_sum():
    rng = np.random.default_rng(4)
    label = torch.as_tensor(rng.normal(size=(30, 15)))
    est = label + 0.1 * torch.as_tensor(rng.normal(size=(30, 15)))
    P = _cov(rng, 30)
    cfg = BlendsConfig(lambda_p=2.0, lambda_v=3.0, lambda_r=5.0, lambda_c=0.5, lambda_nll=0.25)
    total, parts = bcl_loss(label, est, P, cfg)
    expect = (2 * parts["Lp"] + 3 * parts["Lv"] + 5 * parts["LR"] + 0.5 * parts["Lc"]
              + 0.25 * parts["Lnll"])
    assert float(total) == pytest.approx(expect, rel=1e-12)
    no_nll, _ = bcl_loss(label, est, P, dataclasses.replace(cfg, lambda_nll=0.0))
    assert float(no_nll) == pytest.approx(expect - 0.25 * parts["Lnll"], rel=1e-12)


def test_nees_consistent_and_inconsistent():
    rng = np.random.default_rng(5)
    k = 4000
    P = 1e-4 * _cov(rng, k).numpy()  # centimetre / 0.5 deg level: rotations ~ vectors
    err = np.einsum("kij,kj->ki", np.linalg.cholesky(P), rng.normal(size=(k, 15)))
    label = np.zeros((k, 15))
    out = nees(label, -err, P)  # estimate = label + err
    # chi-square means 3 and 9; 4000 draws: standard errors about 0.04 and 0.07
    assert out["position"].mean() == pytest.approx(3.0, abs=0.2)
    assert out["nav9"].mean() == pytest.approx(9.0, abs=0.4)
    over = nees(label, -2.0 * err, P)  # errors twice the claimed sigma
    assert over["position"].mean() == pytest.approx(12.0, abs=0.8)


def test_nll_does_not_inflate_the_covariance():
    # Errors drawn from C: the mean NLL over an inflation a of P = a C is least at a = 1
    # (its derivative in ln a vanishes there), so the term pulls P to the true spread.
    rng = np.random.default_rng(4)
    a_mat = rng.normal(size=(9, 9))
    cov = a_mat @ a_mat.T + 9 * np.eye(9)
    e = torch.as_tensor(rng.multivariate_normal(np.zeros(9), cov, size=5000))
    log_a = torch.zeros((), dtype=torch.float64, requires_grad=True)
    mean_nll = gaussian_nll_t(e, torch.exp(log_a) * torch.as_tensor(cov).expand(5000, 9, 9))
    mean_nll.mean().backward()
    assert abs(float(log_a.grad)) < 0.1  # 4.5 (1 - E[e' C^-1 e] / 9): about 0 at a = 1
    values = {a: float(gaussian_nll_t(e, a * torch.as_tensor(cov).expand(5000, 9, 9)).mean())
              for a in (0.5, 0.8, 1.0, 1.25, 2.0)}
    assert min(values, key=values.get) == 1.0


def test_loss_scales_put_terms_in_label_units():
    d = torch.zeros(100, 15, dtype=torch.float64)
    d[:, 0] = 3.0  # position label 3 m, velocity 0.1 m/s, attitude 0.01 rad
    d[:, 3] = 0.1
    d[:, 6] = 0.01
    sc = LossScales.fit(d)
    assert sc.p == pytest.approx(9.0) and sc.v == pytest.approx(0.01)
    assert sc.r == pytest.approx(1e-4, rel=1e-3)
    cfg = BlendsConfig(lambda_c=0.0, lambda_nll=0.0)
    P = torch.eye(15, dtype=torch.float64).expand(100, 15, 15)
    # The forward filter's own estimate (dx = 0) scores 1 per term.
    _, parts = bcl_loss(d, torch.zeros_like(d), P, cfg, sc)
    assert parts["Lp"] == pytest.approx(1.0) and parts["Lv"] == pytest.approx(1.0)
    assert parts["LR"] == pytest.approx(1.0, rel=1e-3)
