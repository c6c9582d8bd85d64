"""Smoothers proven on linear-Gaussian models: TFS == RTSS == batch least squares (DESIGN 7).

Also: information filter == covariance filter step by step, fusion limits (zero and diffuse
backward information), the closed-loop residual subtlety of RTS, a filterpy oracle, and the
same code on the INS manifold (16/15 states through state.boxplus/boxminus).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from blends.navigation import linear, smoothers, state
from blends.navigation.records import FilterRecords
from blends.navigation.rotation import dcm_to_quat, euler_to_dcm, skew
from blends.navigation.smoothers import InformationRecords, rtss, tfs, two_filter_fusion

ADD, SUB = np.add, np.subtract
TOL = 1e-9


def sigma_scaled_errors(x, P, x_ref, P_ref):
    """Mean differences in reference sigmas; covariance differences in sigma_i sigma_j."""
    sig = np.sqrt(np.einsum("...ii->...i", P_ref))
    ex = np.abs(np.asarray(x) - x_ref) / sig
    ep = np.abs(np.asarray(P) - P_ref) / (sig[..., :, None] * sig[..., None, :])
    return ex.max(), ep.max()


def assert_same(traj, ref, tol=TOL):
    ex, ep = sigma_scaled_errors(traj.x, traj.P, ref.x, ref.P)
    assert ex < tol and ep < tol, (ex, ep)


@pytest.fixture(scope="module", params=[0, 1, 2])
def problem(request):
    rng = np.random.default_rng(1000 + request.param)
    model, mask = linear.random_model(rng, n_epochs=80, gap=(30, 45))
    x0 = np.array([10.0, 1.0, -5.0, 0.5, 0.05])
    P0 = np.diag([4.0, 1.0, 4.0, 1.0, 0.1])
    _, z = linear.simulate(model, rng, x0, P0)
    z[~mask] = np.nan  # epochs without a measurement must never be read
    fwd = linear.kalman_forward(model, z, mask, x0, P0)
    bwd = linear.information_backward(model, z, mask)
    batch = linear.batch_least_squares(model, z, mask, x0, P0)
    return dict(model=model, mask=mask, z=z, x0=x0, P0=P0, fwd=fwd, bwd=bwd, batch=batch)


# ---------------------------------------------------------------------------------------------
# The equivalence (DESIGN 7)


def test_model_has_gap_and_time_varying_F(problem):
    model, mask = problem["model"], problem["mask"]
    assert not mask[30:45].any() and mask.sum() > 40
    assert np.abs(model.F[1:] - model.F[:-1]).max() > 1e-3


def test_tfs_equals_batch_least_squares(problem):
    assert_same(tfs(problem["fwd"], problem["bwd"], ADD, SUB), problem["batch"])


def test_rtss_equals_batch_least_squares(problem):
    assert_same(rtss(problem["fwd"], ADD, SUB), problem["batch"])


def test_tfs_equals_rtss(problem):
    assert_same(tfs(problem["fwd"], problem["bwd"], ADD, SUB), rtss(problem["fwd"], ADD, SUB))


def test_smoothing_improves_on_the_filter(problem):
    """Smoothed means differ from the filter's (else the equality tests prove little)."""
    fwd, batch = problem["fwd"], problem["batch"]
    ex, _ = sigma_scaled_errors(fwd.x_post, fwd.P_post, batch.x, batch.P)
    assert ex > 0.1


def test_smoothed_covariances_no_larger_than_forward(problem):
    fwd = problem["fwd"]
    for traj in (tfs(fwd, problem["bwd"], ADD, SUB), rtss(fwd, ADD, SUB)):
        eig = np.linalg.eigvalsh(fwd.P_post - traj.P)
        assert eig.min() >= -1e-12, eig.min()
        # and strictly smaller where later measurements exist (gap epochs especially)
        assert np.trace(fwd.P_post[35] - traj.P[35]) > 0.1 * np.trace(fwd.P_post[35])


def test_smoothed_covariance_no_larger_than_backward(problem):
    bwd = problem["bwd"].records
    traj = tfs(problem["fwd"], problem["bwd"], ADD, SUB)
    ok = np.isfinite(bwd.P_prior).all(axis=(1, 2))
    assert ok.sum() > 50
    assert np.linalg.eigvalsh(bwd.P_prior[ok] - traj.P[ok]).min() >= -1e-12


def test_rtss_end_epoch_equals_forward(problem):
    fwd = problem["fwd"]
    traj = rtss(fwd, ADD, SUB)
    np.testing.assert_array_equal(traj.x[-1], fwd.x_post[-1])
    np.testing.assert_array_equal(traj.P[-1], fwd.P_post[-1])


def test_tfs_end_epoch_equals_forward_posterior_with_update(problem):
    """At the last epoch the backward prior holds no information: TFS = forward posterior."""
    fwd = problem["fwd"]
    traj = tfs(fwd, problem["bwd"], ADD, SUB)
    np.testing.assert_allclose(traj.x[-1], fwd.x_post[-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.P[-1], fwd.P_post[-1], rtol=1e-12, atol=1e-15)


def test_tfs_with_diffuse_covariance_backward_filter(problem):
    """A covariance-form backward filter from a diffuse prior approaches the information
    filter, and its TFS does not move when the diffuse scale changes by 100x."""
    p = problem
    n = p["model"].n
    trajs = {}
    for scale in (1e6, 1e8):
        bwd = linear.covariance_backward(p["model"], p["z"], p["mask"], scale * np.eye(n))
        trajs[scale] = tfs(p["fwd"], bwd, ADD, SUB)
        assert trajs[scale].meta["backward_form"] == "covariance"
    ex, ep = sigma_scaled_errors(trajs[1e6].x, trajs[1e6].P, trajs[1e8].x, trajs[1e8].P)
    assert ex < 1e-4 and ep < 1e-4, (ex, ep)
    assert_same(trajs[1e8], p["batch"], tol=1e-5)


# ---------------------------------------------------------------------------------------------
# Backward filters


def test_information_filter_equals_covariance_filter_step_by_step(problem):
    p = problem
    model = p["model"]
    rng = np.random.default_rng(7)
    a = rng.normal(size=(model.n, model.n))
    P_N = a @ a.T + 0.5 * np.eye(model.n)
    x_N = rng.normal(size=model.n)
    I_N = np.linalg.inv(P_N)
    info = linear.information_backward(model, p["z"], p["mask"], I_N=I_N, y_N=I_N @ x_N)
    cov = linear.covariance_backward(model, p["z"], p["mask"], P_N, x_N=x_N)
    for tag in ("prior", "post"):
        P_c = getattr(cov, f"P_{tag}")
        x_c = getattr(cov, f"x_{tag}")
        P_i = getattr(info.records, f"P_{tag}")
        x_i = getattr(info.records, f"x_{tag}") + getattr(info.records, f"dx_{tag}")
        for k in range(len(model)):  # every epoch, both before and after the update
            ex, ep = sigma_scaled_errors(x_i[k], P_i[k], x_c[k], P_c[k])
            assert ex < TOL and ep < TOL, (tag, k, ex, ep)
            # the information itself, against the inverse of the covariance filter's P
            I_c = np.linalg.inv(P_c[k])
            I_k = getattr(info, f"I_{tag}")[k]
            assert np.abs(I_k - I_c).max() <= 1e-9 * np.abs(I_c).max(), (tag, k)
            y_k = getattr(info, f"y_{tag}")[k]
            assert np.abs(y_k - I_c @ x_c[k]).max() <= 1e-9 * np.abs(I_c).max() * (
                1 + np.abs(x_c[k]).max()), (tag, k)
    # innovations are the same too where a fix was used
    m = p["mask"]
    np.testing.assert_allclose(info.records.innovation[m], cov.innovation[m], atol=1e-9)


def test_information_backward_starts_without_information(problem):
    info = problem["bwd"]
    assert info.direction == -1
    np.testing.assert_array_equal(info.I_prior[-1], 0.0)
    np.testing.assert_array_equal(info.y_prior[-1], 0.0)
    assert np.isnan(info.records.P_prior[-1]).all()  # no covariance exists there
    # information only grows through updates
    m = problem["mask"]
    k = np.flatnonzero(m)[-3]
    assert np.linalg.eigvalsh(info.I_post[k] - info.I_prior[k]).min() >= -1e-12
    # the backward transition records point from k+1 to k
    np.testing.assert_allclose(info.records.Phi[:-1] @ problem["model"].F,
                               np.broadcast_to(np.eye(5), problem["model"].F.shape), atol=1e-12)


def test_information_backward_with_singular_process_noise():
    """Q singular in some directions (a constant): the Woodbury prediction never needs Q^-1."""
    rng = np.random.default_rng(3)
    model, mask = linear.random_model(rng, n_epochs=40, gap=(10, 20))
    q = model.Q.copy()
    q[:, 4, :] = q[:, :, 4] = 0.0  # the bias becomes a random constant
    model = dataclasses.replace(model, Q=q)
    x0 = np.zeros(5)
    P0 = np.diag([4.0, 1.0, 4.0, 1.0, 0.1])
    _, z = linear.simulate(model, rng, x0, P0)
    fwd = linear.kalman_forward(model, z, mask, x0, P0)
    traj_tfs = tfs(fwd, linear.information_backward(model, z, mask), ADD, SUB)
    assert_same(traj_tfs, rtss(fwd, ADD, SUB))


def test_tfs_rejects_mismatched_records(problem):
    fwd, bwd = problem["fwd"], problem["bwd"]
    shifted = dataclasses.replace(bwd.records, t=bwd.records.t + 0.01)
    with pytest.raises(ValueError, match="epochs differ"):
        tfs(fwd, dataclasses.replace(bwd, records=shifted), ADD, SUB)
    short = linear.kalman_forward(
        linear.LinearModel(problem["model"].t[:-1], problem["model"].F[:-1],
                           problem["model"].Q[:-1], problem["model"].H[:-1],
                           problem["model"].R[:-1]),
        problem["z"][:-1], problem["mask"][:-1], problem["x0"], problem["P0"])
    with pytest.raises(ValueError, match="length"):
        tfs(short, bwd, ADD, SUB)
    with pytest.raises(ValueError, match="direction"):
        tfs(fwd, fwd, ADD, SUB)  # two forward passes would count every measurement twice


# ---------------------------------------------------------------------------------------------
# two_filter_fusion limits


def random_spd(rng, shape, n, scale=1.0):
    a = rng.normal(size=shape + (n, n))
    return scale * (a @ np.swapaxes(a, -1, -2) / n + 0.1 * np.eye(n))


def test_fusion_with_zero_information_returns_forward():
    rng = np.random.default_rng(11)
    n_ep, n = 50, 5
    x_ref = rng.normal(size=(n_ep, n))
    dx_f = rng.normal(size=(n_ep, n))  # general form: forward error estimate need not be 0
    P_f = random_spd(rng, (n_ep,), n)
    dx_b = 1e3 * rng.normal(size=(n_ep, n))  # must not matter at all
    x_s, dx_s, P_s = two_filter_fusion(x_ref, dx_f, P_f, dx_b, I_b=np.zeros((n_ep, n, n)),
                                       boxplus=ADD)
    np.testing.assert_allclose(dx_s, dx_f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(x_s, x_ref + dx_f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P_s, P_f, rtol=1e-12, atol=1e-13)


def test_fusion_with_diffuse_covariance_matches_zero_information():
    rng = np.random.default_rng(12)
    n_ep, n = 50, 5
    x_ref = rng.normal(size=(n_ep, n))
    dx_f = rng.normal(size=(n_ep, n))
    P_f = random_spd(rng, (n_ep,), n)
    dx_b = rng.normal(size=(n_ep, n))
    zero = two_filter_fusion(x_ref, dx_f, P_f, dx_b, I_b=np.zeros((n_ep, n, n)), boxplus=ADD)
    diffuse = two_filter_fusion(x_ref, dx_f, P_f, dx_b, P_b=1e12 * np.eye(n), boxplus=ADD)
    ex, ep = sigma_scaled_errors(diffuse[0], diffuse[2], zero[0], zero[2])
    assert ex < 1e-10 and ep < 1e-10, (ex, ep)


def partially_diffuse(rng, n, rot, scale):
    """P_b with three diffuse directions (variance ``scale``) and three tight ones, and the
    exact-limit information (zero in the diffuse directions, singular)."""
    lam = np.array([scale, scale, 0.5, 1.0, 2.0, scale])
    P_b = rot @ np.diag(lam) @ rot.T
    I_b = rot @ np.diag(np.where(lam > 1e5, 0.0, 1.0 / lam)) @ rot.T
    return P_b, I_b


def test_fusion_partially_diffuse_backward_axis_aligned():
    """P_b = 1e12 in some state directions, tight and correlated in the others (what a
    diffuse start looks like): exactly the singular-information result."""
    rng = np.random.default_rng(13)
    n = 6
    P_f = random_spd(rng, (), n)
    # diffuse along states 1, 4, 5; a rotated (correlated) tight block on states 0, 2, 3
    rot = np.zeros((n, n))
    rot[1, 0] = rot[4, 1] = rot[5, 5] = 1.0
    rot[np.ix_([0, 2, 3], [2, 3, 4])] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    assert np.allclose(rot @ rot.T, np.eye(n))
    P_b, I_b = partially_diffuse(rng, n, rot, 1e12)
    dx_f, dx_b = rng.normal(size=n), rng.normal(size=n)
    a = two_filter_fusion(np.zeros(n), dx_f, P_f, dx_b, P_b=P_b, boxplus=ADD)
    b = two_filter_fusion(np.zeros(n), dx_f, P_f, dx_b, I_b=I_b, boxplus=ADD)
    ex, ep = sigma_scaled_errors(a[0], a[2], b[0], b[2])
    assert ex < 1e-9 and ep < 1e-9, (ex, ep)
    assert np.linalg.eigvalsh(P_f - b[2]).max() > 0.1  # the backward filter did contribute


@pytest.mark.parametrize("scale", [1e8, 1e12])
def test_fusion_partially_diffuse_backward_rotated(scale):
    """Diffuse directions mixed into every state: a covariance matrix can only carry the
    tight directions to about eps * scale absolute, so the agreement with the exact
    singular information degrades as scale * eps / sigma_tight^2, and no further."""
    rng = np.random.default_rng(13)
    n = 6
    P_f = random_spd(rng, (), n)
    rot, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P_b, I_b = partially_diffuse(rng, n, rot, scale)
    dx_f, dx_b = rng.normal(size=n), rng.normal(size=n)
    a = two_filter_fusion(np.zeros(n), dx_f, P_f, dx_b, P_b=P_b, boxplus=ADD)
    b = two_filter_fusion(np.zeros(n), dx_f, P_f, dx_b, I_b=I_b, boxplus=ADD)
    ex, ep = sigma_scaled_errors(a[0], a[2], b[0], b[2])
    bound = 10 * np.finfo(float).eps * scale / 0.5 + 10.0 / scale
    assert ex < bound and ep < bound, (ex, ep, bound)


def test_fusion_information_and_covariance_inputs_agree():
    rng = np.random.default_rng(14)
    n_ep, n = 20, 4
    P_f, P_b = random_spd(rng, (n_ep,), n), random_spd(rng, (n_ep,), n, 3.0)
    dx_f, dx_b = rng.normal(size=(n_ep, n)), rng.normal(size=(n_ep, n))
    I_b = np.linalg.inv(P_b)
    a = two_filter_fusion(np.zeros((n_ep, n)), dx_f, P_f, dx_b, P_b=P_b, boxplus=ADD)
    b = two_filter_fusion(np.zeros((n_ep, n)), dx_f, P_f, dx_b, I_b=I_b, boxplus=ADD)
    c = two_filter_fusion(np.zeros((n_ep, n)), dx_f, P_f, None, I_b=I_b,
                          y_b=(I_b @ dx_b[..., None])[..., 0], boxplus=ADD)
    for other in (b, c):
        np.testing.assert_allclose(other[1], a[1], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(other[2], a[2], rtol=1e-10, atol=1e-12)
    # textbook product of Gaussians at one epoch
    I_s = np.linalg.inv(P_f[0]) + I_b[0]
    expect = np.linalg.solve(I_s, np.linalg.solve(P_f[0], dx_f[0]) + I_b[0] @ dx_b[0])
    np.testing.assert_allclose(a[1][0], expect, rtol=1e-10)
    # a single epoch without a leading dimension works the same
    one = two_filter_fusion(np.zeros(n), dx_f[3], P_f[3], dx_b[3], P_b=P_b[3], boxplus=ADD)
    np.testing.assert_allclose(one[1], a[1][3], rtol=1e-12)


def test_fusion_input_errors():
    n = 3
    eye = np.eye(n)
    with pytest.raises(ValueError, match="exactly one"):
        two_filter_fusion(np.zeros(n), np.zeros(n), eye, np.zeros(n), boxplus=ADD)
    with pytest.raises(ValueError, match="exactly one"):
        two_filter_fusion(np.zeros(n), np.zeros(n), eye, np.zeros(n), I_b=eye, P_b=eye,
                          boxplus=ADD)
    bad = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="P_b is not positive definite"):
        two_filter_fusion(np.zeros(n), np.zeros(n), eye, np.zeros(n), P_b=bad, boxplus=ADD)
    with pytest.raises(ValueError, match="P_f is not positive definite at epoch"):
        two_filter_fusion(np.zeros((2, n)), np.zeros((2, n)), np.stack([eye, np.nan * eye]),
                          np.zeros((2, n)), I_b=np.zeros((2, n, n)), boxplus=ADD)


# ---------------------------------------------------------------------------------------------
# The closed-loop subtlety of RTS


def naive_rtss_x(fwd: FilterRecords) -> np.ndarray:
    """RTS with the residual against the POSTERIOR at k+1: the classic closed-loop mistake."""
    x = fwd.x_post.copy()
    gains = smoothers.rtss_gains(fwd)
    for k in range(len(fwd) - 2, -1, -1):
        x[k] = fwd.x_post[k] + gains[k] @ (x[k + 1] - fwd.x_post[k + 1])
    return x


def test_naive_rtss_against_posterior_is_wrong(problem):
    fwd, batch = problem["fwd"], problem["batch"]
    assert np.abs(fwd.x_post - fwd.x_prior).max() > 0.1  # corrections are applied (feedback)
    right = rtss(fwd, ADD, SUB)
    naive = naive_rtss_x(fwd)
    ex_right, _ = sigma_scaled_errors(right.x, right.P, batch.x, batch.P)
    ex_naive, _ = sigma_scaled_errors(naive, right.P, batch.x, batch.P)
    assert ex_right < TOL
    assert ex_naive > 0.05, ex_naive


def test_records_with_residual_error_estimates_give_same_smoothers(problem):
    """Nominal states need not be the estimates: with arbitrary nominal trajectories and
    dx_prior/dx_post carrying the rest (feedforward style), both smoothers are unchanged."""
    fwd, bwd = problem["fwd"], problem["bwd"]
    rng = np.random.default_rng(5)
    shape = fwd.x_post.shape
    nom_prior, nom_post = rng.normal(size=shape), rng.normal(size=shape)
    ff = dataclasses.replace(
        fwd, x_prior=nom_prior, dx_prior=fwd.x_prior - nom_prior,
        x_post=nom_post, dx_post=fwd.x_post - nom_post)
    nom_b = rng.normal(size=shape)
    bwd_ff = dataclasses.replace(
        bwd, records=dataclasses.replace(bwd.records, x_prior=nom_b),
        y_prior=bwd.y_prior - (bwd.I_prior @ nom_b[..., None])[..., 0])
    assert_same(rtss(ff, ADD, SUB), problem["batch"])
    assert_same(tfs(ff, bwd_ff, ADD, SUB), problem["batch"])
    cov_b = linear.covariance_backward(problem["model"], problem["z"], problem["mask"],
                                       10.0 * np.eye(5))
    cov_ff = dataclasses.replace(cov_b, x_prior=nom_b, dx_prior=cov_b.x_prior - nom_b)
    a, b = tfs(ff, cov_ff, ADD, SUB), tfs(fwd, cov_b, ADD, SUB)
    assert_same(a, b, tol=1e-10)


# ---------------------------------------------------------------------------------------------
# filterpy as an independent oracle


def test_forward_filter_and_rtss_against_filterpy(problem):
    p = problem
    model, z, mask, fwd = p["model"], p["z"], p["mask"], p["fwd"]
    kf = KalmanFilter(dim_x=model.n, dim_z=model.m)
    kf.x = p["x0"].copy()
    kf.P = p["P0"].copy()
    xs, Ps = [], []
    for k in range(len(model)):
        if k > 0:
            kf.predict(F=model.F[k - 1], Q=model.Q[k - 1])
        np.testing.assert_allclose(kf.x, fwd.x_prior[k], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(kf.P, fwd.P_prior[k], rtol=1e-10, atol=1e-12)
        if mask[k]:
            kf.update(z[k], R=model.R[k], H=model.H[k])
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    np.testing.assert_allclose(xs, fwd.x_post, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(Ps, fwd.P_post, rtol=1e-10, atol=1e-12)

    ours = rtss(fwd, ADD, SUB)
    # filterpy's method indexes Fs[k+1] as k -> k+1: our records' Phi convention.
    x_m, P_m, _, _ = kf.rts_smoother(xs, Ps, Fs=fwd.Phi, Qs=fwd.Qd)
    # its module function indexes Fs[k] as k -> k+1: shift by one.
    shift = np.concatenate([fwd.Phi[1:], np.eye(model.n)[None]])
    shift_q = np.concatenate([fwd.Qd[1:], np.zeros((1, model.n, model.n))])
    x_f, P_f, _, _ = rts_smoother(xs, Ps, shift, shift_q)
    for x_o, P_o in ((x_m, P_m), (x_f, P_f)):
        ex, ep = sigma_scaled_errors(ours.x, ours.P, x_o, P_o)
        assert ex < 1e-8 and ep < 1e-8, (ex, ep)
    # and the unshifted module call is measurably wrong: the indexing matters
    x_bad, _, _, _ = rts_smoother(xs, Ps, fwd.Phi, fwd.Qd)
    assert sigma_scaled_errors(x_bad, ours.P, ours.x, ours.P)[0] > 1e-3


# ---------------------------------------------------------------------------------------------
# The same code on the INS manifold (16-element nominal, 15-element error)


def ins_like_model(rng, n_epochs=60, dt=0.2):
    """A 15-state error model with INS structure, time-varying specific force and heading."""
    dts = dt * rng.uniform(0.9, 1.1, n_epochs - 1)
    t = np.concatenate([[0.0], np.cumsum(dts)])
    yaw = 0.2 * t[:-1]
    dcm = euler_to_dcm(0.05 * np.sin(t[:-1]), 0.03 * np.cos(t[:-1]), yaw)
    f_n = np.stack([0.8 * np.sin(0.7 * t[:-1]), 0.8 * np.cos(0.5 * t[:-1]),
                    np.full(n_epochs - 1, -9.8)], -1)
    a = np.zeros((n_epochs - 1, 15, 15))
    a[:, state.DP, state.DV] = np.eye(3)
    a[:, state.DV, state.PSI] = skew(f_n)  # d(dv)/dt = f x psi ... structure, not exact INS
    a[:, state.DV, state.DBA] = -dcm
    a[:, state.PSI, state.DBG] = -dcm
    a[:, state.DBA, state.DBA] = -np.eye(3) / 300.0
    a[:, state.DBG, state.DBG] = -np.eye(3) / 300.0
    qc = np.zeros((n_epochs - 1, 15, 15))
    qc[:, state.DV, state.DV] = 0.02**2 * np.eye(3)
    qc[:, state.PSI, state.PSI] = 2e-4**2 * np.eye(3)
    qc[:, state.DBA, state.DBA] = 2 * 0.01**2 / 300 * np.eye(3)
    qc[:, state.DBG, state.DBG] = 2 * 1e-4**2 / 300 * np.eye(3)
    f, q = linear.discretize(a, qc, dts)
    h = np.zeros((n_epochs, 3, 15))
    h[:, :, state.DP] = np.eye(3)
    r = np.broadcast_to(0.3**2 * np.eye(3), (n_epochs, 3, 3)).copy()
    mask = np.ones(n_epochs, bool)
    mask[20:32] = False
    p0 = np.diag([1.0] * 3 + [0.1**2] * 3 + [2e-3**2] * 3 + [0.02**2] * 3 + [2e-4**2] * 3)
    return linear.LinearModel(t, f, q, h, r), mask, p0


def ins_base_trajectory(n_epochs):
    k = np.arange(n_epochs)
    quat = dcm_to_quat(euler_to_dcm(0.1 * np.sin(0.1 * k), 0.05 + 0.0 * k, 0.3 * k - 2.0))
    out = np.zeros((n_epochs, state.NX))
    out[:, state.LAT] = 0.7 + 1e-6 * k
    out[:, state.LON] = np.angle(np.exp(1j * (np.pi - 2e-5 + 1e-6 * k)))  # crosses +-pi
    out[:, state.H] = 100.0 + 0.5 * k
    out[:, state.VEL] = [3.0, 1.0, -0.2]
    out[:, state.QUAT] = quat
    out[:, state.BA] = [0.01, -0.02, 0.03]
    out[:, state.BG] = [1e-4, 2e-4, -1e-4]
    return out


def test_smoothers_on_ins_manifold_match_linear_solution():
    """Linear-model estimates embedded on the INS manifold (x = boxplus(base, e)); TFS and
    RTSS through state.boxplus/boxminus give boxplus(base, e_smoothed) to second order."""
    rng = np.random.default_rng(21)
    model, mask, p0 = ins_like_model(rng)
    e0 = np.zeros(15)
    _, z = linear.simulate(model, rng, e0, p0)
    fwd = linear.kalman_forward(model, z, mask, e0, p0)
    bwd = linear.information_backward(model, z, mask)
    ref = rtss(fwd, ADD, SUB)
    base = ins_base_trajectory(len(model))

    fwd_m = dataclasses.replace(fwd, x_prior=state.boxplus(base, fwd.x_prior),
                                x_post=state.boxplus(base, fwd.x_post))
    # the information filter's nominal is e = 0, i.e. the base trajectory on the manifold
    bwd_m = dataclasses.replace(bwd, records=dataclasses.replace(
        bwd.records, x_prior=base.copy(), x_post=base.copy(),
        dx_prior=np.zeros_like(bwd.records.dx_prior), dx_post=np.zeros((len(base), 15))))
    assert isinstance(bwd_m, InformationRecords)
    for traj in (tfs(fwd_m, bwd_m), rtss(fwd_m)):
        assert traj.x.shape == (len(model), 16) and traj.P.shape == (len(model), 15, 15)
        e = state.boxminus(traj.x, base)
        ex, ep = sigma_scaled_errors(e, traj.P, ref.x, ref.P)
        # second-order manifold terms: attitude errors ~1e-3 rad, positions ~1 m at 6e6 m
        assert ex < 5e-3 and ep < 1e-9, (traj.method, ex, ep)
    # TFS and RTSS agree with each other on the manifold as well
    a, b = tfs(fwd_m, bwd_m), rtss(fwd_m)
    ex, _ = sigma_scaled_errors(state.boxminus(a.x, b.x), a.P, np.zeros((len(base), 15)), b.P)
    assert ex < 5e-3
    np.testing.assert_array_equal(b.x[-1], state.boxplus(fwd_m.x_post[-1], np.zeros(15)))


def test_batched_triangular_solves_equal_lapack():
    """The vectorized substitution used by the smoothers equals LAPACK's triangular solve."""
    import scipy.linalg as sla

    rng = np.random.default_rng(31)
    P = random_spd(rng, (9,), 15)
    chol = smoothers.spd_cholesky(P)
    b = rng.normal(size=(9, 15, 4))
    for trans in (False, True):
        ours = smoothers._tri_solve(chol, b, trans=trans)
        ref = np.stack([sla.solve_triangular(c, bb, lower=True, trans="T" if trans else "N")
                        for c, bb in zip(chol, b, strict=True)])
        np.testing.assert_allclose(ours, ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(smoothers.spd_inverse(P) @ P, np.broadcast_to(np.eye(15), P.shape),
                               atol=1e-11)
