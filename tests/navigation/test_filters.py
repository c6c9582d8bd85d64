"""The forward filter on seeded simulations that follow the filter's own noise model."""

import dataclasses

import numpy as np
import pytest
from motion import truth_states
from scipy.stats import chi2

from blends.config import FilterConfig
from blends.data.simulator import consistent_flight
from blends.navigation import earth
from blends.navigation.alignment import align
from blends.navigation.filters import (
    forward_filter,
    prepare_fixes,
    record_epochs,
    short_run_start,
)
from blends.navigation.state import boxminus, boxplus

# The consistent flights have no latency; their lever arm is the filter's own.
CONFIG = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=0.5, gnss_sigma_vertical_m=1.0,
                      gnss_latency_s=0.0)
N_RUNS = 6
DURATION = 150.0
OUTAGE = (80.0, 90.0)  # seconds after the first IMU sample
SETTLE = 30.0  # alignment transient excluded from the consistency figures


@pytest.fixture(scope="module")
def monte_carlo():
    runs = []
    for seed in range(N_RUNS):
        flight = consistent_flight(DURATION, CONFIG, seed + 100, motion="mixed")
        t0 = flight.t0
        res = forward_filter(flight.imu, flight.gnss, CONFIG,
                             outages=((t0 + OUTAGE[0], t0 + OUTAGE[1]),))
        r = res.records
        err = boxminus(truth_states(flight, r.t), boxplus(r.x_post, r.dx_post))
        runs.append((flight, res, err))
    return runs


def test_mean_nees_of_the_15_states_in_the_chi_square_band(monte_carlo):
    means = []
    for flight, res, err in monte_carlo:
        r = res.records
        m = r.t > flight.t0 + SETTLE
        means.append(np.mean(np.einsum("ki,kij,kj->k", err[m], np.linalg.inv(r.P_post[m]),
                                       err[m])))
    # Each run's time average is at least as concentrated as one chi2(15) draw.
    lo, hi = chi2.ppf([0.025, 0.975], 15 * N_RUNS) / N_RUNS
    assert lo < np.mean(means) < hi, means


def test_normalized_innovations_and_error_over_sigma_about_one(monte_carlo):
    nis, ratio = [], []
    for flight, res, err in monte_carlo:
        r = res.records
        used = r.has_fix & ~r.rejected & (r.t > flight.t0 + SETTLE)
        nis.append(np.einsum("ki,kij,kj->k", r.innovation[used], np.linalg.inv(r.S[used]),
                             r.innovation[used]) / 3.0)
        m = r.t > flight.t0 + SETTLE
        ratio.append(err[m, :3] / np.sqrt(np.einsum("kii->ki", r.P_post[m])[:, :3]))
        assert r.n_rejected <= 0.01 * np.count_nonzero(r.has_fix)
    assert np.sqrt(np.mean(np.concatenate(nis))) == pytest.approx(1.0, abs=0.1)
    assert np.sqrt(np.mean(np.concatenate(ratio) ** 2)) == pytest.approx(1.0, abs=0.25)


def test_bias_estimates_within_three_sigma_at_the_end(monte_carlo):
    z = np.concatenate([np.abs(err[-1, 9:]) / np.sqrt(np.diag(res.records.P_post[-1])[9:])
                        for _, res, err in monte_carlo])
    assert np.mean(z < 3.0) >= 0.95, z


def test_outage_error_grows_and_is_pulled_back(monte_carlo):
    before, end, after, sig_end, sig_before = [], [], [], [], []
    for flight, res, err in monte_carlo:
        t = res.records.t - flight.t0
        horiz = np.hypot(err[:, 0], err[:, 1])
        sig_h = np.sqrt(res.records.P_post[:, 0, 0] + res.records.P_post[:, 1, 1])
        i_before = np.searchsorted(t, OUTAGE[0]) - 1
        i_end = np.searchsorted(t, OUTAGE[1]) - 1
        i_after = np.searchsorted(t, OUTAGE[1] + 3.0)
        before.append(horiz[i_before - 10:i_before + 1])
        end.append(horiz[i_end])
        after.append(horiz[i_after])
        sig_before.append(sig_h[i_before])
        sig_end.append(sig_h[i_end])
        inside = (t >= OUTAGE[0]) & (t < OUTAGE[1])
        assert not np.any(res.records.has_fix[inside])
        assert np.all(np.diff(sig_h[inside]) > 0)  # uncertainty grows without fixes
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    assert rms(end) > 1.5 * rms(before)
    assert np.mean(sig_end) > 1.5 * np.mean(sig_before)
    assert rms(after) < 0.5 * rms(end)  # pulled back within 3 s of the first fix


def test_epochs_cover_gaps_at_the_record_interval():
    fix_t = np.r_[np.arange(0.2, 10.0, 0.2), np.arange(20.0, 30.0, 0.2)]
    epochs = record_epochs(fix_t, 0.0, 30.0, 0.2)
    gap = epochs[(epochs > 10.0) & (epochs < 20.0)]
    np.testing.assert_allclose(np.diff(gap), 0.2, atol=1e-9)
    assert np.all(np.isin(fix_t, epochs))


def test_latency_and_outages_in_fix_preparation():
    flight = consistent_flight(40.0, CONFIG, 3, motion="hover")
    cfg = FilterConfig(gnss_latency_s=0.1)
    fixes = prepare_fixes(flight.gnss, cfg, ((flight.t0 + 10.0, flight.t0 + 15.0),))
    shifted = flight.gnss.t - 0.1
    assert fixes.n_withheld == np.count_nonzero((shifted >= flight.t0 + 10.0)
                                                & (shifted < flight.t0 + 15.0))
    assert np.all(np.isin(fixes.t, shifted))


@pytest.mark.parametrize("yaw_deg", [-170.0, -90.0, 0.0, 45.0, 135.0])
def test_heading_alignment_from_motion_at_any_true_heading(yaw_deg):
    flight = consistent_flight(90.0, CONFIG, 7, motion="figure8", initial_yaw_deg=yaw_deg)
    fixes = prepare_fixes(flight.gnss, CONFIG)
    from blends.navigation.sensors import PositionFixes

    a = align(flight.imu, PositionFixes(fixes.t, fixes.lat, fixes.lon, fixes.alt,
                                        fixes.var_ned), CONFIG)
    assert a.heading_source == "motion"
    q_true = flight.truth.q_nb[0]
    x_true = a.x0.copy()
    x_true[6:10] = q_true
    psi = boxminus(x_true, a.x0)[6:9]
    assert abs(np.degrees(psi[2])) < 2.0 * np.degrees(a.sigma0[8])
    assert np.degrees(np.hypot(psi[0], psi[1])) < 2.0


def test_the_pad_is_as_uncertain_as_the_fixes_it_is_averaged_from():
    """A receiver's first fixes after a cold start claim 20 m, or wander while the vehicle
    stands still: the initial position sigma says so (the configured 3 m would be a
    claim the fixes do not support)."""
    from blends.data import faults
    from blends.navigation.sensors import PositionFixes

    reported = dataclasses.replace(CONFIG, gnss_noise="reported", gnss_reported_scale=1.0,
                                   gnss_sigma_floor_m=0.0)
    flight = consistent_flight(60.0, CONFIG, 7, motion="figure8")

    def pad_alignment(f, config):
        fixes = prepare_fixes(f.gnss, config)
        a = align(f.imu, PositionFixes(fixes.t, fixes.lat, fixes.lon, fixes.alt,
                                       fixes.var_ned), config)
        error = np.linalg.norm(earth.geodetic_to_ned(*a.x0[:3], flight.ref)
                               - flight.truth.p_ned[0], axis=-1)
        return float(error), float(np.linalg.norm(a.sigma0[:3]))

    # Claimed: 20 m decaying over 30 s.
    error, sigma = pad_alignment(faults.gnss_cold_start(
        flight, 20.0, np.random.default_rng(1), decay_s=30.0), reported)
    assert sigma > 15.0 and error < 3.0 * sigma
    # Unclaimed, but the fixes jump 6 m to and fro while the vehicle stands on the pad.
    g = flight.gnss
    ned = earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref)
    ned[g.t - flight.t0 < 3.0, 0] += 6.0 * (-1.0) ** np.arange(np.sum(g.t - flight.t0 < 3.0))
    jumpy = dataclasses.replace(flight, gnss=PositionFixes(
        g.t, *earth.ned_to_geodetic(ned, flight.ref), g.var_ned))
    _, sigma = pad_alignment(jumpy, CONFIG)
    assert sigma > np.sqrt(3.0) * 3.0
    _, sigma = pad_alignment(flight, CONFIG)
    assert sigma == pytest.approx(np.sqrt(3.0) * CONFIG.initial_sigma_position_m)


@pytest.mark.parametrize("yaw_deg", [-120.0, 30.0, 160.0])
def test_filter_bank_picks_a_heading_near_the_truth(yaw_deg):
    # Straight legs with a rotating yaw give the closed-form fit nothing; the bank must.
    flight = consistent_flight(100.0, CONFIG, 21, motion="lawnmower", initial_yaw_deg=yaw_deg)
    res = forward_filter(flight.imu, flight.gnss, CONFIG)
    x_true = res.alignment.x0.copy()
    x_true[6:10] = flight.truth.q_nb[0]
    psi = boxminus(x_true, res.alignment.x0)[6:9]
    assert abs(np.degrees(psi[2])) < 20.0
    assert res.alignment.heading_source in ("motion", "bank")


def test_adaptive_gnss_noise_raises_the_variances_of_noisier_fixes_only():
    """Fixes 1.8x noisier than the configuration states: after the alignment, covariance
    matching raises their variances towards the true ones (never below the stated ones)
    and the NIS comes down; on a flight whose fixes are as stated, nothing changes."""
    import dataclasses

    adaptive = dataclasses.replace(CONFIG, adaptive_gnss_noise=True)
    stated = np.array([0.5, 0.5, 1.0])
    noisy = consistent_flight(90.0, CONFIG, 5, motion="figure8", gnss_sigma_m=1.8 * stated)
    plain = forward_filter(noisy.imu, noisy.gnss, CONFIG)
    res = forward_filter(noisy.imu, noisy.gnss, adaptive)
    after = res.fixes.t > res.alignment.t_aligned
    assert res.quality()["gnss_noise_adapted"]["fixes_raised"] > 0.8 * np.count_nonzero(after)
    sigma = np.sqrt(np.median(res.fixes.var_ned[after], axis=0))
    assert np.all(sigma > 1.4 * stated) and np.all(sigma < 2.5 * stated)
    assert np.all(res.fixes.var_ned >= plain.fixes.var_ned)
    # The quality object's NIS mean is per degree of freedom (1 when consistent).
    assert plain.quality()["nis"]["mean"] > 2.5 and res.quality()["nis"]["mean"] < 2.0
    consistent = consistent_flight(60.0, CONFIG, 5, motion="figure8")
    base = forward_filter(consistent.imu, consistent.gnss, CONFIG)
    same = forward_filter(consistent.imu, consistent.gnss, adaptive)
    assert same.quality()["gnss_noise_adapted"]["fixes_raised"] == 0
    np.testing.assert_array_equal(same.fixes.var_ned, base.fixes.var_ned)
    np.testing.assert_array_equal(same.records.x_post, base.records.x_post)


@pytest.fixture(scope="module")
def long_wait():
    """A log that starts two minutes before take-off, the vehicle still on its pad."""
    return consistent_flight(200.0, CONFIG, 5, motion="lawnmower", initial_yaw_deg=70.0,
                             static_s=120.0)


def _turned_on_pad(flight, t_from, t_to, rate_deg_s):
    """The flight's IMU with a steady yaw rate added over [t_from, t_to): a slow turn
    every 2 s window of which still passes for rest."""
    gyro = flight.imu.gyro.copy()
    gyro[(flight.imu.t >= t_from) & (flight.imu.t < t_to), 2] += np.radians(rate_deg_s)
    return dataclasses.replace(flight.imu, gyro=gyro)


def test_heading_bank_skips_a_long_wait_on_the_pad_and_still_finds_the_heading(long_wait):
    res = forward_filter(long_wait.imu, long_wait.gnss, CONFIG)
    al = res.alignment
    start = short_run_start(long_wait.imu, al, CONFIG)
    # The IMU rests until the motors spin up just after 120 s: the runs start 10 s before.
    assert 105.0 < start < 120.0
    x_true = al.x0.copy()
    x_true[6:10] = long_wait.truth.q_nb[0]
    assert abs(np.degrees(boxminus(x_true, al.x0)[8])) < 20.0
    assert al.heading_resolved


def test_heading_bank_keeps_the_whole_wait_when_the_vehicle_turned_on_the_pad(long_wait):
    al = forward_filter(long_wait.imu, long_wait.gnss, CONFIG).alignment
    # 15 degrees over 30 s, at 0.5 deg/s: below the rest test's rate floor.
    turned = _turned_on_pad(long_wait, 40.0, 70.0, 0.5)
    assert short_run_start(turned, al, CONFIG) == al.t0
    # A turn of a third of a degree is noise: the runs still skip the wait.
    assert short_run_start(_turned_on_pad(long_wait, 40.0, 70.0, 0.01), al, CONFIG) > 100.0
