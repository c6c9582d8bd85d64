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

Cost model (what keeps a one-hour 200 Hz log to well under a second): per IMU sample
only scalar arithmetic (no array allocated); per covariance interval a structured Phi/Qd
that skips F's zero blocks, folded into the composite transition since the last record;
per record one congruence for P and a Joseph update over H's non-zero columns only.

With ``NUMBA_DISABLE_JIT=1`` this same source runs as plain numpy (the tested twin).
"""

from __future__ import annotations

import numpy as np

from blends.kernels import kernel
from blends.navigation.error_model import (
    NE_NAV,
    compose_into,
    congruence_into,
    discretize_into,
    error_dynamics_into,
    gnss_error_block_into,
)
from blends.navigation.measurements import gnss_position_residual
from blends.navigation.mechanization import (
    quat_from_rotvec1,
    quat_mul,
    radii1,
    strapdown_into,
)


@kernel
def boxplus1(x, dx):
    """Twin of blends.navigation.state.boxplus for one state (any additive tail)."""
    out = x.copy()
    r_m, r_n = radii1(x[0])
    out[0] = x[0] + dx[0] / (r_m + x[2])
    out[1] = x[1] + dx[1] / ((r_n + x[2]) * np.cos(x[0]))
    out[2] = x[2] - dx[2]
    out[3:6] = x[3:6] + dx[3:6]
    q = quat_mul(quat_from_rotvec1(dx[6:9]), x[6:10])
    out[6:10] = q / np.sqrt(np.sum(q * q))
    out[10:16] = x[10:16] + dx[9:15]
    for j in range(NE_NAV, dx.size):
        out[j + 1] = x[j + 1] + dx[j]
    return out


@kernel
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


def size_token(n: int) -> tuple:
    """A tuple of length n: numba compiles its length as a constant, so a kernel taking it
    gets machine code per state size with fixed-size loops (runtime-sized loops over the
    15 states ran at half the speed)."""
    return (0,) * n


_FIX_SIZE = (0, 0, 0)  # size token of a position fix's three components


@kernel
def cholesky_lower(a, out, size):
    """Lower factor of sym(a) into ``out``; False if a is not finite and positive definite.
    ``size``: :func:`size_token` of a's order."""
    n = len(size)
    for i in range(n):
        for j in range(n):
            if not np.isfinite(a[i, j]):
                return False
    for j in range(n):
        s = a[j, j]
        for m in range(j):
            s -= out[j, m] * out[j, m]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        out[j, j] = d
        for i in range(j + 1, n):
            s = 0.5 * (a[i, j] + a[j, i])
            for m in range(j):
                s -= out[i, m] * out[j, m]
            out[i, j] = s / d
        for i in range(j):
            out[i, j] = 0.0
    return True


@kernel
def cho_solve_vec(chol, b, out):
    """(L L^T) x = b, forward then backward substitution."""
    n = b.size
    for i in range(n):
        s = b[i]
        for m in range(i):
            s -= chol[i, m] * out[m]
        out[i] = s / chol[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for m in range(i + 1, n):
            s -= chol[m, i] * out[m]
        out[i] = s / chol[i, i]


@kernel
def cho_solve_mat(chol, b, out):
    """(L L^T) X = B for a matrix B (columns solved together, row by row)."""
    n, k = b.shape
    for i in range(n):
        for c in range(k):
            out[i, c] = b[i, c]
        for m in range(i):
            lim = chol[i, m]
            if lim != 0.0:
                for c in range(k):
                    out[i, c] -= lim * out[m, c]
        d = chol[i, i]
        for c in range(k):
            out[i, c] /= d
    for i in range(n - 1, -1, -1):
        for m in range(i + 1, n):
            lmi = chol[m, i]
            if lmi != 0.0:
                for c in range(k):
                    out[i, c] -= lmi * out[m, c]
        d = chol[i, i]
        for c in range(k):
            out[i, c] /= d


@kernel
def joseph_update_into(dx, P, z, H, var, gate, corr, nu, S, work):
    """In-place twin of :func:`joseph_update`: same Joseph-form arithmetic, skipping the
    all-zero columns of H (for the GNSS position model 9 of 15), without allocations
    beyond a few small arrays per update.

    On acceptance ``dx`` and ``P`` are updated and ``corr`` holds the correction; ``nu``
    and ``S`` are always written. ``work``: (2, n, n) scratch. Returns accepted.
    """
    n = dx.size
    m_dim = z.size
    if m_dim != len(_FIX_SIZE):
        raise ValueError("joseph_update_into: expected a fix of three components")
    cols = np.empty(n, dtype=np.int64)
    nc = 0
    for j in range(n):
        nz = False
        for r in range(m_dim):
            if H[r, j] != 0.0:
                nz = True
        if nz:
            cols[nc] = j
            nc += 1
    hp = np.zeros((m_dim, n))  # H P
    for r in range(m_dim):
        nu[r] = z[r]
        for c in range(nc):
            j = cols[c]
            nu[r] -= H[r, j] * dx[j]
            for q in range(n):
                hp[r, q] += H[r, j] * P[j, q]
    for r in range(m_dim):
        for q in range(m_dim):
            v = 0.0
            for c in range(nc):
                v += hp[r, cols[c]] * H[q, cols[c]]
            S[r, q] = v
        S[r, r] += var[r]
    for r in range(m_dim):
        for q in range(r + 1, m_dim):
            v = 0.5 * (S[r, q] + S[q, r])
            S[r, q] = v
            S[q, r] = v
    # S = H P H^T + R is positive definite; a hand-written Cholesky keeps LAPACK (and the
    # scipy that numba reaches it through) out of the compiled filter.
    chol = np.empty((m_dim, m_dim))
    s_nu = np.empty(m_dim)
    accepted = cholesky_lower(S, chol, _FIX_SIZE)
    if accepted:
        cho_solve_vec(chol, nu, s_nu)
        maha = 0.0
        for r in range(m_dim):
            maha += nu[r] * s_nu[r]
        accepted = maha <= gate
    if not accepted:
        for j in range(n):
            corr[j] = 0.0
        return False
    s_hp = np.empty((m_dim, n))
    cho_solve_mat(chol, hp, s_hp)
    gain = s_hp.T  # K = P H^T S^-1 (n x m)
    for j in range(n):
        v = 0.0
        for r in range(m_dim):
            v += gain[j, r] * nu[r]
        corr[j] = v
    # (I - K H) P (I - K H)^T + K R K^T, with K H non-zero only in H's columns.
    kh = np.zeros((n, nc))
    for i in range(n):
        for c in range(nc):
            v = 0.0
            for r in range(m_dim):
                v += gain[i, r] * H[r, cols[c]]
            kh[i, c] = v
    a = work[0]  # (I - K H) P
    for i in range(n):
        for q in range(n):
            a[i, q] = P[i, q]
        for c in range(nc):
            k = kh[i, c]
            if k != 0.0:
                row = cols[c]
                for q in range(n):
                    a[i, q] -= k * P[row, q]
    for i in range(n):
        for j in range(i, n):
            v = a[i, j]
            for c in range(nc):
                v -= a[i, cols[c]] * kh[j, c]
            krk = 0.0
            for r in range(m_dim):
                krk += gain[i, r] * var[r] * gain[j, r]
            v = v + krk
            P[i, j] = v
            P[j, i] = v
    for j in range(n):
        dx[j] += corr[j]
    return True


@kernel
def _feedback(x, dx, P, feedback_sigma, x_out):
    """Feed back every block whose sigmas are all below the thresholds; reset it in dx."""
    n = dx.size
    fb = np.zeros(n)
    for b in range(n // 3):
        ok = True
        for j in range(3 * b, 3 * b + 3):
            if P[j, j] > feedback_sigma[j] ** 2:
                ok = False
        if ok:
            fb[3 * b:3 * b + 3] = 1.0
    x_out[:] = boxplus1(x, dx * fb)
    for j in range(n):
        dx[j] = dx[j] * (1.0 - fb[j])


@kernel
def _interp_row(t, values, lo, hi, x, out, row):
    """np.interp of every column of ``values`` at ``x`` over the samples [lo, hi) of
    ``t``, into ``out[row]``: the same arithmetic as numpy's, so the same bits."""
    if x <= t[lo]:
        j = lo
    elif x >= t[hi - 1]:
        j = hi - 1
    else:
        a, b = lo, hi - 1  # t[a] <= x < t[b]
        while b - a > 1:
            m = (a + b) // 2
            if t[m] <= x:
                a = m
            else:
                b = m
        j = a
    at_sample = x <= t[lo] or x >= t[hi - 1] or t[j] == x
    for c in range(values.shape[1]):
        if at_sample:
            out[row, c] = values[j, c]
            continue
        slope = (values[j + 1, c] - values[j, c]) / (t[j + 1] - t[j])
        v = slope * (x - t[j]) + values[j, c]
        if np.isnan(v):
            v = slope * (x - t[j + 1]) + values[j + 1, c]
            if np.isnan(v) and values[j, c] == values[j + 1, c]:
                v = values[j, c]
        out[row, c] = v


@kernel(signatures=(
    "f8:1, f8:2, f8:2, f8:1, f8, f8, i8, i8, i8, i8, b1, f8:1, f8:2, f8:2, i8:1 -> i8",))
def timeline_into(imu_t, gyro, accel, epochs, lo, hi, s_lo, s_hi, e_lo, e_hi, reverse,
                  t_out, gyro_out, accel_out, node_epoch):
    """The timeline of :func:`blends.navigation.filters.build_timeline`: ``lo``, the IMU
    samples [s_lo, s_hi) (strictly inside (lo, hi)) and the epochs [e_lo, e_hi) (inside
    [lo, hi]) merged in time order, then ``hi``; an epoch at a node's time shares that
    node (the first one). Written from the end when ``reverse``. Readings at nodes that
    are not samples are interpolated linearly. Returns the number of nodes, which must be
    the outputs' length (nothing is written past it).

    One loop body for every node: a helper called per node would pass its arrays by
    reference count, several times the cost of the node itself."""
    n_out = t_out.size
    near_lo, near_hi = max(s_lo - 1, 0), min(s_hi + 1, imu_t.size)
    s, e, node = s_lo, e_lo, 0
    while True:
        last = False
        if node == 0:
            tn, sample = lo, -1
        elif s < s_hi or (e < e_hi and epochs[e] < hi):
            if s < s_hi and (e >= e_hi or epochs[e] >= hi or imu_t[s] <= epochs[e]):
                tn, sample = imu_t[s], s
                s += 1
            else:
                tn, sample = epochs[e], -1
        else:
            tn, sample, last = hi, -1, True
        pos = n_out - 1 - node if reverse else node
        if pos < 0 or pos >= n_out:
            return node + 1
        t_out[pos] = tn
        if e < e_hi and epochs[e] == tn:
            node_epoch[pos] = e
            e += 1
        else:
            node_epoch[pos] = -1
        if sample >= 0:
            for c in range(3):
                gyro_out[pos, c] = gyro[sample, c]
                accel_out[pos, c] = accel[sample, c]
        else:
            _interp_row(imu_t, gyro, near_lo, near_hi, tn, gyro_out, pos)
            _interp_row(imu_t, accel, near_lo, near_hi, tn, accel_out, pos)
        node += 1
        if last:
            return node


# The record fields, in the order run_kernel takes them (see FilterRecords).
RECORD_FIELDS = ("x_prior", "dx_prior", "P_prior", "x_post", "dx_post", "P_post", "Phi", "Qd",
                 "correction", "innovation", "S", "rejected")


def run_records(t, gyro, accel, node_epoch, n_epochs, fix_ok, fix_lat, fix_lon, fix_h,
                fix_var, x0, dx0, P0, lever, noise, gate, cov_dt, feedback_sigma,
                extra_noise, reset_after, gnss_error) -> tuple:
    """:func:`run_kernel` on record arrays allocated here: returns them in RECORD_FIELDS
    order, then ``stop_k``. Records the loop does not reach are NaN (zero corrections,
    not rejected).

    numpy allocates them, not the kernel: numpy maps large arrays on transparent huge
    pages, numba's allocator does not, and the page faults of a fresh 4 kB-paged record
    set (70 MB for 30 minutes) cost a pass more than its stores. They are not filled
    beforehand either: a fill is a second pass over that memory.
    """
    K, nx, ne = int(n_epochs), np.shape(x0)[0], np.shape(P0)[0]
    # Uninitialised: the kernel writes every record once, the unreached ones included.
    records = tuple(np.empty(shape) for shape in (
        (K, nx), (K, ne), (K, ne, ne), (K, nx), (K, ne), (K, ne, ne), (K, ne, ne),
        (K, ne, ne), (K, ne), (K, 3), (K, 3, 3))) + (np.empty(K, dtype=bool),)
    stop_k = run_kernel(t, gyro, accel, node_epoch, fix_ok, fix_lat, fix_lon, fix_h, fix_var,
                        x0, dx0, P0, lever, noise, gate, cov_dt, feedback_sigma, extra_noise,
                        reset_after, gnss_error, *records)
    return records + (stop_k,)


@kernel(signatures=(
    "f8:1, f8:2, f8:2, i8:1, b1:1, f8:1, f8:1, f8:1, f8:2, f8:1, f8:1, f8:2, f8:1, f8:1,"
    " f8, f8, f8:1, f8:2, f8, f8:1,"
    " f8:2, f8:2, f8:3, f8:2, f8:2, f8:3, f8:3, f8:3, f8:2, f8:2, f8:3, b1:1 -> i8",))
def run_kernel(t, gyro, accel, node_epoch, fix_ok, fix_lat, fix_lon, fix_h, fix_var,
               x0, dx0, P0, lever, noise, gate, cov_dt, feedback_sigma, extra_noise,
               reset_after, gnss_error, x_prior, dx_prior, P_prior, x_post, dx_post, P_post,
               Phi, Qd, correction, innovation, S_out, rejected):
    """Run the filter over the timeline, writing the records (see FilterRecords and
    :func:`run_records`, which allocates them) of every epoch it reaches; returns
    ``stop_k``. Every record is written, those of the epochs it does not reach NaN (no
    correction, not rejected), so the record arrays may come uninitialised.

    noise = (arw, vrw, sigma_ba_gm, tau_ba, sigma_bg_gm, tau_bg) in SI;
    n = P0.shape[0] error states: the 15 navigation states, or 18 with the GNSS position
    error b (NED m, nominal x[16:19]): b' = -b / tau + w in both directions of time (the
    stationary process is its own time reversal), the fix model z = p + lever + b + v;
    gnss_error = (sigma_n, sigma_e, sigma_d, tau) of b in SI, read only when n = 18.
    feedback_sigma (n,): a block is fed back once all its sigmas are below these.
    extra_noise (n, 2): gyro and accel white-noise variance densities [SI^2 s] added over
    the interval that ends at node i (IMU gaps bridged by interpolation; zero elsewhere):
    the interval's effective density is sqrt(arw^2 + mean of the extra over the interval).
    reset_after [s]: the loop stops at the epoch where fixes have been rejected in a row
    for this long (at least three), after recording its prior: ``stop_k`` is that epoch,
    -1 when the pass ran to the end. The caller resets and restarts there.

    Per sample: one allocation-free strapdown step and the scalar accumulation of the
    interval means of R_nb and f_n. Per covariance interval: Phi and Qd of the interval
    (structured, :func:`discretize_into`), folded into the composite transition and
    noise since the last record. At a record: P- = Phi_rec P+ Phi_rec^T + Q_rec, which
    equals the interval-by-interval propagation in exact arithmetic and costs one
    congruence per record instead of one per interval.
    """
    ne = P0.shape[0]
    x = x0.copy()
    dx = dx0.copy()
    P = 0.5 * (P0 + P0.T)  # bit-identical for the symmetric P0 callers pass
    # Composite transition and noise since the last record, and their scratch buffers;
    # every buffer that holds a transition keeps the structural zeros of its form.
    phi_rec = np.eye(ne)
    q_rec = np.zeros((ne, ne))
    phi = np.zeros((ne, ne))
    qd = np.zeros((ne, ne))
    phi_tmp = np.zeros((ne, ne))  # compose_into writes only the structure's non-zeros
    tmp = np.zeros((ne, ne))  # congruence scratch (dense)
    F = np.zeros((ne, ne))
    work = np.zeros((3, 9, ne))
    work2 = np.zeros((2, ne, ne))
    dx_tmp = np.empty(ne)
    r_avg = np.empty((3, 3))
    f_avg = np.empty(3)
    nu = np.empty(3)
    S = np.empty((3, 3))
    corr = np.empty(ne)
    n_steps = 0  # covariance intervals since the last record
    acc_r = np.zeros((3, 3))
    acc_f = np.zeros(3)
    acc_tau = 0.0
    acc_qg = 0.0  # extra gyro / accel variance accumulated over the interval
    acc_qa = 0.0
    t_first_rejected = np.nan  # first fix of the current run of rejected fixes
    n_rejected_run = 0
    stop_k = -1
    x_start = x.copy()
    n = t.size
    n_records = x_prior.shape[0]
    reached = np.zeros(n_records, dtype=np.int8)  # 1: prior written, 2: posterior too
    for i in range(n):
        if i > 0:
            dt = t[i] - t[i - 1]
            # Interval sums of R_nb dt and R_nb f_b dt at the start of each step.
            qw, qx, qy, qz = x[6], x[7], x[8], x[9]
            r00 = 1 - 2 * (qy * qy + qz * qz)
            r01 = 2 * (qx * qy - qw * qz)
            r02 = 2 * (qx * qz + qw * qy)
            r10 = 2 * (qx * qy + qw * qz)
            r11 = 1 - 2 * (qx * qx + qz * qz)
            r12 = 2 * (qy * qz - qw * qx)
            r20 = 2 * (qx * qz - qw * qy)
            r21 = 2 * (qy * qz + qw * qx)
            r22 = 1 - 2 * (qx * qx + qy * qy)
            fb0 = 0.5 * (accel[i - 1, 0] + accel[i, 0]) - x[10]
            fb1 = 0.5 * (accel[i - 1, 1] + accel[i, 1]) - x[11]
            fb2 = 0.5 * (accel[i - 1, 2] + accel[i, 2]) - x[12]
            acc_r[0, 0] += r00 * dt
            acc_r[0, 1] += r01 * dt
            acc_r[0, 2] += r02 * dt
            acc_r[1, 0] += r10 * dt
            acc_r[1, 1] += r11 * dt
            acc_r[1, 2] += r12 * dt
            acc_r[2, 0] += r20 * dt
            acc_r[2, 1] += r21 * dt
            acc_r[2, 2] += r22 * dt
            acc_f[0] += (r00 * fb0 + r01 * fb1 + r02 * fb2) * dt
            acc_f[1] += (r10 * fb0 + r11 * fb1 + r12 * fb2) * dt
            acc_f[2] += (r20 * fb0 + r21 * fb1 + r22 * fb2) * dt
            acc_tau += dt
            acc_qg += extra_noise[i, 0] * dt
            acc_qa += extra_noise[i, 1] * dt
            strapdown_into(x, gyro, accel, i, dt, x)
        k = node_epoch[i]
        if acc_tau != 0.0 and (abs(acc_tau) >= cov_dt or k >= 0):
            for a in range(3):
                for b in range(3):
                    r_avg[a, b] = acc_r[a, b] / acc_tau
                f_avg[a] = acc_f[a] / acc_tau
            error_dynamics_into(x_start, r_avg, f_avg, F)
            arw = np.sqrt(noise[0] ** 2 + acc_qg / acc_tau)
            vrw = np.sqrt(noise[1] ** 2 + acc_qa / acc_tau)
            discretize_into(F, acc_tau, arw, vrw, noise[2], noise[3], noise[4],
                            noise[5], phi, qd, work)
            if ne > NE_NAV:
                gnss_error_block_into(acc_tau, gnss_error, phi, qd)
                for j in range(NE_NAV, ne):  # the nominal b decays as its error does
                    x[j + 1] *= phi[j, j]
            if n_steps == 0:
                # Identity and zero since the record: the products are phi and qd exactly.
                phi_rec[:] = phi
                q_rec[:] = qd
            else:
                compose_into(phi, phi_rec, phi_tmp)
                phi_rec[:] = phi_tmp
                congruence_into(phi, q_rec, qd, q_rec, tmp)
            n_steps += 1
            acc_r[:] = 0.0
            acc_f[:] = 0.0
            acc_tau = 0.0
            acc_qg = 0.0
            acc_qa = 0.0
            x_start[:] = x
        if k < 0:
            continue
        if n_steps > 0:
            congruence_into(phi_rec, P, q_rec, P, tmp)
            for a in range(ne):
                v = 0.0
                for b in range(ne):
                    v += phi_rec[a, b] * dx[b]
                dx_tmp[a] = v
            dx[:] = dx_tmp
        x_prior[k] = x
        dx_prior[k] = dx
        P_prior[k] = P
        Phi[k] = phi_rec
        Qd[k] = q_rec
        phi_rec[:] = 0.0
        for a in range(ne):
            phi_rec[a, a] = 1.0
        q_rec[:] = 0.0
        n_steps = 0
        reached[k] = 1
        if not fix_ok[k]:
            innovation[k] = np.nan
            S_out[k] = np.nan
            rejected[k] = False
            correction[k] = 0.0
        else:
            z, H = gnss_position_residual(x, lever, fix_lat[k], fix_lon[k], fix_h[k], ne)
            accepted = joseph_update_into(dx, P, z, H, fix_var[k], gate, corr, nu, S, work2)
            innovation[k] = nu
            S_out[k] = S
            rejected[k] = not accepted
            correction[k] = corr
            if accepted:
                n_rejected_run = 0
            else:
                if n_rejected_run == 0:
                    t_first_rejected = t[i]
                n_rejected_run += 1
                if n_rejected_run >= 3 and abs(t[i] - t_first_rejected) >= reset_after:
                    stop_k = k
                    break
        _feedback(x, dx, P, feedback_sigma, x)
        x_start[:] = x
        x_post[k] = x
        dx_post[k] = dx
        P_post[k] = P
        reached[k] = 2
    for k in range(n_records):
        if reached[k] < 2:
            x_post[k] = np.nan
            dx_post[k] = np.nan
            P_post[k] = np.nan
        if reached[k] == 0:
            x_prior[k] = np.nan
            dx_prior[k] = np.nan
            P_prior[k] = np.nan
            Phi[k] = np.nan
            Qd[k] = np.nan
            innovation[k] = np.nan
            S_out[k] = np.nan
            rejected[k] = False
            correction[k] = 0.0
    return stop_k
