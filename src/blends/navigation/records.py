"""Filter records and estimated trajectories: the plain data the smoothers and BLENDS read.

Everything downstream of a filter pass comes from :class:`FilterRecords`; nothing re-runs
the filter. Arrays are indexed by record epoch k = 0..K-1 in increasing time for both
filters (the backward filter's records are stored in forward time order).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class FilterRecords:
    """One filter pass sampled at the record epochs.

    t          (K,)        epoch times [s, IMU clock]
    x_prior    (K, 16)     nominal state before the update at k
    dx_prior   (K, 15)     error-state estimate carried with x_prior (zero under full feedback)
    P_prior    (K, 15, 15) error covariance before the update
    x_post     (K, 16)     nominal state after the update and feedback
    dx_post    (K, 15)     error estimate left after feedback (zero under full feedback)
    P_post     (K, 15, 15) error covariance after the update
    Phi        (K, 15, 15) transition from record k-1 to k in the filter's direction
                           (forward: k-1 -> k; backward: k+1 -> k); identity at the start
    Qd         (K, 15, 15) process noise of that transition
    correction (K, 15)     error estimate applied by the update at k (zero without update)
    innovation (K, 3)      GNSS innovation z - H dx (NED m), NaN without a fix
    S          (K, 3, 3)   innovation covariance, NaN without a fix
    has_fix    (K,) bool   a fix was offered at k
    rejected   (K,) bool   the fix was rejected by the chi-square gate
    direction  +1 forward, -1 backward
    prior_information  None, or (n,) the diagonal information of a zero-mean prior on
                       additive tail states that every record of this (backward) pass
                       includes and the forward pass includes too (the GNSS error's
                       steady state); the TFS counts it once

    With ``filter.gnss_error_state`` on, the nominal states are 19 long and the error
    states 18 (the GNSS position error in NED m appended, see :mod:`blends.navigation.state`).

    The estimate at k is ``boxplus(x, dx)`` with its covariance P, prior or posterior.
    """

    t: np.ndarray
    x_prior: np.ndarray
    dx_prior: np.ndarray
    P_prior: np.ndarray
    x_post: np.ndarray
    dx_post: np.ndarray
    P_post: np.ndarray
    Phi: np.ndarray
    Qd: np.ndarray
    correction: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    has_fix: np.ndarray
    rejected: np.ndarray
    direction: int = 1
    prior_information: tuple[float, ...] | None = None

    def __len__(self) -> int:
        return self.t.size

    @property
    def n_rejected(self) -> int:
        return int(np.count_nonzero(self.rejected))


@dataclasses.dataclass
class Trajectory:
    """An estimated trajectory: nominal states and error covariances at times t.

    x (K, 16) nominal states (any residual error estimate already applied), P (K, 15, 15).
    ``meta`` carries method-specific figures (rejected fixes, timings, warnings).
    ``gnss_error``, ``gnss_error_sigma`` (K, 3): the estimated GNSS position error (NED m)
    and its sigma with ``filter.gnss_error_state`` on, else None.
    """

    method: str
    t: np.ndarray
    x: np.ndarray
    P: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)
    gnss_error: np.ndarray | None = None
    gnss_error_sigma: np.ndarray | None = None

    def __len__(self) -> int:
        return self.t.size
