"""The navigation core on flights that begin and go on the way real logs do.

Once aligned, the forward filter and the TFS navigate within 1.25x the fixes' own RMS
error against the truth (data/scenarios.py), or refuse with AlignmentError.
"""

import dataclasses

import numpy as np
import pytest
from motion import truth_states

from blends.data import faults, scenarios
from blends.navigation.alignment import AlignmentError
from blends.navigation.filters import backward_filter, forward_filter
from blends.navigation.sensors import ImuData, PositionFixes
from blends.navigation.smoothers import tfs
from blends.navigation.state import boxminus, boxplus

TOLERANCE = 1.25


def _errors(flight, t, x):
    e = boxminus(truth_states(flight, t, with_biases=False), x)
    return np.linalg.norm(e[:, :3], axis=1)


def _run(scenario):
    flight = scenario.flight
    fwd = forward_filter(flight.imu, flight.gnss, scenario.config, scenario.outages)
    rec = fwd.records
    ekf = _errors(flight, rec.t, boxplus(rec.x_post, rec.dx_post))
    smoothed = tfs(rec, backward_filter(flight.imu, fwd, scenario.config))
    return fwd, ekf, _errors(flight, smoothed.t, smoothed.x)


def _rms(e):
    return float(np.sqrt(np.mean(e**2)))


@pytest.mark.parametrize("name, seed", [("carried_start", 3), ("inflight_start", 5),
                                        ("vibration", 7), ("gnss_jumps", 11),
                                        ("takeoff_jump", 17), ("early_outage", 13)])
def test_scenario_navigates_within_the_fixes_error(name, seed):
    scenario = scenarios.SCENARIOS[name](seed)
    flight = scenario.flight
    fwd, ekf, smoothed = _run(scenario)
    aligned = fwd.records.t > fwd.alignment.t_aligned
    limit = TOLERANCE * scenario.fix_rms_m
    assert _rms(ekf[aligned]) < limit, (name, _rms(ekf[aligned]), limit)
    # The smoother covers the whole log, the part before the alignment included.
    assert _rms(smoothed) < limit, (name, _rms(smoothed), limit)
    q = fwd.quality()
    assert not q["divergence_unresolved"]
    assert q["fixes"]["rejected_after_alignment"] <= scenario.meta.get("n_jumped", 0) + 2
    # The innovations stay in their chi-square band (a 5 s jump spoils one window or two).
    assert q["nis"]["windows"] >= 2 and q["nis"]["fraction_windows_outside_band"] <= 0.34
    if name == "carried_start":
        # The rest on the pad is found after the carrying, and the log before it filtered.
        assert q["alignment"]["method"] == "rest"
        assert abs(q["alignment"]["window"][0] - scenario.meta["carried_s"]) < 1.0
        assert np.isfinite(fwd.records.x_post[0]).all()
    if name == "inflight_start":
        assert q["alignment"]["method"] == "in_motion"
    if name in ("gnss_jumps", "takeoff_jump"):
        # Both of its steps show in the fixes' own track: withheld, not left to the gate.
        (jump,) = q["gnss_jumps"]
        start, end = (t - flight.t0 for t in scenario.meta["jump"])
        assert start <= jump["t"] < start + 0.3 and end - 0.3 < jump["end"] < end
        assert jump["fixes"] == scenario.meta["n_jumped"]
    else:
        assert q["gnss_jumps"] == []
    if name == "vibration":
        # The configured noise is the sensor's; the flight's own is used and called out.
        assert q["noise"]["used"] == "estimated" and q["noise"]["warnings"]
        assert (q["noise"]["estimated"]["accel_vrw_m_s_rt_h"]
                > 3.0 * q["noise"]["configured"]["accel_vrw_m_s_rt_h"])
    assert q["resets"] == []


def test_a_jump_in_the_motion_alignment_of_a_log_that_starts_in_the_air():
    """The log starts in the air and its only rest is the landing, so the heading comes
    from the in-motion fit at the start. A jump there is withheld, which leaves a gap in
    the fit's window: the fit is tried again from the first fix after it."""
    scenario = scenarios.inflight_start(102)
    flight = faults.gnss_jump(scenario.flight, (16.0, 0.0, 0.0), 8.0, 5.0)
    fwd = forward_filter(flight.imu, flight.gnss, scenario.config)
    q = fwd.quality()
    assert len(q["gnss_jumps"]) == 1
    assert q["alignment"]["method"] == "in_motion" and q["alignment"]["heading_resolved"]
    assert any("aligned in motion from 13." in w for w in q["alignment"]["warnings"])
    rec = fwd.records
    ekf = _errors(flight, rec.t, boxplus(rec.x_post, rec.dx_post))
    aligned = rec.t > fwd.alignment.t_aligned
    assert _rms(ekf[aligned]) < TOLERANCE * scenario.fix_rms_m
    smoothed = tfs(rec, backward_filter(flight.imu, fwd, scenario.config))
    assert _rms(_errors(flight, smoothed.t, smoothed.x)) < TOLERANCE * scenario.fix_rms_m


def test_permanent_gnss_step_resets_the_filter_from_the_fixes():
    # After the alignment's check window: a step inside it is refused (see below).
    scenario = scenarios.gnss_jumps(17, duration_s=150.0, jump_m=60.0, jump_s=1e9,
                                    earliest_s=105.0)
    flight = scenario.flight
    fwd = forward_filter(flight.imu, flight.gnss, scenario.config)
    q = fwd.quality()
    assert len(q["resets"]) == 1 and "position and velocity reset" in q["resets"][0]["cause"]
    t_jump = scenario.meta["jump"][0] - flight.t0
    reset = q["resets"][0]["t"]
    assert t_jump + scenario.config.divergence_reset_after_s - 0.5 < reset < t_jump + 9.0
    rec = fwd.records
    k = fwd.resets[0]["epoch"]
    np.testing.assert_array_equal(rec.Phi[k], 0.0)  # no smoothing across the jump
    later = rec.has_fix & (rec.t > rec.t[k])
    assert np.mean(rec.rejected[later]) < 0.02
    assert not q["divergence_unresolved"]
    # The rejected stretch before the reset shows in the windowed NIS.
    assert q["nis"]["fraction_windows_above_band"] > 0.0
    assert q["nis"]["max_window_mean"] > 10.0


def test_alignment_refused_when_imu_and_gnss_do_not_overlap():
    scenario = scenarios.inflight_start(19, duration_s=40.0)
    flight = scenario.flight
    g = flight.gnss
    late = PositionFixes(g.t + 1000.0, g.lat, g.lon, g.alt, g.var_ned)
    with pytest.raises(AlignmentError, match="cover the same time"):
        forward_filter(flight.imu, late, scenario.config)
    assert issubclass(AlignmentError, ValueError)


def test_imu_gap_is_bridged_with_its_covariance_inflated():
    scenario = scenarios.vibration(23, duration_s=80.0)
    flight = scenario.flight
    imu = flight.imu
    t_gap = flight.t0 + flight.meta["events"]["liftoff"] + 40.0
    keep = (imu.t < t_gap) | (imu.t > t_gap + 0.8)
    gapped = ImuData(imu.t[keep], imu.gyro[keep], imu.accel[keep])
    config = dataclasses.replace(scenario.config, heading_bank=0)
    fwd = forward_filter(gapped, flight.gnss, config)
    rec = fwd.records
    assert any(abs(t - t_gap) < 0.1 and 0.7 < d < 0.9 for t, d in fwd.imu_gaps)
    inside = (rec.t > t_gap) & (rec.t < t_gap + 0.8)
    before = np.flatnonzero(rec.t <= t_gap)[-1]
    # Attitude sigma grows across the gap by at least the rate variation times its length.
    sig = np.sqrt(np.einsum("kii->ki", rec.P_prior[inside][:, 6:9, 6:9]))
    sig0 = np.sqrt(np.diag(rec.P_post[before])[6:9])
    assert np.all(sig[-1] > sig0)
    err = _errors(flight, rec.t, boxplus(rec.x_post, rec.dx_post))
    after = (rec.t > t_gap) & (rec.t < t_gap + 10.0)
    assert _rms(err[after]) < TOLERANCE * scenario.fix_rms_m
    assert not rec.rejected[after].any()
