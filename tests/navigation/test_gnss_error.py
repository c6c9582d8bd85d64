"""The GNSS position error states (filter.gnss_error_state: gauss_markov).

Fix model Jacobian by finite differences, the Gauss-Markov block of Phi/Qd against the
exact (Van Loan) discretization, the structured kernels on 18 states against dense
products, the TFS with the shared steady-state prior equal to the RTSS on a linear model
(and not equal without removing that prior), and a seeded Monte Carlo on INS flights whose
fix error is a Gauss-Markov process: smoothed position NEES within its chi-square band
with the states on, far above it with them off.
"""

import dataclasses

import numpy as np
import pytest
from motion import fix_jacobian_fd, truth_states

from blends.chisquare import chi2_ppf
from blends.config import FilterConfig
from blends.data.sensors import gauss_markov
from blends.data.simulator import consistent_flight
from blends.navigation import earth, gnss_error, linear, rotation, state
from blends.navigation.error_model import (
    compose_into,
    congruence_into,
    discretize,
    discretize_into,
    error_dynamics,
    gnss_error_block_into,
)
from blends.navigation.filters import backward_filter, forward_filter
from blends.navigation.measurements import GnssPosition
from blends.navigation.records import FilterRecords
from blends.navigation.sensors import PositionFixes
from blends.navigation.smoothers import rtss, tfs
from blends.navigation.state import boxminus, boxplus, make_state

GM = np.array([0.95, 0.95, 1.6, 15.0])  # sigma_n, sigma_e, sigma_d [m], tau [s]


def test_fix_jacobian_wrt_gnss_error_states_by_finite_differences():
    rng = np.random.default_rng(8)
    model = GnssPosition((0.3, -0.2, -0.5))
    x = np.r_[make_state(0.53, 0.61, 540.0, [2.0, 1.0, 0.0], rng.normal(size=4)),
              [1.5, -0.7, 2.2]]
    meas = np.array([x[0] + 1e-6, x[1] - 2e-6, x[2] + 3.0])
    z0, H = model.residual(x, meas)
    assert H.shape == (3, 18)
    np.testing.assert_allclose(H, fix_jacobian_fd(model, x, meas, 18), atol=1e-5)
    np.testing.assert_array_equal(H[:, 15:18], np.eye(3))
    # The nominal b is taken off the fix: the 15-state residual less b.
    z15, H15 = model.residual(x[:16], meas)
    np.testing.assert_allclose(z0, z15 - x[16:19], atol=1e-9)
    np.testing.assert_array_equal(H[:, :15], H15)


@pytest.mark.parametrize("tau", [0.02, 3.0, -0.02, -3.0])
def test_gauss_markov_block_is_the_exact_discretization_both_ways(tau):
    """Phi = exp(-|dt|/T), Qd = s^2 (1 - exp(-2|dt|/T)): Van Loan of b' = -b/T + w with
    density 2 s^2 / T, the same model forward and backward (stationary process)."""
    phi, qd = np.zeros((18, 18)), np.zeros((18, 18))
    gnss_error_block_into(tau, GM, phi, qd)
    a = np.diag(np.full(3, -1.0 / GM[3]))[None]
    qc = np.diag(2.0 * GM[:3] ** 2 / GM[3])[None]
    f, q = linear.discretize(a, qc, np.array([abs(tau)]))
    np.testing.assert_allclose(phi[15:, 15:], f[0], rtol=1e-12)
    np.testing.assert_allclose(qd[15:, 15:], q[0], rtol=1e-9)
    assert not phi[:15].any() and not qd[:15].any()


def test_structured_kernels_on_18_states_equal_dense_products():
    rng = np.random.default_rng(3)
    noise = (2.4e-4, 3e-3, 2e-3, 300.0, 1e-4, 150.0)
    acc, q = np.eye(18), np.zeros((18, 18))
    acc_k, q_k = np.eye(18), np.zeros((18, 18))
    for tau in (0.02, 0.015, 0.025):
        x = make_state(0.6, 0.2, 300.0, rng.normal(size=3) * 5, rng.normal(size=4))
        F15 = error_dynamics(x, rotation.quat_to_dcm(rng.normal(size=4)), rng.normal(size=3))
        phi15, qd15 = discretize(F15.copy(), tau, *noise)
        phi, qd = np.zeros((18, 18)), np.zeros((18, 18))
        F = np.zeros((18, 18))
        F[:15, :15] = F15
        discretize_into(F, tau, *noise, phi, qd, np.zeros((3, 9, 18)))
        gnss_error_block_into(tau, GM, phi, qd)
        np.testing.assert_allclose(phi[:15, :15], phi15, rtol=0, atol=1e-15)
        np.testing.assert_allclose(qd[:15, :15], qd15, rtol=0, atol=1e-14 * np.abs(qd15).max())
        assert not phi[:15, 15:].any() and not qd[:15, 15:].any()
        acc, q = phi @ acc, phi @ q @ phi.T + qd
        out = np.zeros((18, 18))
        compose_into(phi, acc_k, out)
        acc_k = out
        congruence_into(phi, q_k, qd, q_k, np.zeros((18, 18)))
    np.testing.assert_allclose(acc_k, acc, rtol=0, atol=1e-14)
    np.testing.assert_allclose(q_k, 0.5 * (q + q.T), rtol=1e-12, atol=1e-22)
    a = rng.normal(size=(18, 18))
    P = a @ a.T + 18 * np.eye(18)  # dense, with navigation-to-b correlations
    out = np.zeros((18, 18))
    congruence_into(acc_k, P, q_k, out, np.zeros((18, 18)))
    np.testing.assert_allclose(out, acc_k @ P @ acc_k.T + q_k, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# TFS == RTSS on a linear model with a Gauss-Markov fix bias


def _gm_linear_problem(seed, n_epochs=120, dt=0.5):
    """Per axis-free 1-D model: position, velocity (random walk) and a GM fix bias b;
    z = p + b + v. Returns the model, measurements, mask and the filters' priors."""
    rng = np.random.default_rng(seed)
    sig_b, tau_b, q_v = 1.3, 25.0, 0.05**2
    t = np.arange(n_epochs) * dt
    a = np.zeros((n_epochs - 1, 3, 3))
    a[:, 0, 1] = 1.0
    a[:, 2, 2] = -1.0 / tau_b
    qc = np.zeros((n_epochs - 1, 3, 3))
    qc[:, 1, 1] = q_v
    qc[:, 2, 2] = 2.0 * sig_b**2 / tau_b
    f, q = linear.discretize(a, qc, np.full(n_epochs - 1, dt))
    h = np.tile([[1.0, 0.0, 1.0]], (n_epochs, 1, 1))
    r = np.full((n_epochs, 1, 1), 0.3**2)
    model = linear.LinearModel(t, f, q, h, r)
    mask = np.ones(n_epochs, bool)
    mask[50:75] = False
    # The forward prior as the filters build it: position from a fix, so its error is -b.
    P0 = np.array([[4.0 + sig_b**2, 0.0, -sig_b**2], [0.0, 1.0, 0.0], [-sig_b**2, 0.0, sig_b**2]])
    x0 = np.zeros(3)
    _, z = linear.simulate(model, rng, x0, P0)
    return model, z, mask, x0, P0, sig_b


def _backward_with_stationary_bias_prior(model, z, mask, sig_b, diffuse=1e8):
    """Backward covariance filter: navigation states inverted in time from a diffuse start,
    the bias with the reversed stationary model (Phi = exp(-dt/T), Q = s^2 (1 - Phi^2))
    from its steady state, as the INS backward filter runs it."""
    n_ep = len(model)
    phi_b = np.linalg.inv(model.F)
    phi_b[:, 2, :] = 0.0
    phi_b[:, :, 2] = 0.0
    phi_b[:, 2, 2] = model.F[:, 2, 2]
    q_b = phi_b @ model.Q @ np.swapaxes(phi_b, -1, -2)
    q_b[:, 2, :] = 0.0
    q_b[:, :, 2] = 0.0
    q_b[:, 2, 2] = sig_b**2 * (1.0 - model.F[:, 2, 2] ** 2)
    rec = linear._empty_records(n_ep, 3, 1, -1)
    rec["t"] = model.t.copy()
    rec["Phi"][:-1], rec["Qd"][:-1] = phi_b, q_b
    rec["has_fix"] = mask.copy()
    x, P = np.zeros(3), np.diag([diffuse, diffuse, sig_b**2])
    zz = np.where(mask[:, None], z, 0.0)
    for k in range(n_ep - 1, -1, -1):
        if k < n_ep - 1:
            x = phi_b[k] @ x
            P = phi_b[k] @ P @ phi_b[k].T + q_b[k]
        x, P = linear._record_and_update(rec, k, x, P, zz, mask, model)
    return FilterRecords(**rec, prior_information=(0.0, 0.0, 1.0 / sig_b**2))


@pytest.mark.parametrize("seed", [0, 1])
def test_tfs_with_shared_bias_prior_equals_rtss_on_linear_model(seed):
    model, z, mask, x0, P0, sig_b = _gm_linear_problem(seed)
    fwd = linear.kalman_forward(model, z, mask, x0, P0)
    bwd = _backward_with_stationary_bias_prior(model, z, mask, sig_b)
    ref = rtss(fwd, np.add, np.subtract)
    out = tfs(fwd, bwd, np.add, np.subtract)
    sig = np.sqrt(np.einsum("kii->ki", ref.P))
    assert np.abs((out.x - ref.x) / sig).max() < 1e-5
    np.testing.assert_allclose(out.P, ref.P, rtol=1e-5, atol=1e-9)
    # Counting the steady-state prior twice is measurably wrong: the test can fail.
    twice = tfs(fwd, dataclasses.replace(bwd, prior_information=None), np.add, np.subtract)
    assert np.abs(twice.P[:, 2, 2] / ref.P[:, 2, 2] - 1.0).max() > 0.05


def test_tfs_kernel_removes_the_shared_prior_on_the_ins_tail():
    """The compiled TFS on 19/18-state records equals the numpy fusion with the prior."""
    rng = np.random.default_rng(4)
    n_ep = 6
    base = np.tile(np.r_[make_state(0.6, 0.2, 300.0, [1.0, 2.0, 0.0], [1, 0, 0, 0]),
                         [0.4, -0.3, 0.9]], (n_ep, 1))
    def spd():
        a = rng.normal(size=(n_ep, 18, 18))
        return a @ np.swapaxes(a, 1, 2) + 18 * np.eye(18)
    dx_b = rng.normal(size=(n_ep, 18)) * 0.1
    empty = np.zeros((n_ep, 18))
    fwd = FilterRecords(t=np.arange(n_ep) * 1.0, x_prior=base, dx_prior=empty, P_prior=spd(),
                        x_post=base, dx_post=empty, P_post=spd(), Phi=spd(), Qd=spd(),
                        correction=empty, innovation=np.zeros((n_ep, 3)),
                        S=np.zeros((n_ep, 3, 3)), has_fix=np.ones(n_ep, bool),
                        rejected=np.zeros(n_ep, bool))
    info = (0.0,) * 15 + (0.002, 0.003, 0.001)  # below both filters' own information
    bwd = dataclasses.replace(fwd, x_prior=boxplus(base, dx_b), P_prior=spd(),
                              direction=-1, prior_information=info)
    compiled = tfs(fwd, bwd)
    from blends.navigation.smoothers import _tfs_numpy

    plain = _tfs_numpy(fwd, bwd, state.boxplus, state.boxminus)
    np.testing.assert_allclose(boxminus(compiled.x, plain.x), 0.0, atol=1e-10)
    np.testing.assert_allclose(compiled.P, plain.P, rtol=1e-10, atol=1e-12)
    without = tfs(fwd, dataclasses.replace(bwd, prior_information=None))
    assert np.abs(without.P[:, 15:, 15:] - compiled.P[:, 15:, 15:]).max() > 1e-3


# ---------------------------------------------------------------------------------------------
# Monte Carlo on INS flights with a Gauss-Markov fix error


def _flight(seed, config, seconds=70.0):
    """A consistent flight (noise as the filter models it) whose fixes carry a Gauss-Markov
    error of GM's sigma and tau plus white noise of the configured sigma."""
    flight = consistent_flight(seconds, config, seed, motion="mixed", imu_rate_hz=100.0,
                               initial_yaw_deg=30.0)
    rng = np.random.default_rng(seed)
    g = flight.gnss
    truth = np.column_stack([np.interp(g.t, flight.truth.t, flight.truth.p_ned[:, j])
                             for j in range(3)])
    err = flight.meta["gnss_error_ned"] + gauss_markov(g.t, GM[:3], GM[3], rng)
    lat, lon, h = earth.ned_to_geodetic(truth + err, flight.ref)
    return dataclasses.replace(flight, gnss=PositionFixes(g.t, lat, lon, h, g.var_ned))


def test_smoothed_position_nees_consistent_with_gnss_error_states_only():
    """10 flights; per flight the NEES at 5 epochs 10 s apart. On: their mean within the
    chi-square band of 3 x 50 dof (the epochs of a flight are somewhat correlated, hence a
    99.9 % band); off, on the first 3 flights, with the fix error as white noise of the
    same total sigma (the best the 15 states can say): far above it."""
    on = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=0.3,
                      gnss_sigma_vertical_m=0.4, gnss_latency_s=0.0, imu_noise="configured",
                      initial_heading_deg=30.0,
                      gnss_error_state="gauss_markov", gnss_error_sigma_horizontal_m=GM[0],
                      gnss_error_sigma_vertical_m=GM[2], gnss_error_tau_s=GM[3])
    off = dataclasses.replace(on, gnss_error_state="off",
                              gnss_sigma_horizontal_m=float(np.hypot(0.3, GM[0])),
                              gnss_sigma_vertical_m=float(np.hypot(0.4, GM[2])))
    nees = {}
    for seed in range(10):
        flight = _flight(300 + seed, on)
        t = flight.t0 + np.arange(25.0, 66.0, 10.0)
        for name, config in (("off", off), ("on", on)) if seed < 3 else (("on", on),):
            fwd = forward_filter(flight.imu, flight.gnss, config)
            bwd = backward_filter(flight.imu, fwd, config)
            idx = np.searchsorted(fwd.records.t, t)
            truth = truth_states(flight, fwd.records.t[idx], with_biases=False)
            for traj in (tfs(fwd.records, bwd), rtss(fwd.records)):
                traj = gnss_error.navigation_part(traj)
                e = boxminus(truth, traj.x[idx])[:, :3]
                P = traj.P[idx][:, :3, :3]
                nees.setdefault((name, traj.method), []).extend(
                    np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0]))
    for method in ("tfs", "rtss"):
        on_v, off_v = np.array(nees[("on", method)]), np.array(nees[("off", method)])
        lo = chi2_ppf(0.0005, 3 * on_v.size) / on_v.size
        hi = chi2_ppf(0.9995, 3 * on_v.size) / on_v.size
        assert lo < on_v.mean() < hi, (method, on_v.mean(), lo, hi)
        assert off_v.mean() > 5 * hi, (method, off_v.mean())
