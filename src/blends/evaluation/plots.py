"""Report figures (matplotlib, Agg, PNG at 110 dpi).

Every function takes its data and an output path, writes the PNG atomically and returns the
path. Figures are built on :class:`matplotlib.figure.Figure` with an Agg canvas, never
through pyplot, so no global backend or figure state is touched (safe in workers and
tests). Times are shown in seconds after the flight's first IMU sample; outages are
hatched grey (never a colour a method or its error band uses). A legend lists only what
is drawn: a method without a finite value in a panel gets no line and no entry.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, MaxNLocator

from blends.chisquare import chi2_ppf
from blends.data.flight import Flight
from blends.evaluation.metrics import (
    MethodSeries,
    method_label,
    order_methods,
    position_ned,
)
from blends.evaluation.trajectory_io import atomic_open
from blends.navigation.records import Trajectory

DPI = 110
_COLORS = {"truth": "black", "ekf": "#d62728", "tfs": "#1f77b4", "rtss": "#2ca02c",
           "blends": "#9467bd", "tfs+offset": "#ff7f0e", "px4": "#8c564b",
           "tfs_oracle": "#7f7f7f"}
_EXTRA_COLORS = ("#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")
_OUTAGE_COLOR = "#9a9a9a"
_OUTAGE_HATCH = "///"
Interval = tuple[float, float]
label = method_label
ordered = order_methods


def color(method: str) -> str:
    key = method.lower()
    if key in _COLORS:
        return _COLORS[key]
    return _EXTRA_COLORS[sum(map(ord, key)) % len(_EXTRA_COLORS)]  # stable across runs


# Methods that often coincide get different dash patterns and widths: the TFS is drawn
# wide and underneath, the RTSS dashed and narrow on top, so both stay visible.
_LINES = {"truth": ("-", 2.2), "ekf": ("-", 1.1), "tfs": ("-", 2.6), "rtss": ((0, (4, 2)), 1.5),
          "blends": ("-", 1.4), "tfs+offset": ("-.", 1.3), "px4": (":", 1.6),
          "tfs_oracle": ((0, (1, 1.5)), 1.3)}
_EXTRA_LINES = ("-.", ":", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1)))


def style(method: str):
    """Matplotlib line style of a method (see :data:`_LINES`)."""
    key = method.lower()
    if key in _LINES:
        return _LINES[key][0]
    return _EXTRA_LINES[sum(map(ord, key)) % len(_EXTRA_LINES)]


def line_kw(method: str, width: float = 1.0) -> dict:
    """Colour, dash, width (scaled by ``width``) and z-order of a method's line: wider
    lines lower, so a narrow line on top of a wide one shows both."""
    lw = _LINES.get(method.lower(), (None, 1.2))[1] * width
    # The wide TFS line is lighter, so the RTSS dashes drawn over it stand out.
    alpha = 0.55 if method.lower() == "tfs" else 1.0
    return {"color": color(method), "ls": style(method), "lw": lw, "zorder": 10 - lw,
            "alpha": alpha, "label": label(method)}


def has_finite(values) -> bool:
    return bool(np.any(np.isfinite(np.asarray(values, dtype=float))))


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    return path


def _title(what: str, flight_name: str | None) -> str:
    return f"{flight_name}: {what}" if flight_name else what


def _shade_outages(ax, outages: Sequence[Interval], t0: float, first: bool = True) -> None:
    for i, (a, b) in enumerate(outages):
        ax.axvspan(a - t0, b - t0, facecolor="#ededed", edgecolor=_OUTAGE_COLOR,
                   hatch=_OUTAGE_HATCH, lw=0, zorder=0,
                   label="GNSS outage" if first and i == 0 else None)


# --------------------------------------------------------------------------- (a)


def plot_trajectory(flight: Flight, trajectories: Mapping[str, Trajectory],
                    outages: Sequence[Interval], path: str | os.PathLike) -> Path:
    """North-east plane (whole flight and, with an outage, a zoom on the first one) and
    height above the reference over time, for the truth and every method."""
    t0 = flight.t0
    zoom = bool(outages)
    fig = _figure(16 if zoom else 12, 5.2)
    axes = fig.subplots(1, 3 if zoom else 2, width_ratios=[1, 1, 1.3] if zoom else [1, 1.3])
    ax_ne, ax_h = axes[0], axes[-1]
    truth = flight.truth
    est = {m: position_ned(trajectories[m].x, flight.ref) for m in ordered(trajectories)}

    def draw_ne(ax, sel_truth, sels):
        if truth is not None:
            ax.plot(truth.p_ned[sel_truth, 1], truth.p_ned[sel_truth, 0], color="black",
                    lw=2.2, label="Truth", zorder=1)
            for i, (a, b) in enumerate(outages):  # the truth under the outage, underlaid
                under = (truth.t >= a) & (truth.t < b)
                ax.plot(truth.p_ned[under, 1], truth.p_ned[under, 0], color=_OUTAGE_COLOR,
                        lw=7, alpha=0.6, zorder=0, label="GNSS outage" if i == 0 else None)
        for m, p in est.items():
            ax.plot(p[sels[m], 1], p[sels[m], 0], **line_kw(m))
        ax.set_xlabel("East [m]")
        ax.set_ylabel("North [m]")
        ax.set_aspect("equal", adjustable="datalim")
        # Kilometre-scale coordinates: few ticks, or the labels run into each other.
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.grid(alpha=0.3)

    draw_ne(ax_ne, slice(None), {m: slice(None) for m in est})
    ax_ne.set_title("North-east plane")
    ax_ne.legend(loc="best", fontsize=8)
    if zoom:
        a, b = outages[0]
        pad = 0.25 * (b - a)  # a little context either side of the outage
        tm = (truth.t >= a - pad) & (truth.t < b + pad) if truth is not None else None
        sels = {m: (trajectories[m].t >= a - pad) & (trajectories[m].t < b + pad) for m in est}
        draw_ne(axes[1], tm, sels)
        for m, p in est.items():
            inside = (trajectories[m].t >= a) & (trajectories[m].t < b)
            if np.any(inside):  # mark where each estimate stands when GNSS returns
                axes[1].plot(p[inside, 1][-1], p[inside, 0][-1], "o", color=color(m), ms=5)
        axes[1].set_title(f"Zoom on the outage {a - t0:.1f}-{b - t0:.1f} s "
                          f"({b - a:.0f} s), dots at its end")
    if truth is not None:
        ax_h.plot(truth.t - t0, -truth.p_ned[:, 2], color="black", lw=2.2, label="Truth")
    for m, p in est.items():
        ax_h.plot(trajectories[m].t - t0, -p[:, 2], **line_kw(m))
    _shade_outages(ax_h, outages, t0)
    ax_h.set_xlabel(f"Time since first IMU sample [s] (t0 = {t0:.3f})")
    ax_h.set_ylabel("Height above reference [m]")
    ax_h.set_title("Height")
    ax_h.grid(alpha=0.3)
    ax_h.legend(loc="best", fontsize=8)
    fig.suptitle(_title("trajectory, truth and estimates", flight.name))
    return _save(fig, path)


# --------------------------------------------------------------------------- (b)


def plot_prmse_improvement(flight_metrics: Mapping, path: str | os.PathLike,
                           scope: str = "whole") -> Path:
    """Grouped bars: PRMSE improvement over the reference (EKF) per axis N, E, D, 3D.

    ``flight_metrics`` is one :func:`~blends.evaluation.metrics.evaluate_methods` result;
    ``scope`` is ``"whole"`` (the whole flight) or ``"outage"`` (inside the outages).
    """
    if scope not in ("whole", "outage"):
        raise ValueError(f"scope must be 'whole' or 'outage', not {scope!r}")
    ref = flight_metrics.get("reference")
    axes_keys = ("n", "e", "d", "3d")
    methods = [m for m in ordered(flight_metrics["methods"]) if m != ref]
    fig = _figure(max(8.0, 2.0 + 1.6 * len(methods)), 4.8)
    ax = fig.subplots()
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(axes_keys))
    for i, m in enumerate(methods):
        entry = flight_metrics["methods"][m]
        imp = entry["improvement_pct"] if scope == "whole" else entry["outage"]["improvement_pct"]
        vals = np.array([np.nan if imp is None or imp.get(k) is None else imp[k]
                         for k in axes_keys], dtype=float)
        bars = ax.bar(x + (i - (len(methods) - 1) / 2) * width, np.nan_to_num(vals), width,
                      color=color(m), label=label(m))
        for bar, v in zip(bars, vals, strict=True):
            text = "n/a" if math.isnan(v) else f"{v:.1f}"
            ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        xytext=(0, 3 if bar.get_height() >= 0 else -11),
                        textcoords="offset points", ha="center", fontsize=8)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(x, ["North", "East", "Down", "3D"])
    ax.set_ylabel(f"PRMSE improvement over {label(ref or 'reference')} [%]")
    ax.margins(y=0.15)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    where = "whole flight" if scope == "whole" else "inside the outages"
    ax.set_title(_title(f"PRMSE improvement over {label(ref or 'reference')}\n{where} "
                        "(positive is better)", flight_metrics.get("flight")))
    return _save(fig, path)


# --------------------------------------------------------------------------- (c)


def plot_pci(series: Mapping[str, MethodSeries], path: str | os.PathLike, *, t0: float,
             outages: Sequence[Interval] = (), flight_name: str | None = None,
             reference: str = "ekf") -> Path:
    """PCI over time per method: position block (top) and full 15-state trace (bottom)."""
    fig = _figure(12, 7)
    axes = fig.subplots(2, 1, sharex=True)
    methods = [m for m in ordered(series) if m != reference]
    for ax, attr, what in ((axes[0], "pci_position", "position block, Tr P[dp]"),
                           (axes[1], "pci_full", "full 15-state trace")):
        low = 0.0
        for m in methods:
            s = series[m]
            v = getattr(s, attr)
            if not has_finite(v):  # e.g. an oracle flight: no epoch shared with the EKF
                continue
            ax.plot(s.t - t0, v, **line_kw(m))
            low = min(low, float(np.nanmin(v)))
        _shade_outages(ax, outages, t0, first=ax is axes[0])
        ax.axhline(0.0, color="black", lw=0.8)
        # Keep the informative 0..100 range legible when one method is far worse.
        bottom = max(low - 5.0, -100.0)
        ax.set_ylim(bottom, 100.0)
        if low < -100.0:
            ax.text(0.01, 0.03, f"clipped at -100 % (min {low:.0f} %)", transform=ax.transAxes,
                    fontsize=8)
        ax.set_ylabel("PCI [%]")
        ax.set_title(f"PCI against {label(reference)}, {what}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=9)
    axes[1].set_xlabel("Time since first IMU sample [s]")
    fig.suptitle(_title("percent covariance improvement (higher is better)", flight_name))
    return _save(fig, path)


# --------------------------------------------------------------------------- (d)


def plot_position_errors(series: Mapping[str, MethodSeries], path: str | os.PathLike, *,
                         t0: float, outages: Sequence[Interval] = (),
                         flight_name: str | None = None,
                         methods: Sequence[str] | None = None) -> Path:
    """Grid: one row per method, columns N, E, D; error (estimate - truth) and +-3 sigma."""
    methods = ordered(methods if methods is not None else series)
    fig = _figure(14, 1.0 + 2.3 * max(len(methods), 1))
    axes = np.atleast_2d(fig.subplots(len(methods), 3, sharex=True, squeeze=False))
    for r, m in enumerate(methods):
        s = series[m]
        tt = s.t - t0
        for c, name in enumerate(("North", "East", "Down")):
            ax = axes[r, c]
            e = s.e_ned[:, c]
            band = np.where(s.scored, 3.0 * s.sigma_ned[:, c], np.nan)
            ax.fill_between(tt, -band, band, color=color(m), alpha=0.18, lw=0,
                            label="±3σ")
            ax.plot(tt, e, color=color(m), lw=1.0, label="error", zorder=3)
            _shade_outages(ax, outages, t0)
            ax.axhline(0.0, color="black", lw=0.6)
            ax.grid(alpha=0.3)
            finite = np.concatenate([e[np.isfinite(e)], band[np.isfinite(band)]])
            if finite.size:  # bound the view by errors and sigmas, not by start-up transients
                lim = 1.1 * float(np.percentile(np.abs(finite), 99.5))
                ax.set_ylim(-lim if lim > 0 else -1, lim if lim > 0 else 1)
            if r == 0:
                ax.set_title(name)
            if c == 0:
                ax.set_ylabel(f"{label(m)} error [m]")
            if r == len(methods) - 1:
                ax.set_xlabel("Time since first IMU sample [s]")
            if r == 0 and c == 2:
                ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(_title("position error (estimate - truth) with ±3σ bounds", flight_name))
    return _save(fig, path)


# --------------------------------------------------------------------------- (e)


def plot_outage_error_vs_length(errors: Mapping[float, Mapping[str, Sequence[float]]],
                                path: str | os.PathLike, *,
                                ylabel: str = "max horizontal error in the outage [m]",
                                title: str | None = None) -> Path:
    """Error inside the outage against outage length, per method, on a log scale.

    ``errors``: ``{outage length [s]: {method: [value per placement]}}``, e.g. from
    :func:`blends.evaluation.metrics.outage_error_by_length`. Each placement is a dot; the
    marker is the median over placements and the bar spans the 10th to 90th percentile
    (a spread that stays positive on the log axis, unlike mean ± std).
    """
    lengths = sorted(float(k) for k in errors)
    methods = ordered({m for v in errors.values() for m in v})
    fig = _figure(9, 5)
    ax = fig.subplots()
    span = max(lengths) if lengths else 1.0
    offset = 0.012 * span  # methods side by side at each length
    n_max = 0
    for i, m in enumerate(methods):
        xs, mid, lo, hi = [], [], [], []
        dx = (i - (len(methods) - 1) / 2) * offset  # separate overlapping bars
        for L in lengths:
            vals = np.asarray([v for v in _lookup(errors, L).get(m, []) if v is not None],
                              dtype=float)
            vals = vals[np.isfinite(vals) & (vals > 0)]
            if vals.size == 0:
                continue
            n_max = max(n_max, vals.size)
            q10, q50, q90 = np.percentile(vals, [10, 50, 90])
            xs.append(L + dx)
            mid.append(q50)
            lo.append(q50 - q10)
            hi.append(q90 - q50)
            ax.plot(np.full(vals.size, L + dx), vals, ".", color=color(m), alpha=0.35, ms=4,
                    zorder=1)
        if xs:
            kw = line_kw(m)
            kw["lw"] = 1.4
            ax.errorbar(xs, mid, yerr=[lo, hi], marker="o", capsize=4, **kw)
    ax.set_yscale("log")
    # 0.5, 2, 60 rather than 5x10^-1; minor labels at 2 and 5 only, or they crowd.
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(
        lambda v, _pos: f"{v:g}" if v > 0 and round(v / 10 ** math.floor(math.log10(v)))
        in (2, 5) else ""))
    ax.set_xticks(lengths, [f"{L:g}" for L in lengths])
    if lengths:
        pad = 0.08 * span + offset * len(methods)
        ax.set_xlim(min(lengths) - pad, max(lengths) + pad)
    ax.set_xlabel("Outage length [s]")
    ax.set_ylabel(ylabel + " (log scale)")
    ax.grid(alpha=0.3, which="both")
    if methods:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
    ax.set_title((title or "Error inside the outage against its length")
                 + f"\nmarker: median over up to {n_max} placements; bar: 10th-90th "
                   "percentile; dots: single placements", fontsize=10)
    return _save(fig, path)


def _lookup(drifts, length: float):
    for k, v in drifts.items():
        if float(k) == length:
            return v
    return {}


# --------------------------------------------------------------------------- (f)


def plot_nees(series: Mapping[str, MethodSeries], path: str | os.PathLike, *, t0: float,
              outages: Sequence[Interval] = (), flight_name: str | None = None,
              block: str = "position", probability: float = 0.95) -> Path:
    """NEES over time per method (log scale) with the per-epoch chi-square band, the dof
    line and the method's mean against the band for the mean over its epochs."""
    attr, dof = {"position": ("nees_position", 3), "attitude": ("nees_attitude", 3),
                 "nav9": ("nees_nav", 9)}[block]
    methods = [m for m in ordered(series)
               if getattr(series[m], attr) is not None and has_finite(getattr(series[m], attr))]
    fig = _figure(12, 1.2 + 2.2 * max(len(methods), 1))
    axes = fig.subplots(max(len(methods), 1), 1, sharex=True, squeeze=False)[:, 0]
    a = (1 - probability) / 2
    lo, hi = chi2_ppf([a, 1 - a], dof)
    for ax, m in zip(axes, methods, strict=False):
        s = series[m]
        v = getattr(s, attr)
        tt = s.t - t0
        ax.axhspan(lo, hi, color="grey", alpha=0.15, lw=0,
                   label=f"{probability:.0%} band of one epoch, chi2({dof})")
        ax.axhline(dof, color="black", lw=0.8, ls=":", label=f"dof = {dof}")
        ax.plot(tt, np.clip(v, 1e-3, None), color=color(m), lw=0.9, label="NEES")
        f = v[np.isfinite(v)]
        head = label(m)
        if f.size:
            mean = float(f.mean())
            blo, bhi = chi2_ppf([a, 1 - a], f.size * dof) / f.size
            ok = "inside" if blo <= mean <= bhi else "outside"
            ax.axhline(mean, color=color(m), lw=1.4, ls="--", label="mean NEES")
            head += (f": mean {mean:.2f}, {ok} the {probability:.0%} band for the mean "
                     f"[{blo:.2f}, {bhi:.2f}] over {f.size} epochs")
        ax.set_title(head, fontsize=10)
        _shade_outages(ax, outages, t0)
        ax.set_yscale("log")
        ax.set_ylabel(f"NEES ({dof} dof)")
        ax.grid(alpha=0.3, which="major")
    if methods:
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8)
    axes[-1].set_xlabel("Time since first IMU sample [s]")
    fig.suptitle(_title(f"NEES of the {block} (consistent: near {dof})", flight_name))
    return _save(fig, path)


# --------------------------------------------------------------------------- (g)


def plot_monte_carlo(values: Mapping[str, Sequence[float]], path: str | os.PathLike, *,
                     ylabel: str = "3D PRMSE [m]", title: str | None = None,
                     flight_name: str | None = None) -> Path:
    """Box plot with the individual runs as points (one per outage placement), per method."""
    methods = [m for m in ordered(values) if len(values[m])]
    fig = _figure(max(6.0, 1.5 + 1.5 * len(methods)), 5)
    ax = fig.subplots()
    data = [np.asarray(values[m], dtype=float) for m in methods]
    data = [d[np.isfinite(d)] for d in data]
    bp = ax.boxplot(data, positions=np.arange(len(methods)), widths=0.5, showfliers=False,
                    patch_artist=True, medianprops={"color": "black"})
    for patch, m in zip(bp["boxes"], methods, strict=True):
        patch.set_facecolor(color(m))
        patch.set_alpha(0.35)
    rng = np.random.default_rng(0)  # fixed jitter: the same inputs give the same picture
    for i, (m, d) in enumerate(zip(methods, data, strict=True)):
        ax.plot(i + rng.uniform(-0.15, 0.15, d.size), d, "o", color=color(m), ms=4, alpha=0.8)
    n = max((d.size for d in data), default=0)
    ax.set_xticks(np.arange(len(methods)), [label(m) for m in methods])
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(_title(title or f"Monte Carlo over outage placements ({n} runs)",
                        flight_name))
    return _save(fig, path)


# --------------------------------------------------------------------------- (h)


def plot_separation(separation, path: str | os.PathLike, *, t0: float,
                    outages: Sequence[Interval] = (), flight_name: str | None = None,
                    n_sigma: float = 3.0) -> Path:
    """Forward minus backward filter position per axis against its combined ±3σ, epochs
    outside marked: a check that needs no truth (see
    :mod:`blends.evaluation.separation`)."""
    fig = _figure(12, 7.5)
    axes = fig.subplots(3, 1, sharex=True)
    tt = separation.t - t0
    outside = separation.outside(n_sigma)
    for c, (ax, name) in enumerate(zip(axes, ("North", "East", "Down"), strict=True)):
        d, band = separation.diff_ned[:, c], n_sigma * separation.sigma_ned[:, c]
        _shade_outages(ax, outages, t0, first=c == 0)
        ax.fill_between(tt, -band, band, color="#1f77b4", alpha=0.2, lw=0, zorder=1,
                        label=f"±{n_sigma:g}σ combined (forward and backward)")
        ax.plot(tt, d, color="black", lw=0.9, zorder=3, label="forward - backward")
        out = outside[:, c]
        if np.any(out):
            ax.plot(tt[out], d[out], "x", color="#d62728", ms=5, zorder=4,
                    label=f"outside ±{n_sigma:g}σ")
        ax.axhline(0.0, color="black", lw=0.6)
        finite = np.abs(d[np.isfinite(d)])
        if finite.size:  # the diffuse backward sigma at the end must not flatten the view
            lim = 1.5 * max(float(np.percentile(finite, 99.5)),
                            float(np.nanpercentile(band, 50)))
            ax.set_ylim(-lim, lim)
        frac = 100.0 * np.count_nonzero(out) / max(int(np.count_nonzero(np.isfinite(d))), 1)
        ax.set_ylabel(f"{name} [m]")
        ax.set_title(f"{name}: {np.count_nonzero(out)} epochs ({frac:.1f} %) outside "
                     f"±{n_sigma:g}σ", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8)
    axes[-1].set_xlabel("Time since first IMU sample [s]")
    fig.suptitle(_title("forward/backward filter separation (no truth needed; about 0.3 % "
                        "of epochs outside 3σ if both are consistent)", flight_name))
    return _save(fig, path)
