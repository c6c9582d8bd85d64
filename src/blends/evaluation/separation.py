"""Forward/backward filter separation: the first quality check of a post-processor.

At every record epoch the forward posterior (all data up to and including k) and the
backward prior (all data after k) are independent estimates of the same position, so
their difference ``d = p_forward - p_backward`` (NED metres) has the covariance
``P_forward + P_backward``. Each axis of ``d`` outside ``±3 sqrt(P_f + P_b)`` (0.27 % of
epochs for consistent Gaussian filters) points at a mismodelled sensor, a bad fix that
passed the gate, or a wrong lever arm or latency. It needs no ground truth.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from blends.navigation import state as st
from blends.navigation.records import FilterRecords

TIME_TOLERANCE_S = 1e-6


@dataclasses.dataclass
class Separation:
    t: np.ndarray          # (K,) record epochs
    diff_ned: np.ndarray   # (K, 3) forward - backward position [m]
    sigma_ned: np.ndarray  # (K, 3) sqrt of the summed position variances [m]

    def outside(self, n_sigma: float = 3.0) -> np.ndarray:
        """(K, 3) epochs and axes where |d| exceeds n_sigma combined sigmas."""
        with np.errstate(invalid="ignore"):
            return np.abs(self.diff_ned) > n_sigma * self.sigma_ned


def forward_backward_separation(forward: FilterRecords, backward: FilterRecords,
                                ref: Sequence[float]) -> Separation:
    """The separation at the shared record epochs; ``ref`` is the run's (lat, lon, h)."""
    from blends.evaluation.metrics import position_ned

    if forward.t.shape != backward.t.shape or np.any(
            np.abs(forward.t - backward.t) > TIME_TOLERANCE_S):
        raise ValueError("forward and backward records are not at the same epochs")
    p_f = position_ned(st.boxplus(forward.x_post, forward.dx_post), ref)
    p_b = position_ned(st.boxplus(backward.x_prior, backward.dx_prior), ref)
    var = (np.diagonal(forward.P_post[:, st.DP, st.DP], axis1=1, axis2=2)
           + np.diagonal(backward.P_prior[:, st.DP, st.DP], axis1=1, axis2=2))
    return Separation(forward.t.copy(), p_f - p_b, np.sqrt(np.clip(var, 0.0, None)))


def separation_summary(separation: Separation, n_sigma: float = 3.0,
                       where: np.ndarray | None = None) -> dict:
    """JSON-ready figures per axis: epochs, the fraction outside n_sigma, the largest
    normalized separation and the RMS separation; over the epochs ``where`` is true (all
    by default)."""
    out = {"n_sigma": n_sigma}
    outside = separation.outside(n_sigma)
    for c, axis in enumerate("ned"):
        d, s = separation.diff_ned[:, c], separation.sigma_ned[:, c]
        ok = np.isfinite(d) & np.isfinite(s) & (s > 0)
        if where is not None:
            ok &= where
        n = int(np.count_nonzero(ok))
        out[axis] = {
            "n_epochs": n,
            "fraction_outside": float(np.count_nonzero(outside[ok, c]) / n) if n else None,
            "max_normalized": float(np.max(np.abs(d[ok]) / s[ok])) if n else None,
            "rms_m": float(np.sqrt(np.mean(d[ok] ** 2))) if n else None,
        }
    return out
