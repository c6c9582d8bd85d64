"""Plausibility checks of a Flight's sensor data, before anything is navigated.

Every check works on the Flight alone (any source format) and none assumes that the log
starts at rest: they use robust statistics over the whole flight. Each finding names the
file the data came from, says what looks wrong and what was expected.

* IMU (and GNSS) time units: the median sample interval of a log in seconds.
* The IMU and GNSS time spans overlap.
* Specific force: averaged over one-second windows, its median magnitude is local gravity
  for any vehicle that does not accelerate for most of its flight (catches g and mg);
  its median direction is along -z of an FRD body flown the right way up (catches a
  flipped z axis).
* Angular rate: one-second averages above two revolutions per second for more than 1 %
  of the flight are no vehicle's motion (catches deg/s).
* The GNSS track against the IMU: the angle through which the specific force turns
  between two times a few seconds apart is seen by the GNSS (acceleration minus gravity
  in NED) and by the IMU (body specific force carried by the gyro-integrated rotation);
  the two agree on one clock and one vehicle. This needs no attitude, so it holds from
  any start. It catches gyro scale errors, a GNSS clock offset (and estimates it: on a
  gentle flight the offset may pass at lag 0 and is then found by the lag that fits
  markedly better) and a fixes file of another flight. The raw gyro carries its turn-on
  bias into the comparison, so a failed one is tried again once the flight is navigated,
  on readings corrected by the filter's bias estimates (:func:`recheck_track`).
* The GNSS track near the run's reference point (and near the RTK track where there is
  one); the loader's own ENU mismatch figure is shown beside it.

Findings are ``fatal`` where the data cannot be navigated (wrong units, no overlap,
another place): the caller refuses the flight. A failed track comparison is fatal only
when reading the rates as deg/s makes it pass (the cause is then known); otherwise it
becomes a reason of the result's verdict. Pairs whose span holds an IMU gap are left
out of it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blends.config import G0
from blends.data.flight import Flight
from blends.navigation import earth
from blends.navigation.fix_jumps import window_fits
from blends.navigation.mechanization import chain_midpoints
from blends.navigation.rotation import quat_from_rotvec, quat_to_dcm
from blends.navigation.sensors import ImuData

# Sample intervals a log in seconds can have: IMU 10 Hz to 10 kHz, GNSS 100 Hz to 1/min.
IMU_INTERVAL_S = (1e-4, 0.1)
GNSS_INTERVAL_S = (1e-2, 60.0)
TIME_UNITS = (("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9))
# A vehicle's one-second mean specific force stays within 25 % of gravity for most of a
# flight: more would be a sustained quarter-g acceleration.
GRAVITY_TOLERANCE = 0.25
ACCEL_UNITS = (("g", G0), ("mg", G0 / 1000.0))
MAX_MEAN_RATE_RAD_S = 4.0 * math.pi  # two revolutions per second, held for a second
MAX_RATE_FRACTION = 0.01
MAX_REFERENCE_DISTANCE_M = 50e3
MAX_GNSS_RTK_DISTANCE_M = 100.0
# Track comparison: angles between specific-force directions PAIR_S apart, each a mean
# over SMOOTH_S, on a grid of GRID_S; the IMU attitude integrated in blocks of BLOCK_S.
SMOOTH_S = 3.0
PAIR_S = 4.0
BLOCK_S = 0.1
MAX_LAG_S = 10.0
IMU_GAP_FACTOR = 5.0  # an IMU interval this many times the median one is a gap


@dataclasses.dataclass(frozen=True)
class Finding:
    check: str
    file: str
    message: str
    fatal: bool
    value: float | None = None

    def __str__(self) -> str:
        return f"{self.file}: {self.message}"


class PlausibilityError(ValueError):
    """Input data that cannot be navigated; ``findings`` says why, file by file."""

    def __init__(self, findings: list[Finding]):
        self.findings = findings
        super().__init__("\n".join(str(f) for f in findings))


def source_file(flight: Flight, stream: str) -> str:
    """The file a stream ("imu", "gnss", "rtk") came from, else what is known of the run."""
    return flight.files.get(stream) or f"{flight.name} {stream} ({flight.source or 'memory'})"


def _interval_finding(flight: Flight, stream: str, t: np.ndarray, bounds) -> Finding | None:
    dt = float(np.median(np.diff(t)))
    lo, hi = bounds
    if lo <= dt <= hi:
        return None
    guess = next((u for u, s in TIME_UNITS if lo <= dt * s <= hi), None)
    hint = (f"; the times look like {guess} (that would be {dt * dict(TIME_UNITS)[guess]:g} s)"
            if guess else "")
    return Finding(f"{stream}_time_units", source_file(flight, stream),
                   f"median {stream.upper()} sample interval is {dt:g} where a time in seconds "
                   f"gives {lo:g} to {hi:g} s{hint}", True, dt)


def _windows(t: np.ndarray, width_s: float) -> np.ndarray:
    return np.floor((t - t[0]) / width_s).astype(np.int64)


def _window_means(t: np.ndarray, values: np.ndarray, width_s: float) -> np.ndarray:
    """Means of ``values`` over consecutive windows of ``width_s`` (full windows only)."""
    idx = _windows(t, width_s)
    n = np.bincount(idx)
    sums = np.stack([np.bincount(idx, values[:, j], minlength=n.size) for j in range(3)], 1)
    full = n >= max(2, 0.5 * np.median(n))
    return sums[full] / n[full, None]


def _specific_force_findings(flight: Flight) -> list[Finding]:
    imu, file = flight.imu, source_file(flight, "imu")
    means = _window_means(imu.t, imu.accel, 1.0)
    norm = np.linalg.norm(means, axis=1)
    median = float(np.median(norm))
    lat, h = float(np.median(flight.gnss.lat)), float(np.median(flight.gnss.alt))
    g = float(earth.normal_gravity(lat, h))
    findings = []
    if abs(median / g - 1.0) > GRAVITY_TOLERANCE:
        guess = next((u for u, s in ACCEL_UNITS
                      if abs(median * s / g - 1.0) <= GRAVITY_TOLERANCE), None)
        hint = f"; the accelerometer looks like it is in {guess}" if guess else ""
        findings.append(Finding(
            "accel_units", file,
            f"the specific force has a median magnitude of {median:.4g} over one-second "
            f"windows where local gravity, {g:.2f} m/s^2, is expected for a vehicle that does "
            f"not accelerate for most of its flight{hint}", True, median))
        return findings
    z = float(np.median(means[:, 2] / np.maximum(norm, 1e-12)))
    if z > 0.5:
        findings.append(Finding(
            "z_axis", file,
            f"the specific force points along +z of the body (median z share {z:+.2f}) "
            "where an FRD body the right way up senses it along -z: the z axis looks "
            "flipped (a left-handed frame), or the axes are FLU where FRD is expected", True, z))
    return findings


def _rate_finding(flight: Flight) -> Finding | None:
    imu = flight.imu
    rate = np.linalg.norm(_window_means(imu.t, imu.gyro, 1.0), axis=1)
    fraction = float(np.mean(rate > MAX_MEAN_RATE_RAD_S))
    if fraction <= MAX_RATE_FRACTION:
        return None
    return Finding(
        "gyro_units", source_file(flight, "imu"),
        f"the angular rate averages more than {MAX_MEAN_RATE_RAD_S:.1f} rad/s (two "
        f"revolutions per second) over {100 * fraction:.0f} % of the one-second windows "
        f"(median {np.median(rate):.3g}, largest {rate.max():.3g}); expected rad/s: the "
        "gyro looks like it is in deg/s", True, fraction)


def _overlap_finding(flight: Flight) -> Finding | None:
    imu_t, gnss_t = flight.imu.t, flight.gnss.t
    lo, hi = max(imu_t[0], gnss_t[0]), min(imu_t[-1], gnss_t[-1])
    covered = max(hi - lo, 0.0) / max(imu_t[-1] - imu_t[0], 1e-9)
    span = (f"the fixes span {gnss_t[0]:.3f} to {gnss_t[-1]:.3f} s, the IMU "
            f"({source_file(flight, 'imu')}) {imu_t[0]:.3f} to {imu_t[-1]:.3f} s")
    if hi <= lo:
        return Finding("time_overlap", source_file(flight, "gnss"),
                       f"{span}: no overlap (the GNSS starts {gnss_t[0] - imu_t[0]:+.1f} s from "
                       "the IMU); expected both on one clock", True, 0.0)
    if covered < 0.5:
        return Finding("time_overlap", source_file(flight, "gnss"),
                       f"{span}: only {100 * covered:.0f} % of the IMU span has fixes; expected "
                       "both on one clock", False, covered)
    return None


def _place_findings(flight: Flight) -> list[Finding]:
    g, file = flight.gnss, source_file(flight, "gnss")
    ned = earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref)
    distance = float(np.median(np.linalg.norm(ned[:, :2], axis=1)))
    mismatch = flight.meta.get("load_report", {}).get("gnss_enu_mismatch_max_m")
    loader = (f"; the file's own ENU columns disagree with its latitude and longitude about "
              f"that reference by up to {mismatch:.0f} m" if mismatch and mismatch > 1.0 else "")
    findings = []
    if distance > MAX_REFERENCE_DISTANCE_M:
        findings.append(Finding(
            "gnss_place", file,
            f"the fixes lie {distance / 1e3:.0f} km from the run's reference point "
            f"({math.degrees(flight.ref[0]):.5f}, {math.degrees(flight.ref[1]):.5f} deg){loader}; "
            f"expected a track within {MAX_REFERENCE_DISTANCE_M / 1e3:.0f} km of it (a fixes "
            "file of another place, or a wrong reference)", True, distance))
    rtk = flight.rtk
    if rtk is not None and len(rtk) > 1:
        sel = (rtk.t >= g.t[0]) & (rtk.t <= g.t[-1])
        if np.any(sel):
            p_rtk = earth.geodetic_to_ned(rtk.lat[sel], rtk.lon[sel], rtk.alt[sel], flight.ref)
            p_gnss = np.column_stack([np.interp(rtk.t[sel], g.t, ned[:, j]) for j in range(2)])
            d = float(np.median(np.linalg.norm(p_gnss - p_rtk[:, :2], axis=1)))
            if d > MAX_GNSS_RTK_DISTANCE_M:
                findings.append(Finding(
                    "gnss_rtk", file,
                    f"the fixes lie {d:.0f} m (median) from the RTK fixes "
                    f"({source_file(flight, 'rtk')}) at the same times{loader}; expected the "
                    f"two within {MAX_GNSS_RTK_DISTANCE_M:.0f} m", True, d))
    return findings


# ----------------------------------------------------------------------------- track


def _imu_specific_force(flight: Flight, grid: np.ndarray):
    """Body specific force carried into the frame of the body at the first IMU sample by
    the gyro-integrated rotation, averaged over SMOOTH_S about each grid time, and the
    sigma of that average from the spread of the samples (vibration, noise)."""
    imu = flight.imu
    dt = np.diff(imu.t, append=imu.t[-1])
    idx = _windows(imu.t, BLOCK_S)
    nb = idx[-1] + 1
    n = np.bincount(idx, minlength=nb)
    count = np.maximum(n, 1)
    f_block = np.stack([np.bincount(idx, imu.accel[:, j], minlength=nb) for j in range(3)], 1)
    f_block /= count[:, None]
    sq = np.bincount(idx, np.sum((imu.accel - f_block[idx]) ** 2, axis=1), minlength=nb)
    rotvec = np.stack([np.bincount(idx, imu.gyro[:, j] * dt, minlength=nb) for j in range(3)],
                      1)
    # Attitude at the middle of each block: half of its own rotation on top of the rest.
    q = chain_midpoints(quat_from_rotvec(0.5 * rotvec))
    f0 = np.einsum("bij,bj->bi", quat_to_dcm(q), f_block)
    t_block = imu.t[0] + (np.arange(nb) + 0.5) * BLOCK_S
    lo = np.searchsorted(t_block, grid - SMOOTH_S / 2)
    hi = np.searchsorted(t_block, grid + SMOOTH_S / 2)

    def window_sum(v):
        c = np.cumsum(np.concatenate([np.zeros((1,) + v.shape[1:]), v]), axis=0)
        return c[hi] - c[lo]

    blocks = np.maximum(hi - lo, 1)
    samples = np.maximum(window_sum(n.astype(float)), 2.0)
    sigma = np.sqrt(window_sum(sq) / (3.0 * (samples - 1.0)) / samples)
    return window_sum(f0) / blocks[:, None], sigma


def _gnss_specific_force(flight: Flight, grid: np.ndarray):
    """NED acceleration minus gravity from a local quadratic fit of the fixes over SMOOTH_S
    about each grid time (NaN where fewer than 6 fixes fall in the window), and the fit's
    acceleration sigma per axis from the residuals of its three axes."""
    g = flight.gnss
    ned = earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref)
    lo = np.searchsorted(g.t, grid - SMOOTH_S / 2)
    hi = np.searchsorted(g.t, grid + SMOOTH_S / 2)
    coef, gain, sse = window_fits(g.t, ned, lo, hi, grid)  # c0 + c1 tau + c2 tau^2
    m = hi - lo
    with np.errstate(invalid="ignore"):  # the windows without a fit stay NaN
        sig = np.sqrt(np.sum(sse, axis=1) / (3 * (m - 3)) * 4.0 * gain[:, 2])
    f = 2.0 * coef[:, 2, :]
    f[:, 2] -= float(earth.normal_gravity(np.median(g.lat), np.median(g.alt)))
    return f, sig


def _angles(f: np.ndarray, lag: int) -> np.ndarray:
    """Angle between f[k] and f[k + lag]; NaN where either is zero (no samples) or NaN."""
    a, b = f[:-lag], f[lag:]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1)
                                             * np.linalg.norm(b, axis=1))
    return np.arccos(np.clip(cos, -1.0, 1.0))


GRID_S = 0.5
# Floor of the angle sigma: the two averages weight the window differently.
MODEL_FLOOR_DEG = 1.0


def _pair_residuals(th_imu, th_gnss, rel, unbroken) -> dict:
    """The pairs' residuals from the turn angles of the two and the relative sigma of the
    specific force at each grid time."""
    k = int(round(PAIR_S / GRID_S))
    sigma = np.sqrt(rel[:-k] ** 2 + rel[k:] ** 2 + math.radians(MODEL_FLOOR_DEG) ** 2)
    sel = np.isfinite(th_gnss) & np.isfinite(th_imu) & np.isfinite(sigma) & unbroken
    if not np.any(sel):
        return {"residual_deg": np.empty(0), "sigma_deg": np.empty(0), "chi2": math.nan,
                "n_independent": 0.0}
    r, s = np.degrees(th_imu[sel] - th_gnss[sel]), np.degrees(sigma[sel])
    return {"residual_deg": r, "sigma_deg": s, "chi2": float(np.mean((r / s) ** 2)),
            "n_independent": float(np.count_nonzero(sel)) * GRID_S / SMOOTH_S}


def track_consistency(flight: Flight, lags_s=(0.0,)) -> list[dict]:
    """The IMU's against the GNSS's turn angle of the specific force over PAIR_S, for the
    GNSS read ``lag`` seconds later, per lag (multiples of GRID_S / 2): ``residual_deg``
    and ``sigma_deg`` per pair (from the GNSS fit residuals, the IMU sample spread and
    MODEL_FLOOR_DEG), ``chi2`` their mean normalized square and ``n_independent`` the
    number of non-overlapping pairs."""
    lo = max(flight.imu.t[0], flight.gnss.t[0]) + SMOOTH_S
    hi = min(flight.imu.t[-1], flight.gnss.t[-1]) - SMOOTH_S
    grid = np.arange(lo, hi, GRID_S)
    step = GRID_S / 2
    fine = np.arange(lo - MAX_LAG_S, hi + MAX_LAG_S + step, step)
    f_imu, sig_imu = _imu_specific_force(flight, grid) if grid.size else (None, None)
    f_gnss, sig_gnss = _gnss_specific_force(flight, fine)
    # A pair whose span holds an IMU gap misses the rotation in it: left out.
    t = flight.imu.t
    gap_ends = t[1:][np.diff(t) > IMU_GAP_FACTOR * np.median(np.diff(t))]
    k = int(round(PAIR_S / GRID_S))
    unbroken = (np.searchsorted(gap_ends, grid[k:] + SMOOTH_S / 2)
                == np.searchsorted(gap_ends, grid[:-k] - SMOOTH_S / 2)) if grid.size > k else \
        np.empty(0, dtype=bool)
    if grid.size * GRID_S < 2 * PAIR_S:
        return [_pair_residuals(np.empty(0), np.empty(0), np.empty(0), np.empty(0, dtype=bool))
                for _ in lags_s]
    # Computed once for every lag: a pair k grid steps apart is 2k steps of the fine grid.
    th_imu = _angles(f_imu, k)
    th_fine = _angles(f_gnss, 2 * k)
    norm_fine = np.linalg.norm(f_gnss, axis=1)
    out = []
    for lag in lags_s:
        idx = np.round((grid + lag - fine[0]) / step).astype(np.int64)
        rel = np.hypot(sig_gnss[idx], sig_imu) / norm_fine[idx]
        out.append(_pair_residuals(th_imu, th_fine[idx[:-k]], rel, unbroken))
    return out


# The chance that a consistent track is flagged (a chi-square test on the pairs).
TRACK_FALSE_ALARM = 1e-3


# A GNSS clock offset on a gentle flight passes the test at lag 0 and still shows as a
# markedly better fit at another lag: the improvement of n x the mean normalized square
# (a likelihood ratio, chi-square with one degree of freedom for the lag) beyond this, at
# a lag of at least CLOCK_MIN_LAG_S (receiver latencies are a few tenths of a second).
CLOCK_MIN_IMPROVEMENT = 20.0
CLOCK_MIN_LAG_S = 1.0


def _clock_finding(flight: Flight, lag: float, improvement: float) -> Finding | None:
    if abs(lag) < CLOCK_MIN_LAG_S or improvement < CLOCK_MIN_IMPROVEMENT:
        return None
    return Finding(
        "gnss_clock", source_file(flight, "gnss"),
        f"the GNSS track fits the IMU ({source_file(flight, 'imu')}) markedly better with the "
        f"GNSS stamps taken as {lag:+.2f} s late (the fit improves by {improvement:.0f}, where "
        f"{CLOCK_MIN_IMPROVEMENT:.0f} is the limit for a consistent clock): a GNSS clock offset; "
        "expected the two on one clock", False, lag)


def _track_finding(flight: Flight) -> Finding | None:
    from blends.chisquare import chi2_ppf

    lags = np.arange(-MAX_LAG_S, MAX_LAG_S + 1e-9, GRID_S / 2)
    results = track_consistency(flight, lags)
    tc = results[int(np.argmin(np.abs(lags)))]
    # An effective count of independent pairs; its integer part gives the chi-square a
    # slightly higher limit per pair (fewer false alarms).
    n = int(tc["n_independent"])
    if n < 3:
        return None
    limit = float(chi2_ppf(1.0 - TRACK_FALSE_ALARM, n) / n)
    scores = np.array([r["chi2"] for r in results])
    best = int(np.nanargmin(scores))  # finite at lag 0 at least
    if tc["chi2"] <= limit:
        return _clock_finding(flight, lags[best], n * (tc["chi2"] - scores[best]))
    imu_file = source_file(flight, "imu")
    in_rad = dataclasses.replace(flight, imu=ImuData(flight.imu.t, np.radians(flight.imu.gyro),
                                                     flight.imu.accel))
    if track_consistency(in_rad)[0]["chi2"] <= limit:
        return Finding(
            "gyro_units", imu_file,
            f"the gyro-integrated rotation turns the specific force by other angles than the "
            f"GNSS track shows (mean normalized square {tc['chi2']:.1f}, limit {limit:.2f}), "
            "and agrees with it once the rates are read as deg/s; expected rad/s: the gyro "
            "looks like it is in deg/s", True, tc["chi2"])
    hint = ""
    if scores[best] <= limit and abs(lags[best]) >= 0.25:
        hint = (f"; they agree with the GNSS stamps taken as {lags[best]:+.2f} s late (a "
                "GNSS clock offset)")
    return Finding(
        "gnss_track", source_file(flight, "gnss"),
        f"the GNSS track disagrees with the IMU ({imu_file}): the angle "
        f"through which the specific force turns in {PAIR_S:g} s differs between the two by "
        f"{np.sqrt(np.mean(tc['residual_deg'] ** 2)):.1f} deg RMS where their noise gives "
        f"{np.sqrt(np.mean(tc['sigma_deg'] ** 2)):.1f} deg (mean normalized square "
        f"{tc['chi2']:.1f}, limit {limit:.2f}){hint}; expected the two to agree (wrong clock, "
        "wrong file, a gyro scale error, or fixes that jump for more than a few seconds)",
        False, tc["chi2"])


# The most fixes the re-check may leave out as the filter's outliers: a few short GNSS
# jumps, not a track that disagrees throughout (a clock offset, another flight's file).
MAX_OUTLIER_FRACTION = 0.05


def recheck_track(findings: list[Finding], flight: Flight,
                  segments: list[tuple[float, float, np.ndarray]],
                  outliers: np.ndarray | None = None,
                  jumped: np.ndarray | None = None) -> tuple[list[Finding], list[str]]:
    """The findings, with a failed track comparison tried again on the IMU corrected by the
    navigation's own bias estimates, then also without the fixes the filter rejected as
    outliers; and the warnings that say so.

    The comparison integrates the raw gyro: a turn-on bias of a few thousand deg/h (common
    in MEMS gyros on vibrating airframes) or an accelerometer bias of tens of mg turns the
    specific force by a degree or two over PAIR_S, which is the size of what it tests. A
    GNSS jump of a few seconds (multipath) puts a spike into the GNSS acceleration of every
    pair about it. No constant bias and no few fixes explain a clock offset, another
    flight's file or a scale error, so a track that still disagrees keeps its finding.
    ``segments``: (start, end, bias) with bias the 6-vector [ba, bg] (SI, body) estimated
    over [start, end]; ``outliers``: (len(flight.gnss),) the fixes the filter rejected
    while consistent, left out only while they are at most MAX_OUTLIER_FRACTION of them;
    ``jumped``: (len(flight.gnss),) the fixes the filters withheld as jumps (their own track
    steps away and back, :mod:`blends.navigation.fix_jumps`), always left out.
    """
    track = [f for f in findings if f.check == "gnss_track"]
    if not track or not segments:
        return findings, []
    imu = flight.imu
    accel, gyro = imu.accel.copy(), imu.gyro.copy()
    for start, end, bias in segments:
        sel = (imu.t >= start) & (imu.t <= end)
        accel[sel] -= bias[:3]
        gyro[sel] -= bias[3:]
    corrected = dataclasses.replace(flight, imu=ImuData(imu.t, gyro, accel))
    biases = np.array([b for _, _, b in segments])
    gyro_deg_h = float(np.max(np.abs(biases[:, 3:]))) / math.radians(1.0) * 3600.0
    accel_mg = float(np.max(np.abs(biases[:, :3]))) / G0 * 1000.0
    removed = (f"the estimated biases (gyro up to {gyro_deg_h:.0f} deg/h, accelerometer up "
               f"to {accel_mg:.0f} mg) are removed")
    n = len(flight.gnss)
    jumped = np.zeros(n, dtype=bool) if jumped is None else jumped
    rest = np.zeros(n, dtype=bool) if outliers is None else outliers & ~jumped
    tries = [(mask, what) for mask, what, limit in (
        (jumped, "withheld as GNSS jumps", n), (rest, "rejected as outliers",
                                                MAX_OUTLIER_FRACTION * n))
        if 0 < np.count_nonzero(mask) <= limit]
    left_out = np.zeros(n, dtype=bool)
    while _track_finding(dataclasses.replace(corrected,
                                             gnss=flight.gnss.select(~left_out))) is not None:
        if not tries:
            return findings, []
        mask, what = tries.pop(0)
        t_out = flight.gnss.t[mask] - flight.t0
        left_out |= mask
        removed += (f" and the {np.count_nonzero(mask)} fixes the filter {what} (between "
                    f"{t_out.min():.1f} s and {t_out.max():.1f} s) are left out")
    return [f for f in findings if f.check != "gnss_track"], [
        f"{track[0].file}: the GNSS track agrees with the IMU once {removed}; the raw "
        "readings disagreed with it"]


def check_flight(flight: Flight) -> list[Finding]:
    """Every plausibility finding of the flight (empty when it all looks right)."""
    findings = [f for f in (_interval_finding(flight, "imu", flight.imu.t, IMU_INTERVAL_S),
                            _interval_finding(flight, "gnss", flight.gnss.t, GNSS_INTERVAL_S)
                            if len(flight.gnss) > 1 else None) if f]
    if findings:
        return findings  # the other checks read the times
    findings += _place_findings(flight)
    overlap = _overlap_finding(flight)
    if overlap:
        findings.append(overlap)
    findings += _specific_force_findings(flight)
    rate = _rate_finding(flight)
    if rate:
        findings.append(rate)
    if not any(f.fatal for f in findings):
        track = _track_finding(flight)
        if track:
            findings.append(track)
    return findings


def require_plausible(flight: Flight) -> list[Finding]:
    """The non-fatal findings; raises PlausibilityError when any finding is fatal."""
    findings = check_flight(flight)
    fatal = [f for f in findings if f.fatal]
    if fatal:
        raise PlausibilityError(fatal)
    return findings
