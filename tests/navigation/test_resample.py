"""Resampling of trajectories: exact at the samples, linear / slerp in between."""

from __future__ import annotations

import numpy as np
import pytest

from blends.navigation import state
from blends.navigation.records import Trajectory
from blends.navigation.rotation import (
    dcm_to_euler,
    quat_from_rotvec,
    quat_multiply,
    quat_to_dcm,
    quat_to_rotvec,
)
from blends.navigation.smoothers import resample


def random_spd(rng, k, n):
    a = rng.normal(size=(k, n, n))
    return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(n)


def ins_trajectory(rng, k=12):
    t = np.cumsum(rng.uniform(0.1, 0.3, k)) + 1.7e9  # absolute Unix time, as INSANE
    x = np.zeros((k, state.NX))
    x[:, state.LAT] = 0.6 + 1e-6 * rng.normal(size=k)
    x[:, state.LON] = -1.2 + 1e-6 * rng.normal(size=k)
    x[:, state.H] = 50.0 + rng.normal(size=k)
    x[:, state.VEL] = rng.normal(size=(k, 3))
    x[:, state.QUAT] = quat_from_rotvec(rng.normal(size=(k, 3)))
    x[:, state.BA] = 0.01 * rng.normal(size=(k, 3))
    x[:, state.BG] = 1e-4 * rng.normal(size=(k, 3))
    return Trajectory("tfs", t, x, random_spd(rng, k, state.NE), meta={"note": "kept"})


def test_exact_at_sample_times():
    rng = np.random.default_rng(0)
    for traj in (ins_trajectory(rng),
                 Trajectory("lin", np.arange(8.0), rng.normal(size=(8, 4)),
                            random_spd(rng, 8, 4))):
        out = resample(traj, traj.t)
        np.testing.assert_array_equal(out.x, traj.x)
        np.testing.assert_array_equal(out.P, traj.P)
        np.testing.assert_array_equal(out.t, traj.t)
        assert out.method == traj.method
        assert out.meta.get("note") == traj.meta.get("note")
        assert out.meta["resampled_from"] == len(traj)


def test_linear_midpoints():
    rng = np.random.default_rng(1)
    t = np.array([0.0, 0.5, 2.0, 2.1])
    x = rng.normal(size=(4, 5))
    P = random_spd(rng, 4, 5)
    mid = 0.5 * (t[1:] + t[:-1])
    out = resample(Trajectory("lin", t, x, P), mid)
    np.testing.assert_allclose(out.x, 0.5 * (x[1:] + x[:-1]), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(out.P, 0.5 * (P[1:] + P[:-1]), rtol=1e-14, atol=1e-14)
    # a quarter of the way
    q = resample(Trajectory("lin", t, x, P), [0.125])
    np.testing.assert_allclose(q.x[0], 0.75 * x[0] + 0.25 * x[1], rtol=1e-14, atol=1e-14)


def test_ins_position_velocity_biases_linear_and_covariance_symmetric():
    rng = np.random.default_rng(2)
    traj = ins_trajectory(rng)
    mid = 0.5 * (traj.t[1:] + traj.t[:-1])
    # at 1.7e9 s the midpoint itself is rounded (0.24 us steps): use its exact weight
    w = ((mid - traj.t[:-1]) / np.diff(traj.t))[:, None]
    assert np.abs(w - 0.5).max() < 1e-5
    out = resample(traj, mid)
    linear_part = np.r_[state.LAT, state.LON, state.H, 3, 4, 5, 10, 11, 12, 13, 14, 15]
    expect = traj.x[:-1] + w * (traj.x[1:] - traj.x[:-1])
    np.testing.assert_allclose(out.x[:, linear_part], expect[:, linear_part], rtol=1e-13,
                               atol=1e-13)
    np.testing.assert_array_equal(out.P, np.swapaxes(out.P, -1, -2))
    expect_p = traj.P[:-1] + w[:, :, None] * (traj.P[1:] - traj.P[:-1])
    np.testing.assert_allclose(out.P, expect_p, rtol=1e-13, atol=1e-13)


def test_slerp_midpoint_of_known_rotation():
    """Yaw 10 deg to yaw 100 deg about the down axis: the midpoint is yaw 55 deg."""
    t = np.array([0.0, 1.0])
    x = np.zeros((2, state.NX))
    x[:, state.LAT] = 0.5
    yaw = np.radians([10.0, 100.0])
    x[:, state.QUAT] = quat_from_rotvec(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    P = np.broadcast_to(np.eye(state.NE), (2, state.NE, state.NE)).copy()
    out = resample(Trajectory("ekf", t, x, P), [0.5, 0.25])
    roll, pitch, yaw_out = dcm_to_euler(quat_to_dcm(out.x[:, state.QUAT]))
    np.testing.assert_allclose(np.degrees(yaw_out), [55.0, 32.5], atol=1e-12)
    np.testing.assert_allclose([roll, pitch], 0.0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(out.x[:, state.QUAT], axis=1), 1.0, atol=1e-15)


def test_slerp_general_axis_and_shortest_path():
    rng = np.random.default_rng(3)
    q0 = quat_from_rotvec(rng.normal(size=3))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    theta = 2.5  # large, but below pi
    q1 = quat_multiply(quat_from_rotvec(theta * axis), q0)
    x = np.zeros((2, state.NX))
    x[:, state.QUAT] = [q0, -q1]  # -q1 is the same attitude: slerp must take the short way
    P = np.broadcast_to(np.eye(state.NE), (2, state.NE, state.NE)).copy()
    w = np.array([0.1, 0.5, 0.9])
    out = resample(Trajectory("x", np.array([3.0, 4.0]), x, P), 3.0 + w)
    for wi, q in zip(w, out.x[:, state.QUAT], strict=True):
        expect = quat_multiply(quat_from_rotvec(wi * theta * axis), q0)
        rel = quat_to_rotvec(quat_multiply(q, expect * np.array([1, -1, -1, -1])))
        assert np.linalg.norm(rel) < 1e-12


def test_longitude_across_the_seam():
    t = np.array([0.0, 1.0])
    x = np.zeros((2, state.NX))
    x[:, state.QUAT] = [1.0, 0.0, 0.0, 0.0]
    x[:, state.LON] = [np.pi - 1e-6, -np.pi + 3e-6]
    P = np.broadcast_to(np.eye(state.NE), (2, state.NE, state.NE)).copy()
    out = resample(Trajectory("x", t, x, P), [0.25])
    dlon = np.angle(np.exp(1j * (out.x[0, state.LON] - np.pi)))
    assert abs(dlon) < 1e-15  # a quarter of the 4e-6 rad step: exactly on the seam
    out = resample(Trajectory("x", t, x, P), [0.75])
    assert abs(out.x[0, state.LON] - (-np.pi + 2e-6)) < 1e-12


def test_outside_span_and_bad_inputs_raise():
    rng = np.random.default_rng(4)
    traj = ins_trajectory(rng)
    for bad in ([traj.t[0] - 1e-3], [traj.t[-1] + 1e-3], [np.nan]):
        with pytest.raises(ValueError, match="outside the trajectory span"):
            resample(traj, bad)
    with pytest.raises(ValueError, match="strictly increasing"):
        resample(Trajectory("x", traj.t[::-1], traj.x, traj.P), traj.t[:2])
    with pytest.raises(ValueError, match="layout"):
        resample(traj, traj.t[:2], layout="se3")


def test_layout_choice():
    """16/15 arrays get slerp; explicit 'linear' interpolates the quaternion componentwise."""
    rng = np.random.default_rng(5)
    traj = ins_trajectory(rng)
    mid = 0.5 * (traj.t[:2].sum())
    w = (mid - traj.t[0]) / (traj.t[1] - traj.t[0])
    slerped = resample(traj, [mid])
    lin = resample(traj, [mid], layout="linear")
    np.testing.assert_allclose(lin.x[0], traj.x[0] + w * (traj.x[1] - traj.x[0]), rtol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(slerped.x[0, state.QUAT]), 1.0, atol=1e-15)
    assert np.abs(slerped.x[0, state.QUAT] - lin.x[0, state.QUAT]).max() > 1e-6
