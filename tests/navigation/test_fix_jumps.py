"""Jumps of the GNSS fixes, found from their own track (navigation/fix_jumps.py)."""

import numpy as np
import pytest

from blends.data import scenarios
from blends.navigation import fix_jumps
from blends.navigation.fix_jumps import find_jumps, fix_steps, window_fits_into
from blends.navigation.sensors import PositionFixes

SIGMA = np.array([1.0, 1.0, 2.0])  # reported per-axis sigma of the synthetic fixes [m]


def _track(seed, duration_s=120.0, rate_hz=5.0, speed=6.0, radius=25.0, tau_s=0.0,
           sigma=SIGMA):
    """Fixes of a circle flown at ``speed`` (1.4 m/s^2 of turn at the defaults), with white
    noise of ``sigma``, or a first-order Gauss-Markov noise of the same sigma and time
    constant ``tau_s``; the variances reported are SIGMA's."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    w = speed / radius
    truth = np.column_stack([radius * np.sin(w * t), radius * (1 - np.cos(w * t)), -5.0 + 0 * t])
    noise = rng.normal(size=truth.shape) * sigma
    if tau_s > 0.0:
        a = np.exp(-np.diff(t, prepend=t[0]) / tau_s)
        for k in range(1, t.size):
            noise[k] = a[k] * noise[k - 1] + np.sqrt(1.0 - a[k] ** 2) * noise[k]
    return t, truth + noise, np.tile(SIGMA**2, (t.size, 1))


def _jumped(t, ned, start, length, offset):
    out = ned.copy()
    inside = (t >= start) & (t < start + length)
    out[inside] += offset
    return out, inside


@pytest.mark.parametrize("seed", range(4))
def test_a_jump_is_found_at_its_own_fixes_with_its_offset(seed):
    t, ned, var = _track(seed)
    offset = np.array([9.0, -5.0, 0.0])  # 10.3 m, about 10 sigma
    jumped, inside = _jumped(t, ned, 50.1, 8.0, offset)
    (jump,) = find_jumps(t, jumped, var)
    assert (jump.first, jump.stop) == (np.flatnonzero(inside)[0], np.flatnonzero(inside)[-1] + 1)
    assert jump.fixes == inside.sum()
    # The offset is the mean of the two steps: within 4 of its sigmas on every axis.
    _, step_var, _ = fix_steps(t, jumped)
    sigma = 0.5 * np.sqrt(step_var[jump.first] + step_var[jump.stop])
    assert np.all(np.abs(jump.offset_ned_m - offset) < 4.0 * sigma)


@pytest.mark.parametrize("rate_hz", [1.0, 2.0, 10.0])
def test_jumps_are_found_at_any_rate_and_apart(rate_hz):
    """At 1 and 2 Hz the fits' window grows to hold MIN_FIT_FIXES + 1 fix intervals."""
    t, ned, var = _track(5, rate_hz=rate_hz, duration_s=150.0)
    assert fix_jumps.step_window(t) == max(2.0, 7.0 / rate_hz)
    first, a = _jumped(t, ned, 20.0, 15.0, np.array([0.0, 15.0, 0.0]))
    both, b = _jumped(t, first, 70.0, 30.0, np.array([-20.0, 0.0, 3.0]))
    assert find_jumps(t, ned, var) == []
    found = find_jumps(t, both, var)
    assert [(j.first, j.stop) for j in found] == [
        (np.flatnonzero(m)[0], np.flatnonzero(m)[-1] + 1) for m in (a, b)]


@pytest.mark.parametrize("tau_s", [0.0, 5.0, 60.0])
def test_no_jump_is_found_on_clean_tracks(tau_s):
    """White or time-correlated noise, gentle or hard turns (6 m/s at 25 m: 1.4 m/s^2;
    12 m/s at 8 m: 18 m/s^2), at 5 and 1 Hz: 40 flights of two minutes each."""
    for seed in range(10):
        for speed, radius in ((6.0, 25.0), (12.0, 8.0)):
            for rate_hz in (5.0, 1.0):
                t, ned, var = _track(100 + seed, speed=speed, radius=radius, tau_s=tau_s,
                                     rate_hz=rate_hz)
                assert find_jumps(t, ned, var) == [], (seed, speed, tau_s, rate_hz)


def test_what_is_not_a_jump_of_the_fixes_is_left_to_the_filters():
    t, ned, var = _track(7)
    # A step that never comes back: the fixes alone cannot tell it from motion.
    step, _ = _jumped(t, ned, 60.0, 1e9, np.array([15.0, 0.0, 0.0]))
    assert find_jumps(t, step, var) == []
    # Shorter than the fits' window: both steps fall into one fit.
    short, _ = _jumped(t, ned, 60.0, 1.0, np.array([15.0, 0.0, 0.0]))
    assert find_jumps(t, short, var) == []
    # Clear in a track of 10 cm noise (a 2 m step is 20 of its sigmas), but within the
    # metre the receiver reports: left to the gate. Reported as 10 cm, it is a jump.
    t, quiet, _ = _track(8, sigma=SIGMA / 10.0)
    small, _ = _jumped(t, quiet, 60.0, 8.0, np.array([2.0, 0.0, 0.0]))
    assert find_jumps(t, small, var) == []
    assert len(find_jumps(t, small, var / 100.0)) == 1


def test_a_step_shows_in_its_own_fixes_and_not_beside_it():
    t, ned, var = _track(9)
    jumped, inside = _jumped(t, ned, 60.1, 10.0, np.array([0.0, 12.0, 0.0]))
    step, step_var, chi = fix_steps(t, jumped)
    k = np.flatnonzero(inside)[0]
    assert np.isnan(chi[0]) and np.isnan(chi[:5]).all()  # too few fixes before
    assert np.argmax(np.nan_to_num(chi)) in (k, np.flatnonzero(inside)[-1] + 1)
    np.testing.assert_allclose(step[k], [0.0, 12.0, 0.0], atol=3.0 * np.sqrt(step_var[k]).max())


def test_window_fits_equal_least_squares_and_their_plain_python_twin():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 10.0, 40))
    y = rng.normal(size=(40, 3)) * 5.0 + 1000.0
    lo, hi = np.array([0, 5, 30, 12]), np.array([12, 20, 35, 40])
    t_mid = np.array([5.0, 3.0, 8.5, 9.9])
    out = [np.empty((4, 3, 3)), np.empty((4, 3)), np.empty((4, 3))]
    assert window_fits_into(t, y, lo, hi, t_mid, *out) == 3  # 5 fixes in the third: none
    twin = [np.empty((4, 3, 3)), np.empty((4, 3)), np.empty((4, 3))]
    window_fits_into.py_func(t, y, lo, hi, t_mid, *twin)
    for a, b in zip(out, twin, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    for w in (0, 1, 3):
        tau = t[lo[w]:hi[w]] - t_mid[w]
        a = np.column_stack([np.ones_like(tau), tau, tau**2])
        coef, sse, *_ = np.linalg.lstsq(a, y[lo[w]:hi[w]], rcond=None)
        np.testing.assert_allclose(out[0][w], coef, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(out[1][w], np.diag(np.linalg.inv(a.T @ a)), rtol=1e-9)
        np.testing.assert_allclose(out[2][w], sse, rtol=1e-6, atol=1e-9)
    assert np.isnan(out[1][2]).all() and np.isnan(out[0][2]).all()


def test_jumped_fixes_work_on_geodetic_fixes_and_empty_ones():
    sc = scenarios.takeoff_jump(4)
    g = sc.flight.gnss
    mask, jumps = fix_jumps.jumped_fixes(g.t, g.lat, g.lon, g.alt, g.var_ned)
    assert len(jumps) == 1 and mask.sum() == sc.meta["n_jumped"]
    assert np.linalg.norm(jumps[0].offset_ned_m[:2] - sc.meta["offset_m"][:2]) < 2.0
    empty = PositionFixes(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
    mask, jumps = fix_jumps.jumped_fixes(empty.t, empty.lat, empty.lon, empty.alt, empty.var_ned)
    assert mask.size == 0 and jumps == []
