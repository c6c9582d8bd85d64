"""A small filter scenario run both compiled and as plain numpy (NUMBA_DISABLE_JIT=1).

Run as a script it writes the records to the .npz path given on the command line.
"""

import sys

import numpy as np
from motion import synthesize

from blends.config import FilterConfig
from blends.navigation import earth
from blends.navigation.filters import backward_filter, forward_filter
from blends.navigation.sensors import ImuData, PositionFixes


def noisy_chain(seconds, seed, outages, gnss_error_state="off"):
    """Forward result and backward records on a synthesized flight with MEMS-like noise
    (with ``gnss_error_state`` "gauss_markov": the 18-state filters)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-3e-4, 3e-4, int(seconds * 200))])
    _, gyro, accel, (lat, lon, h, _, _) = synthesize(t)
    gyro = gyro + rng.normal(0, 2e-3, gyro.shape) + 1e-3
    accel = accel + rng.normal(0, 4e-2, accel.shape) + 0.02
    tg = np.arange(0.1, t[-1], 0.2)
    ref = (lat[0], lon[0], h[0])
    ned = np.column_stack([np.interp(tg, t, c) for c in earth.geodetic_to_ned(lat, lon, h, ref).T])
    ned += rng.normal(0, 0.5, ned.shape)
    glat, glon, gh = earth.ned_to_geodetic(ned, ref)
    fixes = PositionFixes(tg, glat, glon, gh, np.full((tg.size, 3), 0.25))
    config = FilterConfig(initial_heading_deg=0.0, static_duration_s=0.5, gnss_latency_s=0.0,
                          lever_arm_m=(0.0, 0.0, 0.0), gnss_error_state=gnss_error_state)
    imu = ImuData(t, gyro, accel)
    fwd = forward_filter(imu, fixes, config, outages=outages)
    return fwd, backward_filter(imu, fwd, config)


def scenario_records(gnss_error_state="off"):
    # The 18-state twin on half the flight: plain Python costs ~2 s per flight second.
    if gnss_error_state == "off":
        fwd, bwd = noisy_chain(12.0, 11, ((5.0, 7.0),))
    else:
        fwd, bwd = noisy_chain(6.0, 11, ((3.0, 4.0),), gnss_error_state)
    return {f"f_{k}": getattr(fwd.records, k) for k in ("x_prior", "x_post", "P_post", "Phi",
                                                         "Qd", "innovation")} | {
        f"b_{k}": getattr(bwd, k) for k in ("x_prior", "dx_prior", "P_prior")}


if __name__ == "__main__":
    np.savez(sys.argv[1], **scenario_records(*sys.argv[2:]))
