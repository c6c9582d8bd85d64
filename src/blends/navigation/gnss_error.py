"""The optional GNSS position error states (``filter.gnss_error_state: gauss_markov``).

The fix error's slowly varying part b (NED m) is a first-order Gauss-Markov process,
b' = -b / tau + w with steady-state sigma s per axis, and the fix is z = p + R_nb l + b + v.
Its three error states follow the 15 navigation states (error 18, nominal 19 with b's
estimate in the nominal tail, see :mod:`blends.navigation.state`); the engine propagates
and updates them (:mod:`blends.navigation.engine`).

Priors (DESIGN.md "GNSS error states"):
* forward: b ~ N(0, s^2), the steady state; the aligned position comes from the fixes, so
  its error is -b plus the alignment's own error: cov(dp, b) = -S, var(dp) += S.
* backward: b ~ N(0, s^2) too, independent of the diffuse navigation states, with the
  same decaying model (the reversed stationary process). Both filters then carry the same
  steady-state prior at every epoch; the TFS removes it once
  (:attr:`FilterRecords.prior_information`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.config import FilterConfig
from blends.navigation import state
from blends.navigation.records import Trajectory


def variances(config: FilterConfig) -> np.ndarray | None:
    """(3,) steady-state variances of b in SI, None when the option is off."""
    si = config.gnss_error_si
    return None if si is None else np.square(si[:3])


def kernel_parameters(config: FilterConfig) -> np.ndarray:
    """(sigma_n, sigma_e, sigma_d, tau) for the engine; unused placeholders when off."""
    si = config.gnss_error_si
    return np.ones(4) if si is None else np.asarray(si, dtype=float)


def error_dimension(config: FilterConfig) -> int:
    return state.NE if config.gnss_error_state == "off" else state.NE_GNSS_ERROR


def forward_prior(x: np.ndarray, P: np.ndarray, config: FilterConfig):
    """(x, P) of the navigation states extended by b's steady-state prior, correlated with
    the position as a fix-derived position is; unchanged when the option is off."""
    var = variances(config)
    if var is None:
        return x, P
    s = np.diag(var)
    x_out = np.r_[x, np.zeros(3)]
    P_out = np.zeros((state.NE_GNSS_ERROR, state.NE_GNSS_ERROR))
    P_out[:state.NE, :state.NE] = P
    P_out[state.DP, state.DP] += s
    P_out[state.DP, state.GNSS_ERROR] = -s
    P_out[state.GNSS_ERROR, state.DP] = -s
    P_out[state.GNSS_ERROR, state.GNSS_ERROR] = s
    return x_out, P_out


def backward_prior(x: np.ndarray, P_nav: np.ndarray, config: FilterConfig):
    """(x, P) at the backward filter's start: the navigation part as given (diffuse), b
    at its steady state about zero (the nominal b set to the prior mean)."""
    var = variances(config)
    if var is None:
        return x, P_nav
    x_out = np.array(x[:state.NX + 3], dtype=float)
    x_out[state.GNSS_ERROR_NOMINAL] = 0.0
    P_out = np.zeros((state.NE_GNSS_ERROR, state.NE_GNSS_ERROR))
    P_out[:state.NE, :state.NE] = P_nav[:state.NE, :state.NE]
    P_out[state.GNSS_ERROR, state.GNSS_ERROR] = np.diag(var)
    return x_out, P_out


def prior_information(config: FilterConfig) -> tuple[float, ...] | None:
    """The backward records' shared prior (:attr:`FilterRecords.prior_information`)."""
    var = variances(config)
    if var is None:
        return None
    return (0.0,) * state.NE + tuple(float(v) for v in 1.0 / var)


def navigation_part(trajectory: Trajectory) -> Trajectory:
    """The trajectory on the 16/15 navigation states; with the GNSS error tail, its
    estimate and sigma go to ``gnss_error`` and ``gnss_error_sigma`` (K, 3) NED m."""
    if trajectory.x.shape[-1] == state.NX:
        return trajectory
    b = trajectory.x[:, state.GNSS_ERROR_NOMINAL].copy()
    sigma = np.sqrt(np.diagonal(trajectory.P, axis1=1, axis2=2)[:, state.GNSS_ERROR])
    return dataclasses.replace(trajectory, x=trajectory.x[:, :state.NX].copy(),
                               P=trajectory.P[:, :state.NE, :state.NE].copy(),
                               gnss_error=b, gnss_error_sigma=sigma)


def summary(trajectories: dict[str, Trajectory]) -> dict | None:
    """summary.json's ``gnss_error``: per method, the estimated GNSS error (NED m) as its
    mean over the flight and at the last epoch, with the last epoch's sigma; None when
    the option is off."""
    out = {}
    for name, tr in trajectories.items():
        if tr.gnss_error is None:
            continue
        out[name] = {"mean_m": np.mean(tr.gnss_error, axis=0).round(4).tolist(),
                     "last_m": tr.gnss_error[-1].round(4).tolist(),
                     "last_sigma_m": tr.gnss_error_sigma[-1].round(4).tolist()}
    return out or None
