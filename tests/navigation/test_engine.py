"""The filter engine: Joseph update, compiled/numpy twins, long-run covariance health."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from twin_scenario import scenario_records

from blends.config import FilterConfig
from blends.navigation import earth, rotation
from blends.navigation.engine import joseph_update
from blends.navigation.filters import forward_filter
from blends.navigation.mechanization import imu_from_trajectory
from blends.navigation.sensors import ImuData, PositionFixes


def _random_spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_joseph_update_equals_sequential_scalar_updates():
    rng = np.random.default_rng(0)
    P = _random_spd(rng, 15) * 0.1
    dx = rng.normal(size=15) * 0.1
    H = np.zeros((3, 15))
    H[:, :3] = np.eye(3)
    H[:, 6:9] = rng.normal(size=(3, 3)) * 0.3
    z = rng.normal(size=3)
    var = np.array([0.5, 0.7, 1.3])
    dx_j, P_j, corr, nu, S, ok = joseph_update(dx, P, z, H, var, 1e9)
    assert ok
    dx_s, P_s = dx.copy(), P.copy()
    for i in range(3):
        h = H[i]
        s = h @ P_s @ h + var[i]
        k = P_s @ h / s
        dx_s = dx_s + k * (z[i] - h @ dx_s)
        P_s = P_s - np.outer(k, h @ P_s)
    np.testing.assert_allclose(dx_j, dx_s, atol=1e-12)
    np.testing.assert_allclose(P_j, P_s, atol=1e-12)
    np.testing.assert_allclose(corr, dx_j - dx, atol=1e-15)
    np.testing.assert_allclose(S, H @ P @ H.T + np.diag(var), atol=1e-12)


def test_gate_rejects_outlier_and_leaves_state_unchanged():
    P = np.eye(15)
    H = np.zeros((3, 15))
    H[:, :3] = np.eye(3)
    dx, P2, corr, nu, S, ok = joseph_update(np.zeros(15), P, np.array([50.0, 0, 0]), H,
                                            np.ones(3), 21.1)
    assert not ok
    np.testing.assert_array_equal(P2, P)
    np.testing.assert_array_equal(dx, 0.0)


@pytest.mark.parametrize("gnss_error_state", ["off", "gauss_markov"])
def test_compiled_kernel_equals_numpy_twin(tmp_path, gnss_error_state):
    compiled = scenario_records(gnss_error_state)
    out = tmp_path / "twin.npz"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    here = Path(__file__).parent
    subprocess.run([sys.executable, str(here / "twin_scenario.py"), str(out), gnss_error_state],
                   check=True, env=env, cwd=here, timeout=600)
    plain = np.load(out)
    # Rounding differs (fused multiply-adds, summation order, by CPU). The backward
    # filter's diffuse start amplifies it where a state is unknown (a heading sigma of
    # 70 rad; 3e-7 rad apart on one AMD EPYC): its error state and covariance are compared
    # in units of their own sigma.
    sigma = np.sqrt(np.einsum("nii->ni", plain["b_P_prior"]))
    scaled = {"b_dx_prior": sigma, "b_P_prior": sigma[:, :, None] * sigma[:, None, :]}
    for key, value in compiled.items():
        scale = scaled.get(key, 1.0)
        np.testing.assert_allclose(value / scale, plain[key] / scale, rtol=1e-7, atol=1e-7,
                                   equal_nan=True, err_msg=key)


@pytest.mark.slow
def test_covariance_symmetric_positive_definite_after_an_hour_with_outage():
    rng = np.random.default_rng(5)
    rate, hours = 200.0, 1.0
    n = int(3600 * hours * rate)
    t = np.arange(n) / rate
    lat, lon, h = np.radians(30.6), np.radians(34.87), 520.0
    dcm = rotation.euler_to_dcm(0.01, -0.02, 0.8)
    gyro, accel = imu_from_trajectory(lat, lon, h, np.zeros(3), np.zeros(3), dcm, np.zeros(3))
    gyro = gyro + 1e-3 + rng.normal(0, 2e-3, (n, 3))
    accel = accel + 0.03 + rng.normal(0, 4e-2, (n, 3))
    tg = np.arange(0.1, t[-1], 0.2)
    ned = rng.normal(0, 0.5, (tg.size, 3))
    glat, glon, gh = earth.ned_to_geodetic(ned, (lat, lon, h))
    fixes = PositionFixes(tg, glat, glon, gh, np.full((tg.size, 3), 0.25))
    config = FilterConfig(initial_heading_deg=45.0, gnss_latency_s=0.0, lever_arm_m=(0.0, 0.0, 0.0))
    res = forward_filter(ImuData(t, gyro, accel), fixes, config, outages=((1800.0, 1920.0),))
    for P in (res.records.P_prior, res.records.P_post):
        np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
        assert np.linalg.eigvalsh(P).min() > 0.0
    assert np.all(np.isfinite(res.records.x_post))


def _timeline_oracle(imu, epochs, t_from, t_to):
    """The timeline by numpy's set operations and np.interp (the vectorized form the
    compiled merge replaced)."""
    lo, hi = min(t_from, t_to), max(t_from, t_to)
    base = np.r_[lo, imu.t[(imu.t > lo) & (imu.t < hi)], hi]
    ep_idx = np.flatnonzero((epochs >= lo) & (epochs <= hi))
    ep = epochs[ep_idx]
    new = ~np.isin(ep, base)
    t = np.sort(np.r_[base, ep[new]], kind="stable")
    node_epoch = np.full(t.size, -1)
    node_epoch[np.searchsorted(t, ep)] = ep_idx
    is_sample = np.isin(t, imu.t) & (t > lo) & (t < hi)
    gyro = np.column_stack([np.interp(t, imu.t, imu.gyro[:, j]) for j in range(3)])
    accel = np.column_stack([np.interp(t, imu.t, imu.accel[:, j]) for j in range(3)])
    at = np.searchsorted(imu.t, t[is_sample])
    gyro[is_sample], accel[is_sample] = imu.gyro[at], imu.accel[at]
    if t_to < t_from:
        t, gyro, accel, node_epoch = (a[::-1] for a in (t, gyro, accel, node_epoch))
    return t, gyro, accel, node_epoch


@pytest.mark.parametrize("t_from, t_to", [
    (0, 399),          # the whole log (ints: sample indices)
    (0.3337, 1.5021),  # ends between samples, on epochs
    (70, 300),         # ends on samples that are epochs
    (1.5021, 0.3337),  # backward
    (300, 70),
    (0.7, 0.7),        # a single instant: two nodes
])
def test_the_compiled_timeline_equals_numpys_merge_bit_for_bit(t_from, t_to):
    from blends.navigation.filters import build_timeline
    rng = np.random.default_rng(3)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.004, 0.006, 399)])
    t *= 2.0 / t[-1]
    imu = ImuData(t, rng.normal(size=(t.size, 3)), rng.normal(size=(t.size, 3)) * 9.0)
    # epochs at samples, between them, at the window's ends and outside it
    epochs = np.unique(np.r_[t[::37], t[70], t[300], rng.uniform(0.0, 2.0, 40), 0.7, 0.3337,
                             1.5021])
    t_from, t_to = (t[v] if isinstance(v, int) else v for v in (t_from, t_to))
    got = build_timeline(imu, epochs, t_from, t_to)
    want = _timeline_oracle(imu, epochs, t_from, t_to)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert got[0][0] == t_from and got[0][-1] == t_to
    assert np.all(np.diff(got[0]) >= 0) if t_to >= t_from else np.all(np.diff(got[0]) <= 0)
