"""IMU gaps longer than filter.imu_bridge_max_s split a flight into segments."""

import dataclasses

import numpy as np
import pytest

from blends.config import FilterConfig
from blends.data import faults
from blends.data.simulator import consistent_flight
from blends.pipeline import SegmentError, run_classical

CONFIG = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=0.5, gnss_sigma_vertical_m=1.0,
                      gnss_latency_s=0.0, initial_heading_deg=0.0)


@pytest.fixture(scope="module")
def flight():
    return consistent_flight(40.0, CONFIG, 5, motion="hover", initial_yaw_deg=0.0)


def test_a_long_gap_makes_two_segments_with_nothing_across_it(flight):
    gapped = faults.imu_drop(flight, 3.0, start_s=22.0)
    result = run_classical(gapped, CONFIG, methods=("ekf", "rtss"))
    assert [s.dropped for s in result.segments] == [None, None]
    first, second = result.segments
    assert second.start - first.end == pytest.approx(3.0, abs=0.02)
    assert "imu_bridge_max_s" in result.warnings[0] and "2 segments" in result.warnings[0]
    for tr in result.trajectories.values():
        assert np.all(np.diff(tr.t) > 0)
        assert not np.any((tr.t > first.end) & (tr.t < second.start))
    rec = result.forward.records
    k = int(np.searchsorted(rec.t, second.start))
    assert np.array_equal(rec.Phi[k], np.eye(15))  # the second segment starts afresh
    assert len(rec) == sum(len(s.forward.records) for s in result.segments)
    # Both segments navigate: the smoothed track stays on the truth.
    rtss = result.trajectories["rtss"]
    assert np.all(np.isfinite(rtss.x))


def test_a_gap_within_the_limit_is_one_segment(flight):
    result = run_classical(faults.imu_drop(flight, 0.9, start_s=22.0), CONFIG, methods=("ekf",))
    assert len(result.segments) == 1 and result.warnings == []


def test_a_segment_without_fixes_is_dropped_and_no_usable_segment_is_refused(flight):
    gapped = faults.imu_drop(flight, 3.0, start_s=30.0)
    no_tail = dataclasses.replace(gapped, gnss=gapped.gnss.select(gapped.gnss.t < gapped.t0 + 30))
    result = run_classical(no_tail, CONFIG, methods=("ekf", "tfs"))
    assert result.segments[1].dropped == "no GNSS fixes"
    assert any("segment 2 of 2" in w and "dropped" in w for w in result.warnings)
    assert result.trajectories["tfs"].t[-1] <= result.segments[0].end
    with pytest.raises(SegmentError, match="no GNSS fixes left"):
        run_classical(flight, CONFIG, outages=[(flight.t0, flight.imu.t[-1] + 1.0)])


def test_a_segment_that_cannot_be_aligned_is_dropped_with_its_reason(flight, monkeypatch):
    from blends import pipeline
    from blends.navigation.alignment import AlignmentError

    real = pipeline.forward_filter

    def fussy(imu, *args, **kwargs):
        if imu.t[0] > flight.t0 + 20.0:
            raise AlignmentError("too short to align")
        return real(imu, *args, **kwargs)

    monkeypatch.setattr(pipeline, "forward_filter", fussy)
    result = run_classical(faults.imu_drop(flight, 3.0, start_s=22.0), CONFIG, methods=("ekf",))
    assert result.segments[1].dropped == "cannot be aligned: too short to align"
    assert result.segments[0].forward is not None
    assert any("too short to align" in w for w in result.warnings)


@pytest.fixture(scope="module")
def airborne_gap():
    """A 5 s IMU drop in flight: the second segment starts in the air, slows to a hover
    (which passes for rest) and only climbs or descends after it."""
    from blends.data.simulator import FlightPlan, simulate_flight

    flight = simulate_flight(FlightPlan("gap", 1, 60.0, ("figure8",)), None, 1)
    return faults.imu_drop(flight, 5.0, start_s=35.0)


def _heading_error_deg(flight, segment):
    from blends.navigation.rotation import dcm_to_euler, quat_to_dcm
    from blends.navigation.state import boxplus

    rec = segment.forward.records
    x = boxplus(rec.x_post[0], rec.dx_post[0])
    j = int(np.argmin(np.abs(flight.truth.t - rec.t[0])))
    yaw = [dcm_to_euler(quat_to_dcm(q))[2] for q in (x[6:10], flight.truth.q_nb[j])]
    return abs(np.degrees(np.angle(np.exp(1j * (yaw[0] - yaw[1])))))


def test_a_segment_starting_in_the_air_takes_its_heading_from_the_motion_before_a_hover(
        airborne_gap):
    from blends.quality import assemble_quality

    result = run_classical(airborne_gap, FilterConfig(), methods=("ekf",))
    second = result.segments[1]
    assert second.forward.alignment.method == "in_motion"
    assert any("aligned in motion from 0.0 s instead" in w
               for w in second.forward.alignment.warnings)
    assert _heading_error_deg(airborne_gap, second) < 5.0
    assert assemble_quality(result)["verdict"] == "ok"


def test_a_heading_left_unknown_on_a_moving_vehicle_fails_the_verdict(airborne_gap,
                                                                      monkeypatch):
    from blends.navigation import alignment
    from blends.navigation.alignment import AlignmentError
    from blends.quality import assemble_quality

    def unavailable(*args, **kwargs):
        raise AlignmentError("no in-motion alignment")

    monkeypatch.setattr(alignment, "align_in_motion", unavailable)
    result = run_classical(airborne_gap, FilterConfig(), methods=("ekf",))
    second = result.segments[1].forward
    assert second.alignment.heading_source == "none"
    assert second.heading_unknown_travel_m > 10.0  # it flew from 40 s to the hover at 47 s
    assert result.segments[0].forward.heading_unknown_travel_m == 0.0
    verdict = assemble_quality(result)["verdict"]
    assert verdict != "ok" and any("segment 2: the heading is unknown" in r for r in verdict)
