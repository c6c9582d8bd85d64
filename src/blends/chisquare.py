"""Chi-square quantile and survival function for integer degrees of freedom.

Every chi-square the package asks for has an integer number of degrees of freedom (3 per
fix or position error, times a count of fixes or epochs). For those the survival function
is a finite sum (Abramowitz & Stegun 26.4.4 and 26.4.5), so no special-function library
is needed: importing scipy.special (and with it scipy.linalg and scipy's array-API layer)
cost every command about half a second of its start. The values agree with
``scipy.stats.chi2`` to about 1e-12 (tests/test_chisquare.py).
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist

import numpy as np

_ERFC = np.frompyfunc(math.erfc, 1, 1)
_LGAMMA = np.frompyfunc(math.lgamma, 1, 1)
_NORMAL_PPF = np.frompyfunc(NormalDist().inv_cdf, 1, 1)


def _integer_dof(dof) -> np.ndarray:
    k = np.asarray(dof, dtype=float)
    if np.any(k < 1) or np.any(k != np.round(k)):
        raise ValueError(f"chi-square degrees of freedom must be positive integers, got {dof}")
    return k.astype(np.int64)


def _sf(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """P(X > x) for 1-d arrays x >= 0 and integer k >= 1 of one shape.

    Even k = 2m: exp(-x/2) sum_{i<m} (x/2)^i / i!. Odd k = 2m + 1: erfc(sqrt(x/2)) plus
    exp(-x/2) sum_{i<m} (x/2)^(i+1/2) / Gamma(i + 3/2). The terms are summed in log space,
    since for large k they overflow one by one.
    """
    half = 0.5 * x
    odd = k % 2 == 1
    m = k // 2
    out = np.where(odd, _ERFC(np.sqrt(half)).astype(float), 0.0)
    if m.max(initial=0) == 0:
        return out
    i = np.arange(m.max())
    power = i[None, :] + np.where(odd, 0.5, 0.0)[:, None]
    log_gamma = np.where(odd[:, None], _log_gamma_table(i.size, 1.5)[None, :],
                         _log_gamma_table(i.size, 1.0)[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        log_terms = power * np.log(half)[:, None] - half[:, None] - log_gamma
    log_terms = np.where(i[None, :] < m[:, None], log_terms, -np.inf)
    # x = 0: every term is 0 but the even sum's first, (x/2)^0 / 0! = 1.
    log_terms = np.where((half[:, None] == 0) & (power == 0), 0.0, log_terms)
    top = log_terms.max(axis=1)
    finite = np.isfinite(top)
    safe_top = np.where(finite, top, 0.0)
    total = np.where(finite, np.exp(safe_top) * np.exp(log_terms - safe_top[:, None]).sum(1),
                     0.0)
    return np.minimum(out + total, 1.0)


@functools.lru_cache(maxsize=8)
def _log_gamma_table(n: int, start: float) -> np.ndarray:
    """log Gamma(start + i) for i < n (cached: the Newton iterations reuse it)."""
    return _LGAMMA(start + np.arange(n)).astype(float)


def chi2_sf(x, dof) -> np.ndarray:
    """P(X > x) for X chi-square with ``dof`` (integer) degrees of freedom."""
    xa, k = np.broadcast_arrays(np.asarray(x, dtype=float), _integer_dof(dof))
    flat = _sf(np.maximum(xa.ravel(), 0.0), k.ravel())
    return flat.reshape(xa.shape)


def chi2_ppf(probability, dof) -> np.ndarray:
    """x with P(X <= x) = probability for X chi-square with ``dof`` (integer) degrees of
    freedom: Newton's method on the survival function from the Wilson-Hilferty
    approximation, kept inside a bisection bracket. Relative accuracy about 1e-9 for
    probabilities from 1e-6 to 1 - 1e-12 (below 1e-6 the lower tail is found as one minus
    the survival function, and loses digits)."""
    p, k = np.broadcast_arrays(np.asarray(probability, dtype=float), _integer_dof(dof))
    if np.any((p < 0) | (p > 1)):
        raise ValueError(f"probability must lie in [0, 1], got {probability}")
    # Callers ask for a few distinct quantiles many times over (a band per window).
    pairs, inverse = np.unique(np.stack([p.ravel(), k.ravel()]), axis=1, return_inverse=True)
    quantiles = _ppf_cached(tuple(pairs[0].tolist()), tuple(pairs[1].astype(np.int64).tolist()))
    return quantiles[inverse.ravel()].reshape(p.shape)


@functools.lru_cache(maxsize=64)
def _ppf_cached(p: tuple[float, ...], k: tuple[int, ...]) -> np.ndarray:
    """:func:`_ppf` remembered: a command asks for the same bands once per method and per
    window (an epoch count times 3 degrees of freedom: tens of thousands of terms each).
    Callers only index the result, so the cached array is never handed out."""
    return _ppf(np.array(p, dtype=float), np.array(k, dtype=np.int64))


def _ppf(p: np.ndarray, k: np.ndarray) -> np.ndarray:
    kf = k.astype(float)
    inner = (p > 0) & (p < 1)
    z = _NORMAL_PPF(np.where(inner, p, 0.5)).astype(float)
    c = 2.0 / (9.0 * kf)
    x = kf * np.maximum(1.0 - c + z * np.sqrt(c), 0.0) ** 3
    target = 1.0 - p
    lo = np.zeros(p.shape)
    # Beyond every quantile with 1 - p >= 1e-15 (the upper tail falls faster than
    # exp(-x/2) past k + 2 sqrt(k)).
    hi = kf + 20.0 * np.sqrt(kf) + 80.0
    x = np.where((x > lo) & (x < hi), x, 0.5 * (lo + hi))
    log_norm = -0.5 * kf * math.log(2.0) - _LGAMMA(0.5 * kf).astype(float)
    for _ in range(100):
        excess = _sf(x, k) - target  # > 0: x lies below the quantile
        lo = np.where(excess > 0, x, lo)
        hi = np.where(excess > 0, hi, x)
        with np.errstate(over="ignore", divide="ignore"):
            step = excess / np.exp((0.5 * kf - 1.0) * np.log(x) - 0.5 * x + log_norm)
        new = x + step
        new = np.where(np.isfinite(new) & (new > lo) & (new < hi), new, 0.5 * (lo + hi))
        done = np.abs(new - x) <= 1e-13 * np.maximum(new, 1e-300)
        x = new
        if np.all(done | ~inner):
            break
    return np.where(p == 0, 0.0, np.where(p == 1, np.inf, x))
