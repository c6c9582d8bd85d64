"""BLENDS samples from the classical chain on a simulated INS flight; labels; outages."""

import numpy as np
import pytest

from blends.config import BlendsConfig, FilterConfig
from blends.data.simulator import consistent_flight
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.network import BlendsModel
from blends.learning.samples import (
    blends_trajectory,
    build_sample,
    label_states,
    random_outages,
    rtk_label_config,
    rtk_label_trajectory,
)
from blends.learning.training import predict
from blends.navigation.state import boxminus
from blends.pipeline import run_classical

CONFIG = FilterConfig(gnss_latency_s=0.0)


@pytest.fixture(scope="module")
def flight_and_result():
    flight = consistent_flight(110.0, CONFIG, 31, motion="mixed")
    outages = [(flight.t0 + 60.0, flight.t0 + 70.0)]
    return flight, run_classical(flight, CONFIG, outages)


def test_untrained_blends_equals_the_tfs_on_an_ins_flight(flight_and_result):
    _, result = flight_and_result
    sample = build_sample(result)
    cfg = BlendsConfig()
    norm = FeatureNormalizer.fit([compute_features(sample, cfg)], cfg.feature_clip)
    model = BlendsModel(cfg, feature_names(cfg.feature_set), norm)
    dx_s, P_s = predict(model, sample)
    blends = blends_trajectory(sample, dx_s, P_s)
    tfs = result.trajectories["tfs"]
    d = boxminus(blends.x, tfs.x)
    assert np.abs(d[:, :6]).max() < 1e-9  # m and m/s
    sigma = np.sqrt(np.einsum("kii->ki", tfs.P))
    # Two float64 paths (torch eigen-floored information, numpy Cholesky) on a diffuse P_b.
    assert np.abs(d / sigma).max() < 1e-8
    scale = sigma[:, :, None] * sigma[:, None, :]
    assert np.abs((blends.P - tfs.P) / scale).max() < 1e-8


def test_sample_context_marks_the_outage(flight_and_result):
    flight, result = flight_and_result
    sample = build_sample(result)
    inside = (sample.t >= flight.t0 + 60.0) & (sample.t < flight.t0 + 70.0)
    assert not np.any(sample.gnss_available[inside])
    assert sample.time_since_fix[inside].max() == pytest.approx(10.0, abs=0.25)
    assert np.all(np.isfinite(sample.gnss_sigma[sample.gnss_available]))


def test_rtk_labels_are_centimetre_close_to_the_truth(flight_and_result):
    flight, result = flight_and_result
    t = result.forward.records.t
    x_rtk, valid_rtk = label_states(flight, t, "rtk_tfs", CONFIG,
                                    rtk_labels=rtk_label_trajectory(flight, CONFIG))
    x_true, valid = label_states(flight, t, "truth", CONFIG)
    m = valid & valid_rtk & (t > flight.t0 + 30.0)
    err = boxminus(x_rtk[m], x_true[m])
    assert np.sqrt(np.mean(err[:, :3] ** 2)) < 0.05
    sample = build_sample(result, x_rtk, valid_rtk)
    assert sample.has_label and len(sample) == np.count_nonzero(valid_rtk)


def test_rtk_labels_keep_every_fix_the_receiver_reports():
    """Float episodes are centimetre steps the receiver announces with their own
    variances, not jumps to withhold (they would be, against the fixed variances)."""
    assert CONFIG.gnss_jumps == "withhold"
    assert rtk_label_config(CONFIG).gnss_jumps == "keep"


def test_random_outages_stay_inside_the_margins_and_do_not_overlap():
    flight = consistent_flight(120.0, CONFIG, 4, motion="hover")
    rng = np.random.default_rng(0)
    for _ in range(20):
        outs = random_outages(flight, 3, 10.0, rng, margin_s=20.0)
        starts = np.array([a for a, _ in outs])
        assert np.all(np.diff(starts) >= 10.0)
        assert outs[0][0] >= flight.t0 + 20.0 and outs[-1][1] <= flight.imu.t[-1] - 20.0
    with pytest.raises(ValueError, match="too short"):
        random_outages(flight, 1, 90.0, rng, margin_s=20.0)
