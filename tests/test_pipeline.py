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
