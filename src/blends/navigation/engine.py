"""The error-state filter engine: one compiled loop over a prepared timeline.

The timeline holds the IMU samples and the record epochs merged in the direction of
integration (times decreasing for the backward filter). The loop mechanizes every
interval, accumulates the interval-averaged R_nb and f_n, propagates the covariance at
the configured rate and at every epoch, and at epochs records the prior, applies the
GNSS update (Joseph form, chi-square gate) and feeds back the estimate.

Feedback is per block: position and velocity always; attitude and each bias block only
once their standard deviation is below a threshold, so a filter started with no
information (the backward filter) never injects a correction that its linearization
cannot carry. Blocks not fed back stay in the error estimate ``dx`` and propagate with
Phi; with a converged filter every block is fed back and ``dx`` is reset to zero.

With ``NUMBA_DISABLE_JIT=1`` this same source runs as plain numpy (the tested twin).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from blends.navigation.error_model import discretize, error_dynamics
from blends.navigation.measurements import gnss_position_residual
from blends.navigation.mechanization import (
    quat_from_rotvec1,
    quat_mul,
    quat_to_dcm1,
    radii1,
    strapdown_step,
)


@njit(cache=True)
def boxplus1(x, dx):
    """Twin of blends.navigation.state.boxplus for one state."""
    out = x.copy()
    r_m, r_n = radii1(x[0])
    out[0] = x[0] + dx[0] / (r_m + x[2])
    out[1] = x[1] + dx[1] / ((r_n + x[2]) * np.cos(x[0]))
    out[2] = x[2] - dx[2]
    out[3:6] = x[3:6] + dx[3:6]
    q = quat_mul(quat_from_rotvec1(dx[6:9]), x[6:10])
    out[6:10] = q / np.sqrt(np.sum(q * q))
    out[10:16] = x[10:16] + dx[9:15]
    return out


@njit(cache=True)
def joseph_update(dx, P, z, H, var, gate):
    """Gated Kalman update in Joseph form with diagonal measurement noise ``var``.

    Returns (dx+, P+, correction, innovation, S, accepted); a fix whose normalized
    innovation squared exceeds ``gate`` leaves dx and P unchanged.
    """
    nu = z - H @ dx
    R = np.diag(var)
    S = H @ P @ H.T + R
    S = 0.5 * (S + S.T)
    if nu @ np.linalg.solve(S, nu) > gate:
        return dx, P, np.zeros(dx.size), nu, S, False
    gain = np.linalg.solve(S, H @ P).T
    corr = gain @ nu
    ikh = np.eye(dx.size) - gain @ H
    P_new = ikh @ P @ ikh.T + gain @ R @ gain.T
    return dx + corr, 0.5 * (P_new + P_new.T), corr, nu, S, True


@njit(cache=True)
def run_kernel(t, gyro, accel, node_epoch, n_epochs, fix_ok, fix_lat, fix_lon, fix_h, fix_var,
               x0, dx0, P0, lever, noise, gate, cov_dt, feedback_sigma):
    """Run the filter over the timeline; returns the record arrays (see FilterRecords).

    noise = (arw, vrw, sigma_ba_gm, tau_ba, sigma_bg_gm, tau_bg) in SI;
    feedback_sigma (15,): a block is fed back once all its sigmas are below these.
    """
    K = n_epochs
    x_prior = np.full((K, 16), np.nan)
    dx_prior = np.full((K, 15), np.nan)
    P_prior = np.full((K, 15, 15), np.nan)
    x_post = np.full((K, 16), np.nan)
    dx_post = np.full((K, 15), np.nan)
    P_post = np.full((K, 15, 15), np.nan)
    Phi = np.full((K, 15, 15), np.nan)
    Qd = np.full((K, 15, 15), np.nan)
    correction = np.zeros((K, 15))
    innovation = np.full((K, 3), np.nan)
    S_out = np.full((K, 3, 3), np.nan)
    rejected = np.zeros(K, dtype=np.bool_)

    x = x0.copy()
    dx = dx0.copy()
    P = P0.copy()
    phi_rec = np.eye(15)
    q_rec = np.zeros((15, 15))
    acc_r = np.zeros((3, 3))
    acc_f = np.zeros(3)
    acc_tau = 0.0
    x_start = x.copy()
    n = t.size
    for i in range(n):
        if i > 0:
            dt = t[i] - t[i - 1]
            r_nb = quat_to_dcm1(x[6:10])
            f_b = 0.5 * (accel[i - 1] + accel[i]) - x[10:13]
            acc_r += r_nb * dt
            acc_f += (r_nb @ f_b) * dt
            acc_tau += dt
            x = strapdown_step(x, gyro[i - 1], gyro[i], accel[i - 1], accel[i], dt)
        k = node_epoch[i]
        if acc_tau != 0.0 and (abs(acc_tau) >= cov_dt or k >= 0):
            F = error_dynamics(x_start, acc_r / acc_tau, acc_f / acc_tau)
            phi, qd = discretize(F, acc_tau, noise[0], noise[1], noise[2], noise[3], noise[4],
                                 noise[5])
            P = phi @ P @ phi.T + qd
            P = 0.5 * (P + P.T)
            dx = phi @ dx
            phi_rec = phi @ phi_rec
            q_rec = phi @ q_rec @ phi.T + qd
            acc_r[:] = 0.0
            acc_f[:] = 0.0
            acc_tau = 0.0
            x_start = x.copy()
        if k < 0:
            continue
        x_prior[k] = x
        dx_prior[k] = dx
        P_prior[k] = P
        Phi[k] = phi_rec
        Qd[k] = 0.5 * (q_rec + q_rec.T)
        phi_rec = np.eye(15)
        q_rec = np.zeros((15, 15))
        if fix_ok[k]:
            z, H = gnss_position_residual(x, lever, fix_lat[k], fix_lon[k], fix_h[k])
            dx, P, corr, nu, S, accepted = joseph_update(dx, P, z, H, fix_var[k], gate)
            innovation[k] = nu
            S_out[k] = S
            rejected[k] = not accepted
            correction[k] = corr
        fb = np.zeros(15)
        for b in range(5):
            ok = True
            for j in range(3 * b, 3 * b + 3):
                if P[j, j] > feedback_sigma[j] ** 2:
                    ok = False
            if ok:
                fb[3 * b:3 * b + 3] = 1.0
        x = boxplus1(x, dx * fb)
        dx = dx * (1.0 - fb)
        x_start = x.copy()
        x_post[k] = x
        dx_post[k] = dx
        P_post[k] = P
    return (x_prior, dx_prior, P_prior, x_post, dx_post, P_post, Phi, Qd, correction,
            innovation, S_out, rejected)
