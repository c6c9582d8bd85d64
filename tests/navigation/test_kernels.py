"""Compiled kernels against their dense references: structured Phi/Qd, composite
transitions, the sparse Joseph update, the in-place strapdown step, and the compiled TFS
and RTSS against the numpy smoothers and against themselves run as plain Python.

Run as a script (``python test_kernels.py records.npz out.npz``) it applies the smoother
kernels to saved records; the twin test runs it with NUMBA_DISABLE_JIT=1.
"""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from motion import synthesize
from twin_scenario import noisy_chain

from blends.config import FilterConfig
from blends.navigation import rotation, smoothers
from blends.navigation.engine import (
    RECORD_FIELDS,
    joseph_update,
    joseph_update_into,
    run_records,
    size_token,
)
from blends.navigation.error_model import (
    compose_into,
    congruence_into,
    discretize,
    discretize_into,
    error_dynamics,
)
from blends.navigation.measurements import gnss_position_residual
from blends.navigation.mechanization import strapdown_into, strapdown_step
from blends.navigation.smoother_kernels import boxminus1, rtss_kernel, tfs_kernel
from blends.navigation.state import boxminus, boxplus, make_state


def _random_spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def _model_F(rng):
    x = make_state(0.6, 0.2, 300.0, rng.normal(size=3) * 5, rng.normal(size=4))
    return error_dynamics(x, rotation.quat_to_dcm(rng.normal(size=4)), rng.normal(size=3) * 5)


@pytest.mark.parametrize("tau", [0.005, 0.02, 0.2, -0.02, -0.2])
def test_structured_discretization_equals_dense(tau):
    rng = np.random.default_rng(1)
    F = _model_F(rng)
    noise = (2.4e-4, 3e-3, 2e-3, 300.0, 1e-4, 150.0)
    phi_d, qd_d = discretize(F.copy(), tau, *noise)
    phi, qd = np.zeros((15, 15)), np.zeros((15, 15))
    discretize_into(F, tau, *noise, phi, qd, np.zeros((3, 9, 15)))
    np.testing.assert_allclose(phi, phi_d, rtol=0, atol=1e-15 * np.abs(phi_d).max())
    np.testing.assert_allclose(qd, qd_d, rtol=0, atol=1e-14 * np.abs(qd_d).max())
    np.testing.assert_array_equal(qd, qd.T)
    # The structural zeros the kernels skip really are zero in the dense result.
    assert np.all(phi_d[9:, :][~np.eye(15, dtype=bool)[9:, :]] == 0.0)


def test_composite_transition_and_congruence_equal_dense_products():
    rng = np.random.default_rng(2)
    noise = (2.4e-4, 3e-3, 2e-3, 300.0, 1e-4, 150.0)
    phis, qds = [], []
    for tau in (0.02, 0.015, 0.025):
        phi, qd = discretize(_model_F(rng), tau, *noise)
        phis.append(phi)
        qds.append(qd)
    acc, q = np.eye(15), np.zeros((15, 15))
    acc_k, q_k = np.eye(15), np.zeros((15, 15))
    for phi, qd in zip(phis, qds, strict=True):
        acc, q = phi @ acc, phi @ q @ phi.T + qd
        out = np.zeros((15, 15))
        compose_into(phi, acc_k, out)
        acc_k = out
        congruence_into(phi, q_k, qd, q_k, np.zeros((15, 15)))
    np.testing.assert_allclose(acc_k, acc, rtol=0, atol=1e-14)
    np.testing.assert_allclose(q_k, 0.5 * (q + q.T), rtol=1e-12, atol=1e-22)
    P = _random_spd(rng, 15)
    P_k = P.copy()
    congruence_into(acc_k, P_k, q_k, P_k, np.zeros((15, 15)))
    np.testing.assert_allclose(P_k, acc @ P @ acc.T + q, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(P_k, P_k.T)


@pytest.mark.parametrize("lever", [(0.0, 0.0, 0.0), (0.12, -0.05, -0.2)])
@pytest.mark.parametrize("gate", [1e9, 1e-3])
def test_sparse_joseph_update_equals_dense(lever, gate):
    rng = np.random.default_rng(3)
    P = _random_spd(rng, 15) * 0.1
    dx = rng.normal(size=15) * 0.1
    x = make_state(0.6, 0.2, 300.0, [1.0, 2.0, 0.0], rng.normal(size=4))
    z, H = gnss_position_residual(x, np.asarray(lever), x[0] + 3e-7, x[1] - 2e-7, x[2] + 1.0)
    var = np.array([0.5, 0.7, 1.3])
    dx_d, P_d, corr_d, nu_d, S_d, ok_d = joseph_update(dx, P, z, H, var, gate)
    dx_k, P_k = dx.copy(), P.copy()
    corr, nu, S = np.empty(15), np.empty(3), np.empty((3, 3))
    ok = joseph_update_into(dx_k, P_k, z, H, var, gate, corr, nu, S, np.zeros((2, 15, 15)))
    assert ok == ok_d
    np.testing.assert_allclose(dx_k, dx_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(P_k, P_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(corr, corr_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(nu, nu_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(S, S_d, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(P_k, P_k.T)


@pytest.mark.parametrize("dt", [0.005, -0.005])
def test_in_place_strapdown_step_equals_allocating_step(dt):
    x = make_state(0.5, 0.6, 10.0, [1.0, 2.0, -0.5], [0.9, 0.1, -0.2, 0.3], [0.1] * 3, [0.01] * 3)
    args = (np.array([0.1, 0.2, 0.3]), np.array([0.12, 0.2, 0.28]), np.array([0.0, 0.0, -9.8]),
            np.array([0.1, 0.0, -9.7]), dt)
    y = strapdown_step(x, *args)
    x_in = x.copy()
    gyro, accel = np.stack(args[:2]), np.stack(args[2:4])
    strapdown_into(x_in, gyro, accel, 1, dt, x_in)  # aliased input and output
    np.testing.assert_array_equal(x_in, y)


def _kernel_priors(t, gyro, accel, x0, epochs, rate, unreached=0):
    """Records at ``epochs`` (samples of t), plus ``unreached`` epochs past the timeline."""
    node_epoch = np.full(t.size, -1)
    node_epoch[np.searchsorted(t, epochs)] = np.arange(epochs.size)
    k = epochs.size + unreached
    noise = np.array([2.4e-4, 3e-3, 2e-3, 300.0, 1e-4, 300.0])
    P0 = np.diag(np.r_[[1.0] * 3, [0.1] * 3, [1e-3] * 3, [1e-3] * 3, [1e-7] * 3])
    return run_records(t, gyro, accel, node_epoch, k, np.zeros(k, dtype=bool), np.zeros(k),
                       np.zeros(k), np.zeros(k), np.ones((k, 3)), x0, np.zeros(15), P0,
                       np.zeros(3), noise, 1e9, 1.0 / rate, np.full(15, np.inf),
                       np.zeros((t.size, 2)), np.inf, np.ones(4))


def test_records_the_loop_does_not_reach_are_nan_and_the_others_complete():
    """The record arrays come uninitialised: the kernel itself must write the epochs its
    timeline does not reach (NaN, no correction, not rejected), and every field of the
    ones it does, fixes or not."""
    rng = np.random.default_rng(4)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-3e-4, 3e-4, 10 * 200)])
    x0, gyro, accel, _ = synthesize(t)
    epochs = t[::40][1:]
    for _ in range(2):  # the second run gets memory the first one dirtied
        rec = _kernel_priors(t, gyro, accel, x0, epochs, 10.0, unreached=5)
        fields = dict(zip(RECORD_FIELDS, rec[:-1], strict=True))
        reached = np.arange(epochs.size + 5) < epochs.size
        assert rec[-1] == -1
        for name in ("x_prior", "dx_prior", "P_prior", "x_post", "dx_post", "P_post", "Phi",
                     "Qd"):
            arr = fields[name].reshape(reached.size, -1)
            assert np.isfinite(arr[reached]).all(), name
            assert np.isnan(arr[~reached]).all(), name
        # no fixes at all: every epoch has NaN innovations, no correction, nothing rejected
        assert np.isnan(fields["innovation"]).all() and np.isnan(fields["S"]).all()
        assert not fields["correction"].any() and not fields["rejected"].any()


def test_default_and_record_rate_covariance_agree_with_per_sample():
    """The lower-rate test of test_error_model, at the default rate and at one covariance
    interval per record (5 Hz), with records at the 5 Hz GNSS rate."""

    rng = np.random.default_rng(2)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-3e-4, 3e-4, 30 * 200)])
    x0, gyro, accel, _ = synthesize(t)
    epochs = t[::40][1:]
    per_sample = _kernel_priors(t, gyro, accel, x0, epochs, 1000.0)
    sig_hi = np.sqrt(np.einsum("kii->ki", per_sample[2]))
    for rate in (FilterConfig().covariance_rate_hz, 5.0):
        low = _kernel_priors(t, gyro, accel, x0, epochs, rate)
        np.testing.assert_allclose(np.sqrt(np.einsum("kii->ki", low[2])), sig_hi, rtol=0.01)


# --- smoothers ------------------------------------------------------------------------------

TFS_ARGS = ("f_x_post", "f_dx_post", "f_P_post", "b_x_prior", "b_dx_prior", "b_P_prior",
            "b_prior_info")
RTSS_ARGS = ("f_x_post", "f_dx_post", "f_x_prior", "f_dx_prior", "f_P_post", "f_P_prior",
             "f_Phi")


@pytest.fixture(scope="module", params=["off", "gauss_markov"])
def chain(request):
    """Forward and backward records of a 40 s flight with an outage (closed loop), on the
    15 states and on 18 with the GNSS error states."""
    fwd, bwd = noisy_chain(40.0, 21, ((15.0, 25.0),), request.param)
    return fwd.records, bwd


def _record_arrays(fwd, bwd):
    return {f"f_{k}": getattr(fwd, k) for k in ("x_prior", "dx_prior", "P_prior", "x_post",
                                                 "dx_post", "P_post", "Phi")} | {
        f"b_{k}": getattr(bwd, k) for k in ("x_prior", "dx_prior", "P_prior")} | {
        "b_prior_info": smoothers._prior_information(bwd, fwd.P_post.shape[-1])}


def _run_kernels(arrays):
    x_t, P_t = (np.empty_like(arrays[k]) for k in ("f_x_post", "f_P_post"))
    x_r, P_r = (np.empty_like(arrays[k]) for k in ("f_x_post", "f_P_post"))
    status_t, _ = tfs_kernel(*(arrays[k] for k in TFS_ARGS), x_t, P_t,
                             size_token(arrays["f_P_post"].shape[-1]))
    status_r, _ = rtss_kernel(*(arrays[k] for k in RTSS_ARGS),
                              size_token(arrays["f_P_post"].shape[-1]), x_r, P_r)
    assert status_t == 0 and status_r == 0
    return {"tfs_x": x_t, "tfs_P": P_t, "rtss_x": x_r, "rtss_P": P_r}


def _assert_same_trajectory(x, P, x_ref, P_ref):
    # In units of the smoothed sigma: the fusion of a nearly diffuse backward filter is
    # ill-conditioned, and the numpy TFS itself moves by ~3e-7 sigma when P_b is perturbed
    # by one ulp; 1e-5 sigma is rounding, any real difference is far larger.
    sigma = np.sqrt(np.einsum("kii->ki", P_ref))
    assert np.abs(boxminus(x, x_ref) / sigma).max() < 1e-5
    np.testing.assert_allclose(P, P_ref, rtol=1e-9, atol=1e-9 * np.abs(P_ref).max())


def test_compiled_tfs_equals_numpy_tfs(chain):
    fwd, bwd = chain
    compiled = smoothers.tfs(fwd, bwd)
    plain = smoothers._tfs_numpy(fwd, bwd, smoothers.state.boxplus, smoothers.state.boxminus)
    assert compiled.meta == plain.meta
    _assert_same_trajectory(compiled.x, compiled.P, plain.x, plain.P)
    np.testing.assert_array_equal(compiled.P, np.swapaxes(compiled.P, 1, 2))


def test_compiled_rtss_equals_numpy_rtss(chain):
    fwd, _ = chain
    compiled = smoothers.rtss(fwd)
    plain = smoothers._rtss_numpy(fwd)
    _assert_same_trajectory(compiled.x, compiled.P, plain.x, plain.P)
    np.testing.assert_array_equal(compiled.x[-1], plain.x[-1])


def test_smoother_kernels_equal_their_plain_python_twin(chain, tmp_path):
    arrays = _record_arrays(*chain)
    if arrays["f_P_post"].shape[-1] > 15:  # the 18-state twin on the first half (time)
        arrays = {k: v if k == "b_prior_info" else v[:100] for k, v in arrays.items()}
    np.savez(tmp_path / "records.npz", **arrays)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    here = Path(__file__).parent
    subprocess.run([sys.executable, str(here / "test_kernels.py"), str(tmp_path / "records.npz"),
                    str(tmp_path / "twin.npz")], check=True, env=env, cwd=here, timeout=600)
    plain = np.load(tmp_path / "twin.npz")
    for key, value in _run_kernels(arrays).items():
        np.testing.assert_allclose(value, plain[key], rtol=1e-9, atol=1e-9, err_msg=key)


def test_smoothers_report_non_positive_definite_epochs_as_before(chain):
    fwd, bwd = chain
    bad = dataclasses.replace(fwd, P_prior=fwd.P_prior.copy(), P_post=fwd.P_post.copy())
    bad.P_prior[7, 4, 4] = -1.0
    with pytest.raises(ValueError, match=r"forward prior covariance is not positive definite "
                                         r"at epoch\(s\) \[6\]"):
        smoothers.rtss(bad)
    bad.P_post[3, 2, 2] = np.nan
    with pytest.raises(ValueError, match=r"forward covariance P_f is not positive definite "
                                         r"at epoch\(s\) \[3\]"):
        smoothers.tfs(bad, bwd)


def test_boxminus1_equals_vectorized_boxminus():
    rng = np.random.default_rng(9)
    for _ in range(200):
        x1 = make_state(rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 900),
                        rng.normal(size=3), rng.normal(size=4), rng.normal(size=3) * 0.1,
                        rng.normal(size=3) * 1e-3)
        x2 = x1 + rng.normal(size=16) * np.r_[1e-5, 1e-5, 10.0, [1.0] * 13]
        x2[1] = x1[1] + rng.choice([0.0, 2 * np.pi, -2 * np.pi]) + rng.normal() * 1e-5
        x2[6:10] = rng.normal(size=4) if rng.uniform() < 0.3 else x2[6:10]
        x2[6:10] /= np.linalg.norm(x2[6:10])
        np.testing.assert_allclose(boxminus1(x1, x2), boxminus(x1, x2), rtol=1e-12,
                                   atol=1e-9)


if __name__ == "__main__":
    records = dict(np.load(sys.argv[1]))
    np.savez(sys.argv[2], **_run_kernels(records))


def test_tfs_floors_a_backward_covariance_that_is_not_positive_definite(chain):
    fwd, bwd = chain
    good = smoothers.tfs(fwd, bwd)
    bad = dataclasses.replace(bwd, P_prior=bwd.P_prior.copy())
    bad.P_prior[9, 4, 4] = -abs(bad.P_prior[9, 4, 4])  # indefinite at one epoch
    bad.P_prior[12] = np.nan  # unusable at another
    out = smoothers.tfs(fwd, bad)
    assert len(out.meta["warnings"]) == 2
    assert "floored" in out.meta["warnings"][0] and "forward estimate" in out.meta["warnings"][1]
    assert np.isfinite(out.x).all() and np.isfinite(out.P).all()
    np.testing.assert_array_equal(out.x[12], boxplus(fwd.x_post[12], fwd.dx_post[12]))
    others = np.setdiff1d(np.arange(len(fwd)), [9, 12])
    np.testing.assert_allclose(out.x[others], good.x[others], rtol=0, atol=1e-12)
    assert bad.P_prior[9, 4, 4] < 0.0  # the repair works on a copy, not the records
