"""Jumps of the GNSS fixes, found from the fixes alone.

A jump (multipath, a wrong satellite, a receiver re-acquiring) moves a stretch of fixes
by one offset. In the track it shows as two steps, away at its start and back at its end,
of opposite offsets, with the track smooth on both sides of each.

* **Steps.** At each fix, quadratic fits of the fixes in the STEP_WINDOW_S before it and
  in the STEP_WINDOW_S from it on are evaluated midway between it and the fix before. Their
  difference is the step there (the window is longer at fix rates below 3.5 Hz, to hold
  MIN_FIT_FIXES + 1 intervals); it counts when its chi-square against the fits' own noise
  (3 dof) is above the STEP_PROBABILITY quantile, and only the largest within a window
  does. The fits' noise is each pair of windows' residual variance, floored by its median
  over the track, so a window that happens to fit closely proves nothing.
* **Jumps.** A counted step and the first later one that cancels it (their sum within the
  two steps' noise and the reported accuracy) bound a jump, the fixes from the first to the
  last before the second, when its offset is larger than the reported accuracy allows a
  fix to be off (chi-square against the reported variances above the
  REPORTED_PROBABILITY quantile). Smaller ones are left to the filters' gate.

The IMU plays no part, so a jump is found before the heading is known: in the window that
aligns the heading, the jumped fixes would otherwise decide it (a heading that turns the
jump into motion fits them best). A jump shorter than STEP_WINDOW_S puts both steps into
one fit and is not found; the filters' gate rejects such short ones. A step that is never
undone (a permanent offset) is left to the filters too: the fixes alone cannot tell it
from the vehicle's own motion.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.chisquare import chi2_ppf
from blends.kernels import kernel
from blends.navigation import earth

STEP_WINDOW_S = 2.0
MIN_FIT_FIXES = 6  # per side; a quadratic with 3 residual degrees of freedom at least
STEP_PROBABILITY = 1.0 - 1e-6
REPORTED_PROBABILITY = 0.999
MIN_FIT_SIGMA_M = 1e-3  # noise-free (simulated) tracks: no step is infinitely significant


@dataclasses.dataclass(frozen=True)
class FixJump:
    """Fixes [first, stop) (indices into the fixes tested) moved by ``offset_ned_m``."""

    first: int
    stop: int
    offset_ned_m: np.ndarray

    @property
    def fixes(self) -> int:
        return self.stop - self.first


@kernel(signatures=("f8:1, f8:2, i8:1, i8:1, f8:1, f8:3, f8:2, f8:2 -> i8",))
def window_fits_into(t, y, lo, hi, t_mid, coef, gain, sse):
    """Per window w, the fixes [lo[w], hi[w]) of the (N, 3) track y: the least-squares
    quadratic c0 + c1 tau + c2 tau^2 in tau = t - t_mid[w]. Writes coef[w, p] = c_p per
    axis, the diagonal of (A^T A)^-1 (the variance factors of c0, c1, c2) into gain[w] and
    the residual sum of squares per axis into sse[w]; NaN for a window of fewer than
    MIN_FIT_FIXES fixes or a singular one. Returns the number of windows fitted.

    The 3 x 3 normal equations are solved by their adjugate (numpy's stacked solve costs
    microseconds per matrix), on positions taken relative to the window's first fix
    (metres, whatever the distance travelled)."""
    b = np.empty((3, 3))
    fitted = 0
    for w in range(lo.size):
        first, stop = lo[w], hi[w]
        s1 = s2 = s3 = s4 = 0.0
        b[:] = 0.0
        for i in range(first, stop):
            tau = t[i] - t_mid[w]
            tau2 = tau * tau
            s1 += tau
            s2 += tau2
            s3 += tau2 * tau
            s4 += tau2 * tau2
            for j in range(3):
                d = y[i, j] - y[first, j]
                b[0, j] += d
                b[1, j] += tau * d
                b[2, j] += tau2 * d
        s0 = float(stop - first)
        a00, a01, a02 = s2 * s4 - s3 * s3, s2 * s3 - s1 * s4, s1 * s3 - s2 * s2
        a11, a12, a22 = s0 * s4 - s2 * s2, s1 * s2 - s0 * s3, s0 * s2 - s1 * s1
        det = s0 * a00 + s1 * a01 + s2 * a02
        if stop - first < MIN_FIT_FIXES or not det > 0.0:
            coef[w] = np.nan
            gain[w] = np.nan
            sse[w] = np.nan
            continue
        fitted += 1
        gain[w, 0], gain[w, 1], gain[w, 2] = a00 / det, a11 / det, a22 / det
        for j in range(3):
            c0 = (a00 * b[0, j] + a01 * b[1, j] + a02 * b[2, j]) / det
            c1 = (a01 * b[0, j] + a11 * b[1, j] + a12 * b[2, j]) / det
            c2 = (a02 * b[0, j] + a12 * b[1, j] + a22 * b[2, j]) / det
            r2 = 0.0
            for i in range(first, stop):
                tau = t[i] - t_mid[w]
                r = y[i, j] - y[first, j] - (c0 + tau * c1 + tau * tau * c2)
                r2 += r * r
            coef[w, 0, j] = c0 + y[first, j]
            coef[w, 1, j] = c1
            coef[w, 2, j] = c2
            sse[w, j] = r2
    return fitted


def window_fits(t: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                t_mid: np.ndarray):
    """(coef (K, 3, 3), gain (K, 3), sse (K, 3)) of :func:`window_fits_into` per window."""
    k = np.size(lo)
    coef, gain, sse = np.empty((k, 3, 3)), np.empty((k, 3)), np.empty((k, 3))
    window_fits_into(np.ascontiguousarray(t, dtype=float),
                     np.ascontiguousarray(y, dtype=float), np.asarray(lo, dtype=np.int64),
                     np.asarray(hi, dtype=np.int64), np.ascontiguousarray(t_mid, dtype=float),
                     coef, gain, sse)
    return coef, gain, sse


def fix_steps(t: np.ndarray, ned: np.ndarray, window_s: float = STEP_WINDOW_S):
    """Per fix k (a step between fixes k - 1 and k): the step (N, 3) in metres, its
    variance (N, 3) from the fits' noise and its chi-square against that; NaN where either
    side has fewer than MIN_FIT_FIXES fixes (k = 0 included)."""
    n = t.size
    step = np.full((n, 3), np.nan)
    step_var = np.full((n, 3), np.nan)
    chi_fit = np.full(n, np.nan)
    if n < 2 * MIN_FIT_FIXES:
        return step, step_var, chi_fit
    k = np.arange(1, n)
    t_mid = 0.5 * (t[k - 1] + t[k])
    lo, hi = np.searchsorted(t, t_mid - window_s), np.searchsorted(t, t_mid + window_s)
    (c_left, g_left, sse_left), (c_right, g_right, sse_right) = (
        window_fits(t, ned, lo, k, t_mid), window_fits(t, ned, k, hi, t_mid))
    ok = np.isfinite(g_left[:, 0]) & np.isfinite(g_right[:, 0])
    if not np.any(ok):
        return step, step_var, chi_fit
    dof = (k - lo + hi - k - 6)[ok]
    var = (sse_left[ok] + sse_right[ok]) / dof[:, None]
    var = np.maximum(var, np.maximum(np.median(var, axis=0), MIN_FIT_SIGMA_M**2))
    k = k[ok]
    step[k] = c_right[ok, 0] - c_left[ok, 0]
    step_var[k] = var * (g_left[ok, 0] + g_right[ok, 0])[:, None]
    chi_fit[k] = np.sum(step[k] ** 2 / step_var[k], axis=1)
    return step, step_var, chi_fit


def step_window(t: np.ndarray) -> float:
    """STEP_WINDOW_S, or as long as MIN_FIT_FIXES + 1 fix intervals at a low fix rate."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    return max(STEP_WINDOW_S, (MIN_FIT_FIXES + 1) * dt)


def find_jumps(t: np.ndarray, ned: np.ndarray, var_ned: np.ndarray,
               window_s: float | None = None) -> list[FixJump]:
    """The jumps of a track of fixes (times t increasing, NED positions, reported NED
    variances), in time order; the fits' window is :func:`step_window` unless given."""
    window_s = step_window(t) if window_s is None else window_s
    step, step_var, chi_fit = fix_steps(t, ned, window_s)
    counted = np.flatnonzero(chi_fit > chi2_ppf(STEP_PROBABILITY, 3))
    # The windows that straddle a step see part of it: the largest within a window counts.
    peaks = [int(k) for k in counted
             if chi_fit[k] >= np.max(chi_fit[counted[np.abs(t[counted] - t[k]) < window_s]])]
    limit = chi2_ppf(REPORTED_PROBABILITY, 3)
    jumps = []
    i = 0
    while i < len(peaks):
        a = peaks[i]
        for n, b in enumerate(peaks[i + 1:], i + 1):
            # Back where they were, within the steps' own noise and the reported accuracy,
            # after an offset larger than that accuracy allows.
            back = step[a] + step[b]
            offset = 0.5 * (step[a] - step[b])
            if (np.sum(back**2 / (step_var[a] + step_var[b] + var_ned[b])) <= limit
                    and np.sum(offset**2 / np.mean(var_ned[a:b], axis=0)) > limit):
                jumps.append(FixJump(a, b, offset))
                i = n
                break
        i += 1
    return jumps


def jumped_fixes(t: np.ndarray, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray,
                 var_ned: np.ndarray) -> tuple[np.ndarray, list[FixJump]]:
    """(N,) mask of the fixes inside a jump, and the jumps (:func:`find_jumps` on the
    geodetic fixes, in NED about the first)."""
    mask = np.zeros(t.size, dtype=bool)
    if t.size == 0:
        return mask, []
    ned = earth.geodetic_to_ned(lat, lon, alt, (lat[0], lon[0], alt[0]))
    jumps = find_jumps(t, ned, var_ned)
    for j in jumps:
        mask[j.first:j.stop] = True
    return mask, jumps
