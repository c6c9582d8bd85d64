"""From the classical chain to BLENDS samples: inputs, labels and outage realizations.

A sample holds, at the record epochs, the forward posterior (the reference ``x_ref``),
the backward prior expressed as an error about ``x_ref``, the context, and optionally
the label. Labels come either from the seed paper's recipe (the TFS run on the same IMU
samples with the RTK fixes as its measurements) or, in simulation, from the exact truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.config import FilterConfig
from blends.data.flight import Flight
from blends.evaluation.metrics import interpolate_truth
from blends.learning.dataset import BlendsSample, context_from_fixes
from blends.navigation import earth
from blends.navigation.records import Trajectory
from blends.navigation.smoothers import resample
from blends.navigation.state import NX, boxminus, boxplus
from blends.pipeline import ClassicalResult, run_classical

LABEL_SOURCES = ("rtk_tfs", "truth")


class LabelError(ValueError):
    """A flight that cannot provide labels of the requested kind."""


def random_outages(flight: Flight, n: int, length_s: float, rng: np.random.Generator,
                   margin_s: float = 20.0) -> list[tuple[float, float]]:
    """``n`` non-overlapping outages of ``length_s`` at random places (absolute times).

    The margin keeps outages away from the alignment at the start and the end of the
    flight, where no fix after the outage could pull the smoothers back.
    """
    lo = flight.t0 + margin_s
    hi = flight.imu.t[-1] - margin_s
    if n <= 0:
        return []
    if hi - lo < n * length_s:
        raise ValueError(f"{flight.name}: {flight.duration_s:.0f} s is too short for {n} "
                         f"outage(s) of {length_s:g} s with {margin_s:g} s margins")
    # Place n outages in the free time, then shift each past its predecessors.
    free = hi - lo - n * length_s
    starts = np.sort(rng.uniform(0.0, free, n)) + lo + length_s * np.arange(n)
    return [(float(s), float(s + length_s)) for s in starts]


def rtk_label_config(config: FilterConfig, rtk_lever_arm_m=(0.0, 0.0, 0.0)) -> FilterConfig:
    """The filter configuration of the label run: RTK variances as reported, no latency,
    no GNSS error states (an RTK fix has no metre-level slowly varying error), and every
    fix kept (its float episodes, centimetre steps the receiver reports, are no jumps)."""
    return dataclasses.replace(config, gnss_noise="reported", gnss_reported_scale=1.0,
                               gnss_sigma_floor_m=0.01, gnss_latency_s=0.0,
                               lever_arm_m=tuple(rtk_lever_arm_m), gnss_error_state="off",
                               gnss_jumps="keep")


def rtk_label_trajectory(flight: Flight, config: FilterConfig,
                         rtk_lever_arm_m=(0.0, 0.0, 0.0)) -> Trajectory:
    """The seed paper's labels: the TFS with the RTK fixes as measurements, no outage."""
    rtk = flight.rtk
    if rtk is not None and rtk.status is not None:
        rtk = rtk.select(rtk.status >= 0)  # fixed or float; status -1 rows are diagnostics
    if rtk is None or len(rtk) < 10:
        raise LabelError(f"{flight.name}: fewer than 10 usable RTK fixes for rtk_tfs labels")
    result = run_classical(flight, rtk_label_config(config, rtk_lever_arm_m), (),
                           ("ekf", "tfs"), measurements=rtk)
    return result.trajectories["tfs"]


def label_states(flight: Flight, t: np.ndarray, source: str, config: FilterConfig,
                 rtk_lever_arm_m=(0.0, 0.0, 0.0),
                 rtk_labels: Trajectory | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Label nominal states at times ``t`` and a validity mask (inside the label span)."""
    if source == "truth":
        if flight.truth is None:
            raise LabelError(f"{flight.name}: 'truth' labels need ground truth")
        truth = flight.truth
        if truth.v_ned is None:
            # INSANE files carry no truth velocity: differentiate the (dense) positions.
            v = np.gradient(truth.p_ned, truth.t, axis=0)
            truth = dataclasses.replace(truth, v_ned=v)
        tr = interpolate_truth(truth, t)
        x = np.zeros((t.size, NX))
        valid = tr.valid
        lat, lon, h = earth.ned_to_geodetic(tr.p_ned[valid], flight.ref)
        x[valid, 0], x[valid, 1], x[valid, 2] = lat, lon, h
        x[valid, 3:6] = tr.v_ned[valid]
        x[valid, 6:10] = tr.q_nb[valid]
        x[~valid, 6] = 1.0
        return x, valid
    if source == "rtk_tfs":
        labels = rtk_labels or rtk_label_trajectory(flight, config, rtk_lever_arm_m)
        valid = (t >= labels.t[0]) & (t <= labels.t[-1])
        x = np.zeros((t.size, NX))
        x[:, 6] = 1.0
        if np.any(valid):
            x[valid] = resample(labels, t[valid]).x
        return x, valid
    raise LabelError(f"label source {source!r}; expected one of {LABEL_SOURCES}")


def build_sample(result: ClassicalResult, x_label: np.ndarray | None = None,
                 label_valid: np.ndarray | None = None) -> BlendsSample:
    """The BLENDS inputs of one classical run; cropped to the labelled span if labelled.

    With ``filter.gnss_error_state`` on, the sample holds all 18 error states and the
    backward records' shared prior of the GNSS error (the fusion counts it once)."""
    fwd = result.forward.records
    bwd = result.backward
    if bwd is None:
        raise ValueError("BLENDS needs the backward filter: run the classical chain with tfs")
    x_ref = fwd.x_post
    # The backward filter's carried error is added in the error space (see smoothers.tfs).
    dx_b = boxminus(bwd.x_prior, x_ref) + bwd.dx_prior
    used = fwd.has_fix & ~fwd.rejected
    var = np.full((len(fwd), 3), np.nan)
    fixes = result.forward.fixes
    idx = np.searchsorted(fwd.t, fixes.t)
    ok = (idx < len(fwd)) & (fwd.t[np.minimum(idx, len(fwd) - 1)] == fixes.t)
    var[idx[ok]] = fixes.var_ned[ok]
    gnss_available, since, sigma = context_from_fixes(fwd.t, used, np.sqrt(var))
    innovation = np.where(used[:, None], fwd.innovation, np.nan)
    innovation_sigma = np.sqrt(np.where(used[:, None], np.diagonal(fwd.S, axis1=1, axis2=2),
                                        np.nan))
    keep = slice(None)
    d_label = None
    if x_label is not None:
        valid = np.ones(len(fwd), dtype=bool) if label_valid is None else label_valid
        if not np.any(valid):
            raise LabelError(f"{result.flight.name}: no epoch inside the label span")
        first, last = np.flatnonzero(valid)[[0, -1]]
        keep = slice(first, last + 1)
        if not np.all(valid[keep]):
            raise LabelError(f"{result.flight.name}: gaps in the label span")
        d_label = boxminus(x_label[keep], x_ref[keep, :NX])
    return BlendsSample(t=fwd.t[keep], x_ref=x_ref[keep], dx_f=fwd.dx_post[keep],
                        P_f=fwd.P_post[keep], dx_b=dx_b[keep], P_b=bwd.P_prior[keep],
                        gnss_available=gnss_available[keep], time_since_fix=since[keep],
                        gnss_sigma=sigma[keep], d_label=d_label, name=result.flight.name,
                        outages=list(result.outages), zone=result.flight.zone,
                        innovation=innovation[keep], innovation_sigma=innovation_sigma[keep],
                        prior_information=bwd.prior_information)


def blends_trajectory(sample: BlendsSample, dx_s: np.ndarray, P_s: np.ndarray,
                      method: str = "blends") -> Trajectory:
    """The navigation trajectory (16/15 states) of a fusion result about x_ref."""
    return Trajectory(method, sample.t.copy(), boxplus(sample.x_ref[:, :NX], dx_s), P_s)
