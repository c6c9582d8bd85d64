"""F, Phi and Qd against nonlinear integration; the GNSS H against finite differences."""

import numpy as np
import pytest
from motion import fix_jacobian_fd, synthesize

from blends.navigation.engine import run_records
from blends.navigation.error_model import discretize, error_dynamics
from blends.navigation.measurements import GnssPosition
from blends.navigation.mechanization import integrate
from blends.navigation.state import boxminus, boxplus, make_state

HUGE_TAU = 1e12  # the nonlinear integration keeps biases constant


def _linear_transition(x0, t, gyro, accel, epochs, cov_rate_hz):
    """Product of the engine's recorded transitions along the nominal trajectory."""
    node_epoch = np.full(t.size, -1)
    idx = np.searchsorted(t, epochs)
    node_epoch[idx] = np.arange(epochs.size)
    k = epochs.size
    out = run_records(t, gyro, accel, node_epoch, k, np.zeros(k, dtype=bool), np.zeros(k),
                      np.zeros(k), np.zeros(k), np.ones((k, 3)), x0, np.zeros(15),
                      np.eye(15) * 1e-12, np.zeros(3), np.array([0.0, 0.0, 0.0, HUGE_TAU, 0.0,
                                                                 HUGE_TAU]),
                      1e9, 1.0 / cov_rate_hz, np.full(15, np.inf),
                      np.zeros((t.size, 2)), np.inf, np.ones(4))
    phi_total = np.eye(15)
    for phi in out[6]:
        phi_total = phi @ phi_total
    return phi_total, out


@pytest.mark.parametrize("cov_rate_hz", [200.0, 20.0])
def test_phi_matches_difference_of_nonlinear_integrations(cov_rate_hz):
    t = np.linspace(0.0, 60.0, 60 * 200 + 1)
    x0, gyro, accel, _ = synthesize(t)
    dx0 = np.r_[2.0, -1.0, 1.5, 0.1, -0.05, 0.08, 2e-3, -1e-3, 5e-3, 0.02, -0.01, 0.015,
                1e-4, -2e-4, 1.5e-4]
    nominal = integrate(x0, t, gyro, accel)
    perturbed = integrate(boxplus(x0, dx0), t, gyro, accel)
    actual = boxminus(perturbed[-1], nominal[-1])
    epochs = t[::200][1:]
    phi, _ = _linear_transition(x0, t, gyro, accel, epochs, cov_rate_hz)
    predicted = phi @ dx0
    for block in (slice(0, 3), slice(3, 6), slice(6, 9)):
        err = np.linalg.norm(predicted[block] - actual[block])
        assert err < 0.03 * np.linalg.norm(actual[block])
    # Each error source alone must also propagate with the right sign.
    for j in range(15):
        e = np.zeros(15)
        e[j] = dx0[j]
        act = boxminus(integrate(boxplus(x0, e), t, gyro, accel)[-1], nominal[-1])
        pred = phi @ e
        assert np.linalg.norm(pred - act) < 0.05 * np.linalg.norm(act) + 1e-6


def test_covariance_at_lower_rate_agrees_with_per_sample():
    rng = np.random.default_rng(2)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-3e-4, 3e-4, 30 * 200)])
    x0, gyro, accel, _ = synthesize(t)
    epochs = t[::40][1:]
    k = epochs.size
    noise = np.array([2.4e-4, 3e-3, 2e-3, 300.0, 1e-4, 300.0])

    def run(rate):
        node_epoch = np.full(t.size, -1)
        node_epoch[np.searchsorted(t, epochs)] = np.arange(k)
        return run_records(t, gyro, accel, node_epoch, k, np.zeros(k, dtype=bool), np.zeros(k),
                           np.zeros(k), np.zeros(k), np.ones((k, 3)), x0, np.zeros(15),
                           np.diag(np.r_[[1.0] * 3, [0.1] * 3, [1e-3] * 3, [1e-3] * 3,
                                         [1e-7] * 3]),
                           np.zeros(3), noise, 1e9, 1.0 / rate, np.full(15, np.inf),
                           np.zeros((t.size, 2)), np.inf, np.ones(4))[2]

    per_sample = run(1000.0)
    low_rate = run(25.0)
    sig_hi = np.sqrt(np.einsum("kii->ki", per_sample))
    sig_lo = np.sqrt(np.einsum("kii->ki", low_rate))
    np.testing.assert_allclose(sig_lo, sig_hi, rtol=0.01)


def test_discretization_bias_blocks_exact_and_qd_symmetric_psd():
    x = make_state(0.5, 0.6, 100.0, [3.0, -2.0, 0.5], [0.9, 0.1, 0.2, 0.3])
    F = error_dynamics(x, np.eye(3), np.array([0.5, -0.3, -9.8]))
    for tau in (0.02, -0.02, 1.0):
        phi, qd = discretize(F.copy(), tau, 1e-4, 3e-3, 2e-3, 100.0, 1e-4, 200.0)
        assert phi[9, 9] == pytest.approx(np.exp(-tau / 100.0))
        assert qd[12, 12] == pytest.approx(1e-8 * abs(1 - np.exp(-2 * tau / 200.0)))
        np.testing.assert_array_equal(qd, qd.T)
        assert np.linalg.eigvalsh(qd).min() > -1e-18
    # Forward then backward over the same interval undoes the transition (to 3rd order).
    phi_f, _ = discretize(F.copy(), 0.02, 0, 0, 1, 100.0, 1, 200.0)
    phi_b, _ = discretize(F.copy(), -0.02, 0, 0, 1, 100.0, 1, 200.0)
    np.testing.assert_allclose(phi_b @ phi_f, np.eye(15), atol=1e-6)


def test_gnss_h_matches_finite_differences_with_lever_arm():
    rng = np.random.default_rng(8)
    model = GnssPosition((0.3, -0.2, -0.5))
    x = make_state(0.53, 0.61, 540.0, [2.0, 1.0, 0.0], rng.normal(size=4))
    meas = np.array([x[0] + 1e-6, x[1] - 2e-6, x[2] + 3.0])
    z0, H = model.residual(x, meas)
    np.testing.assert_allclose(H, fix_jacobian_fd(model, x, meas, 15), atol=1e-5)
    assert np.abs(H[:, 6:9]).max() > 0.1  # the lever arm column is really there
