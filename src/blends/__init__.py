"""BLENDS: post-processing INS/GNSS navigation with classical and learned smoothers.

Conventions (stated once here; every module obeys them)
--------------------------------------------------------
Frames
    n   navigation frame: local-level North-East-Down (NED) at the current position.
        Position is geodetic (lat, lon in rad inside, deg at the edges; h in m above the
        WGS-84 ellipsoid).
    b   body frame: Forward-Right-Down (FRD). INSANE's PX4 IMU is FLU and is converted at
        load time: (x, y, z) -> (x, -y, -z).
    Local Cartesian NED about a reference point (the run's ENU reference) is used for
    errors, outputs and plots.

Attitude
    ``R_nb`` (``dcm_nb`` in code) maps body vectors to navigation vectors,
    ``v_n = R_nb @ v_b``. Quaternions are Hamilton, scalar first (w, x, y, z).

Units
    SI inside (m, s, rad, m/s^2, rad/s). Degrees and human noise units (deg/h, deg/sqrt(h),
    m/s/sqrt(h), mg) only at the edges: files, plots, CLI and configuration, converted to
    SI once in :mod:`blends.config`.

Time
    float64 seconds on the IMU clock (absolute Unix time for INSANE). Never float32.

Nominal navigation state, a flat float64 vector of length 16 (:mod:`blends.navigation.state`)
    [lat, lon, h, v_n, v_e, v_d, q_w, q_x, q_y, q_z, ba_x, ba_y, ba_z, bg_x, bg_y, bg_z]
    with q the quaternion of R_nb and ba, bg the accelerometer and gyro bias estimates in b.

Error state, 15, in the seed paper's order
    dp (NED, m), dv (NED, m/s), psi (attitude error in n, rad), dba (m/s^2), dbg (rad/s),
    defined by ``true = boxplus(estimate, dx)``:
    position difference in NED metres at the estimate, velocity and biases additive, and
    ``R_nb_true = Exp(psi) @ R_nb_est``. ``boxminus(x1, x2)`` is the inverse:
    ``boxplus(x2, boxminus(x1, x2)) == x1``.

GNSS error states, optional (``filter.gnss_error_state: gauss_markov``, default off)
    3 more error states after the 15: the GNSS position error b (NED, m), first-order
    Gauss-Markov, with its estimate as 3 more nominal values after the 16 (19 / 18 in
    all); additive in boxplus/boxminus. The fix is antenna position + b + white noise.
    The filters and smoothers carry 18 states; every output (trajectories, CSV columns
    ``gnss_error_*``, summary.json ``gnss_error``) sees the 15 navigation states and b
    apart (:mod:`blends.navigation.gnss_error`).

IMU measurement model
    gyro = w_ib_b + bg + noise, accel = f_ib_b + ba + noise (specific force, FRD).
"""

__version__ = "0.1.0"
