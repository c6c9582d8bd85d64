"""The verdict of a result: summary.json's ``quality`` object and its console summary.

Assembled from the input's plausibility findings, the segments of the flight and each
segment's :meth:`ForwardResult.quality`. Times are seconds after the flight's first IMU
sample, as the outages of the command line. The verdict is "ok" or the list of reasons
it is not; the thresholds come from the chi-square statistics of a filter whose
innovations follow its own covariance (DESIGN.md, "Verdict"):

* fixes rejected after alignment: the 3-D gate rejects a fix with probability
  1 - gating_probability; a larger rejected fraction than the gate would reject if the
  innovations were twice the size the filter's covariance allows fails the verdict;
* windowed NIS: the mean NIS of the fixes in each window of NIS_WINDOW_S has a
  chi-square band; a window whose mean is more than NIS_FAR_FACTOR times the band's upper
  edge (innovations twice as large as allowed) is far outside it, and more than
  NIS_MAX_FAR_FRACTION of such windows fails the verdict;
* a divergence the filter did not resolve, a heading left unknown on a vehicle that
  moves horizontally, and every non-fatal plausibility finding;
* the forward/backward separation (:mod:`blends.evaluation.separation`) at the epochs
  with a fix: the two filters are independent estimates of each epoch, and a consistent
  pair differs by more than 3 sigma at 0.27 % of the epochs; more than
  SEPARATION_MAX_FRACTION on an axis fails the verdict. No ground truth is needed, and
  the innovations need not show it: a GNSS clock offset, steps in the fixes or a
  receiver that reports too small errors all leave the innovations within their band
  (the filter takes the IMU's disagreement for biases and attitude), and the two filters
  then explain the same stretch apart;
* a heading never resolved (no motion to align it with, or a bank with no clear winner)
  on which the solution depends: somewhere (an outage, typically) one radian of heading
  error moves the position, by the filter's own covariance, farther than the distance
  that counts as leaving the pad (:func:`blends.navigation.filters.heading_sensitivity`).
  The error-state filters are linear in the attitude error: a heading tens of degrees
  off is outside that, and the fixes after such a stretch "resolve" it wrongly.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.chisquare import chi2_ppf, chi2_sf
from blends.data.plausibility import Finding, recheck_track
from blends.evaluation.separation import forward_backward_separation, separation_summary
from blends.navigation.filters import normalized_innovations, offered_fixes
from blends.navigation.records import FilterRecords
from blends.pipeline import ClassicalResult, run_classical

NIS_WINDOW_S = 10.0
NIS_BAND_PROBABILITY = 0.99
NIS_FAR_FACTOR = 4.0  # (2 sigma)^2
NIS_MAX_FAR_FRACTION = 0.1
NIS_MIN_FIXES_PER_WINDOW = 3
REJECTION_SIGMA_FACTOR = 2.0
MIN_FIXES_FOR_VERDICT = 20  # fewer fixes after alignment: no rejection-rate verdict
# 37 times a consistent pair's 0.27 %. Clean flights and the simulator's sensor kinds stay
# at 0-6.4 % (a receiver noisier than it reports, a fast flight with an unmodelled 0.5 s
# latency); GNSS clock offsets of 1 s and 18 s that navigated 1.6-8.8x worse than the
# fixes with the verdict "ok" gave 14-53 % (docs/DESIGN.md, "Verdict").
SEPARATION_N_SIGMA = 3.0
SEPARATION_MAX_FRACTION = 0.10
SEPARATION_MIN_EPOCHS = 50


def rejection_limit(gating_probability: float) -> float:
    """Fraction of fixes the gate rejects when the innovations are REJECTION_SIGMA_FACTOR
    times the size the filter's covariance allows."""
    gate = chi2_ppf(gating_probability, 3)
    return float(chi2_sf(gate / REJECTION_SIGMA_FACTOR**2, 3))


def nis_windows(records: FilterRecords, t_from: float,
                window_s: float = NIS_WINDOW_S) -> list[tuple[float, int, float]]:
    """(window start, fixes, mean NIS) of the fixes offered after ``t_from`` (rejected
    ones included: they are the evidence), in windows of ``window_s``."""
    nis = normalized_innovations(records)
    offered = np.isfinite(nis) & (records.t > t_from)
    if not np.any(offered):
        return []
    nis, t = nis[offered], records.t[offered]
    idx = np.floor((t - t[0]) / window_s).astype(np.int64)
    out = []
    for w in np.unique(idx):
        sel = idx == w
        n = int(np.count_nonzero(sel))
        if n >= NIS_MIN_FIXES_PER_WINDOW:
            out.append((float(t[0] + w * window_s), n, float(np.mean(nis[sel]))))
    return out


def nis_summary(windows: list[tuple[float, int, float]]) -> dict:
    if not windows:
        return {"window_s": NIS_WINDOW_S, "n_windows": 0}
    n = np.array([w[1] for w in windows])
    mean = np.array([w[2] for w in windows])
    a = (1.0 - NIS_BAND_PROBABILITY) / 2.0
    lo, hi = chi2_ppf(a, 3 * n) / n, chi2_ppf(1.0 - a, 3 * n) / n
    return {"window_s": NIS_WINDOW_S, "n_windows": int(n.size),
            "mean": float(np.sum(mean * n) / np.sum(n)),
            "window_mean_max": float(mean.max()),
            "band_probability": NIS_BAND_PROBABILITY,
            "fraction_windows_outside_band": float(np.mean((mean < lo) | (mean > hi))),
            "fraction_windows_above_band": float(np.mean(mean > hi)),
            "fraction_windows_below_band": float(np.mean(mean < lo)),
            "fraction_windows_far_above": float(np.mean(mean > NIS_FAR_FACTOR * hi)),
            "far_factor": NIS_FAR_FACTOR}


def _segment_entry(n: int, segment, t0: float) -> tuple[dict, list, dict]:
    """One segment's quality, times in seconds after ``t0`` (the flight's first IMU
    sample)."""
    entry = {"segment": n, "start": segment.start - t0, "end": segment.end - t0}
    if segment.forward is None:
        entry["dropped"] = segment.dropped
        return entry, [], {}
    q = segment.forward.quality(t0)
    rec = segment.forward.records
    t_aligned = t0 + float(q["alignment"]["t_aligned"])
    late = rec.has_fix & (rec.t > t_aligned)
    windows = nis_windows(rec, t_aligned)
    entry.update(q)
    entry["fixes"] = dict(q["fixes"], offered_after_alignment=int(np.count_nonzero(late)))
    entry["nis_windows"] = nis_summary(windows)
    return entry, windows, q


def _segment_biases(classical: ClassicalResult) -> list[tuple[float, float, np.ndarray]]:
    """(start, end, [ba, bg]) per navigated segment: the forward filter's last estimate,
    when its biases have had the whole segment to converge."""
    out = []
    for segment in classical.segments:
        if segment.forward is None:
            continue
        x = segment.forward.records.x_post
        finite = np.flatnonzero(np.isfinite(x).all(axis=1))
        if finite.size:
            out.append((segment.start, segment.end, x[finite[-1], 10:16].copy()))
    return out


def _left_out_fixes(classical: ClassicalResult) -> tuple[np.ndarray, np.ndarray]:
    """(len(flight.gnss),) masks of the fixes the forward filters rejected as outliers
    (:attr:`ForwardResult.outliers`) and of those they withheld as jumps."""
    gnss = classical.flight.gnss
    outliers = np.zeros(len(gnss), dtype=bool)
    jumped = np.zeros(len(gnss), dtype=bool)
    for segment in classical.segments:
        fw = segment.forward
        if fw is None or fw.config is None:  # no configuration: no latency to match by
            continue
        # The records' times are the fixes' less the latency, by the same subtraction.
        t = gnss.t - fw.config.gnss_latency_s
        outliers |= np.isin(t, fw.records.t[fw.outliers])
        for j in fw.jumps:
            jumped |= np.isin(t, j["fix_t"])
    return outliers, jumped


def _heading_matters_unresolved(q: dict) -> bool:
    sens = q["heading_sensitivity"]
    return (not q["alignment"]["heading_resolved"]
            and sens["m_per_rad"] > sens["limit_m_per_rad"])


def _heading_reason(n: int, q: dict) -> str:
    sens = q["heading_sensitivity"]
    why = q["alignment"]["heading_unresolved_why"]
    return (f"segment {n}: the heading was never resolved ({why}), yet the solution depends "
            f"on it: at {sens['t']:.1f} s, after a stretch without fixes, one radian of "
            f"heading error moves the position {sens['m_per_rad']:.0f} m (more than the "
            f"{sens['limit_m_per_rad']:.0f} m that count as leaving the pad); the positions "
            "between the fixes and the attitude cannot be trusted")


def assemble_quality(classical: ClassicalResult, findings: list[Finding] = (),
                     gating_probability: float = 0.9999) -> dict:
    """The ``quality`` object of summary.json (see the module docstring)."""
    findings, bias_notes = recheck_track(list(findings), classical.flight,
                                         _segment_biases(classical),
                                         *_left_out_fixes(classical))
    segments, all_windows, reasons = [], [], [str(f) for f in findings]
    warnings = list(classical.warnings) + bias_notes  # the findings are reasons, listed once
    fixes = {"used": 0, "rejected": 0, "rejected_after_alignment": 0,
             "offered_after_alignment": 0}
    resets, first = [], None
    for n, segment in enumerate(classical.segments, 1):
        entry, windows, q = _segment_entry(n, segment, classical.flight.t0)
        segments.append(entry)
        if not q:
            continue
        first = first or entry
        all_windows += windows
        for key in fixes:
            fixes[key] += entry["fixes"][key]
        resets += q["resets"]
        warnings += q["warnings"]  # the noise model's warnings among them
        if q["divergence_unresolved"]:
            reasons.append(f"segment {n}: the filter diverged and did not recover")
        if q["heading_unknown_travel_m"]:
            reasons.append(
                f"segment {n}: the heading is unknown (no horizontal acceleration to align "
                f"it with) while the fixes move {q['heading_unknown_travel_m']:.0f} m "
                "horizontally; the inertial solution between the fixes cannot be trusted")
        elif _heading_matters_unresolved(q):
            reasons.append(_heading_reason(n, q))
    if fixes["used"] == 0:
        reasons.append("no GNSS fix was used: the trajectory is purely inertial")
    limit = rejection_limit(gating_probability)
    offered, rejected, when = (fixes["offered_after_alignment"],
                               fixes["rejected_after_alignment"], "after alignment")
    if offered < MIN_FIXES_FOR_VERDICT:  # alignment took (nearly) the whole flight
        offered, rejected, when = fixes["used"] + fixes["rejected"], fixes["rejected"], "in all"
    if offered >= MIN_FIXES_FOR_VERDICT and rejected > limit * offered:
        reasons.append(
            f"{rejected} of {offered} fixes {when} were rejected "
            f"({100 * rejected / offered:.0f} %); a filter whose innovations are even twice "
            f"its own sigma rejects {100 * limit:.0f} %")
    nis = nis_summary(all_windows)
    if nis["n_windows"] >= 3 and nis["fraction_windows_far_above"] > NIS_MAX_FAR_FRACTION:
        reasons.append(
            f"the innovations are far larger than the filter's covariance allows in "
            f"{100 * nis['fraction_windows_far_above']:.0f} % of the {NIS_WINDOW_S:g} s "
            f"windows (mean NIS {nis['mean']:.1f}, expected 3)")
    separation = _separation(classical)
    if separation is not None:
        reason = _separation_reason(separation)
        if reason:
            reasons.append(reason)
    return {
        "alignment": None if first is None else first["alignment"],
        "noise": None if first is None else first["noise"],
        "fixes": fixes,
        "rejection_limit": limit,
        "resets": resets,
        "segments": segments,
        "nis": nis,
        "separation": separation,
        "warnings": warnings,
        "verdict": reasons or "ok",
    }


def _separation(classical: ClassicalResult) -> dict | None:
    """The separation summary at the epochs with a fix (None without a backward filter):
    inside an outage both filters coast, and there the separation tests the inertial error
    model's covariance (the NEES's question), not the data."""
    if classical.backward is None:
        return None
    records = classical.forward.records
    return separation_summary(forward_backward_separation(
        records, classical.backward, classical.flight.ref), SEPARATION_N_SIGMA,
        offered_fixes(records))


def _worst_axis(separation: dict) -> tuple[float, str] | None:
    axes = [(separation[a]["fraction_outside"], a) for a in "ned"
            if (separation[a]["n_epochs"] or 0) >= SEPARATION_MIN_EPOCHS]
    return max(axes) if axes else None


def _separation_reason(separation: dict) -> str | None:
    worst = _worst_axis(separation)
    if worst is None or worst[0] <= SEPARATION_MAX_FRACTION:
        return None
    fraction, axis = worst
    return (f"the forward and backward filters disagree: their {'NED'['ned'.index(axis)]} "
            f"positions differ by more than {SEPARATION_N_SIGMA:g} sigma at "
            f"{100 * fraction:.0f} % of the epochs, where consistent filters give 0.3 %; the "
            "fixes and the IMU do not fit the filters' model of them (a clock offset or "
            "latency between the GNSS and the IMU, steps in the fixes, or fixes whose errors "
            "are larger than reported)")


def verdict_ok(quality: dict) -> bool:
    return quality["verdict"] == "ok"


def format_quality(quality: dict) -> list[str]:
    """A short console block; times in seconds after the first IMU sample."""
    lines = [f"quality: {'ok' if verdict_ok(quality) else 'NOT TRUSTWORTHY'}"]
    al = quality["alignment"]
    if al:
        lines.append(f"  alignment: {al['method']}, heading from {al['heading_source']}"
                     f"{'' if al.get('heading_resolved', True) else ' (not resolved)'}, "
                     f"confidence {al['confidence']:.2f}, settled at "
                     f"{al['t_aligned']:.1f} s")
    fx = quality["fixes"]
    lines.append(f"  fixes: {fx['used']} used, {fx['rejected']} rejected "
                 f"({fx['rejected_after_alignment']} of {fx['offered_after_alignment']} after "
                 "alignment)")
    nis = quality["nis"]
    if nis.get("n_windows"):
        lines.append(f"  NIS: mean {nis['mean']:.2f} (expected 3) over {nis['n_windows']} "
                     f"windows of {nis['window_s']:g} s; "
                     f"{100 * nis['fraction_windows_above_band']:.0f} % above and "
                     f"{100 * nis['fraction_windows_below_band']:.0f} % below the "
                     f"{100 * nis['band_probability']:.0f} % band")
        if nis["fraction_windows_below_band"] > 0.5:
            # Harmless for the trajectory, but every sigma in the output is too large.
            lines.append("    (the fixes agree with the inertial prediction better than the "
                         "variances the filter gives them, the reported accuracy times "
                         "filter.gnss_reported_scale or filter.gnss_sigma_*: those look "
                         "pessimistic, or the fixes' errors are correlated in time)")
    resets = quality["resets"]
    lines.append("  resets: " + (", ".join(f"{r['t']:.1f} s ({r['cause']})" for r in resets)
                                 if resets else "none"))
    if len(quality["segments"]) > 1:
        lines.append("  segments: " + ", ".join(
            f"{s['start']:.1f}-{s['end']:.1f} s"
            + (" dropped" if s.get("dropped") else "") for s in quality["segments"]))
    if not verdict_ok(quality):
        lines += [f"  reason: {r}" for r in quality["verdict"]]
    return lines


# The GNSS clock offsets the scan tries, beyond the leap seconds (18 s) of GPS time against
# UTC: coarse steps, then half-second steps about the best.
CLOCK_SCAN_S = 20.0
CLOCK_SCAN_STEP_S = 2.0
CLOCK_FINE_STEP_S = 0.5
CLOCK_MIN_OFFSET_S = 0.5
# An offset counts only where the flight navigates after the alignment with these many
# fixes at least: shifted far enough, a short flight's overlap leaves the filters nothing
# to disagree about (its alignment then takes the whole flight, the separation is 0 %).
CLOCK_MIN_FIXES_AFTER_ALIGNMENT = 100


def clock_offset_scan(classical: ClassicalResult, config, stamped: float,
                      progress=None) -> dict | None:
    """For a flight whose forward and backward filters disagree: the GNSS clock offset
    (stamps taken as ``offset_s`` late) at which they agree best, found by running the
    filters again on the fixes shifted by each offset of the scan. An offset counts where
    its verdict is ok with CLOCK_MIN_FIXES_AFTER_ALIGNMENT fixes after the alignment;
    None when no such offset brings the separation within SEPARATION_MAX_FRACTION and
    below half of the stamped one (``stamped``: the run's worst axis fraction). ``config``:
    the FilterConfig of the run. Costs a forward and a backward pass per offset, so it
    runs only on the failure path."""
    flight, outages = classical.flight, classical.outages
    g = flight.gnss

    def worst_at(offset: float) -> float:
        shifted = dataclasses.replace(flight, gnss=dataclasses.replace(g, t=g.t - offset))
        try:
            result = run_classical(shifted, config, outages, methods=("tfs",))
        except ValueError:  # not navigable so shifted (AlignmentError, SegmentError)
            return np.inf
        quality = assemble_quality(result, [], config.gating_probability)
        worst = _worst_axis(quality["separation"])
        if (quality["verdict"] != "ok" or worst is None or quality["fixes"][
                "offered_after_alignment"] < CLOCK_MIN_FIXES_AFTER_ALIGNMENT):
            return np.inf
        return worst[0]

    if progress:
        progress("the two filters disagree: scanning GNSS clock offsets")
    tried = {float(o): worst_at(float(o)) for o in np.arange(
        -CLOCK_SCAN_S, CLOCK_SCAN_S + 1e-9, CLOCK_SCAN_STEP_S)}
    best = min(tried, key=lambda o: (tried[o], abs(o)))
    for o in best + np.arange(-CLOCK_SCAN_STEP_S, CLOCK_SCAN_STEP_S + 1e-9, CLOCK_FINE_STEP_S):
        tried.setdefault(float(o), worst_at(float(o)))
    # Near the true offset the separation is often 0 over a stretch: its middle.
    lowest = min(tried.values())
    ties = sorted(o for o in tried if tried[o] <= lowest)
    best = ties[len(ties) // 2]
    if (abs(best) < CLOCK_MIN_OFFSET_S or lowest > SEPARATION_MAX_FRACTION
            or lowest > 0.5 * stamped):
        return None
    return {"offset_s": best, "fraction_outside": lowest,
            "fraction_outside_as_stamped": stamped, "offsets_tried": len(tried)}


def clock_offset_advice(scan: dict, latency_s: float) -> str:
    """The sentence that follows the separation reason when the scan found an offset."""
    offset = scan["offset_s"]
    fix = (f"if the GNSS clock is off, set filter.gnss_latency_s to {latency_s + offset:.2f}"
           if latency_s + offset >= 0.0 else
           "if the GNSS clock is off, take that offset off the stamps of the GNSS file")
    return (f"the two filters agree when the GNSS stamps are taken as {offset:+.1f} s late "
            f"({100 * scan['fraction_outside']:.1f} % of the epochs beyond "
            f"{SEPARATION_N_SIGMA:g} sigma, against "
            f"{100 * scan['fraction_outside_as_stamped']:.0f} % as stamped): {fix}")


def explain_separation(quality: dict, classical: ClassicalResult, config,
                       progress=None) -> None:
    """When the separation fails the verdict: scan for a GNSS clock offset
    (:func:`clock_offset_scan`), record it as ``quality["gnss_clock_scan"]`` and name it in
    the reason."""
    separation = quality["separation"]
    reason = None if separation is None else _separation_reason(separation)
    if reason is None or reason not in quality["verdict"]:
        return
    scan = clock_offset_scan(classical, config, _worst_axis(separation)[0], progress)
    quality["gnss_clock_scan"] = scan
    if scan is not None:
        advice = clock_offset_advice(scan, config.gnss_latency_s)
        quality["verdict"] = [f"{r}; {advice}" if r == reason else r
                              for r in quality["verdict"]]
