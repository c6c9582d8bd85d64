"""The interactive map page of the trajectories: one self-contained HTML file.

plotly.js is inlined (once, for all flights), so the page opens without internet. Map
tiles would need it, so the tracks are drawn on the run's local east/north axes in
metres about its reference point (equal scale), with latitude, longitude and height in
the hover text, beside the height over time. Legend entries toggle a method in both
panels; the mouse wheel zooms, dragging pans, a double click resets the view.
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgb

from blends.evaluation.metrics import method_label, order_methods
from blends.evaluation.plots import line_kw
from blends.evaluation.trajectory_io import atomic_open

# Points per trace kept for the browser (an hour at 5 Hz is 18000 epochs per method).
MAX_POINTS = 5000
_DASH = {"-": "solid", "--": "dash", "-.": "dashdot", ":": "dot"}


@dataclasses.dataclass
class FlightTracks:
    """What the page shows of one flight.

    tracks   ``{method: columns}`` with at least t, lat, lon, alt, p_n, p_e, p_d and the
             sigma_* columns, in the trajectory CSV's units (degrees, metres), e.g. from
             :func:`~blends.evaluation.trajectory_io.trajectory_columns`
    truth    the same columns for the ground truth (sigmas not needed), or None
    outages  absolute (start, end) times; t0 the flight's first IMU sample
    """

    name: str
    t0: float
    tracks: Mapping[str, Mapping[str, np.ndarray]]
    truth: Mapping[str, np.ndarray] | None = None
    outages: Sequence[tuple[float, float]] = ()


def truth_columns(flight) -> dict[str, np.ndarray] | None:
    """The flight's ground truth as map-page columns (None without truth)."""
    from blends.navigation import earth

    truth = flight.truth
    if truth is None:
        return None
    lat, lon, h = earth.ned_to_geodetic(truth.p_ned, flight.ref)
    return {"t": truth.t, "lat": np.degrees(lat), "lon": np.degrees(lon), "alt": h,
            "p_n": truth.p_ned[:, 0], "p_e": truth.p_ned[:, 1], "p_d": truth.p_ned[:, 2]}


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_POINTS))


def _style(method: str) -> dict:
    kw = line_kw(method)
    width = 1.6 * kw["lw"]
    if isinstance(kw["ls"], str):
        dash = _DASH.get(kw["ls"], "longdashdot")
    else:  # matplotlib's (offset, (on, off, ...)) in line widths -> plotly's pixel list
        dash = ",".join(f"{v * width:g}px" for v in kw["ls"][1])
    r, g, b = (round(255 * c) for c in to_rgb(kw["color"]))
    return {"color": f"rgba({r},{g},{b},{kw['alpha']})", "dash": dash, "width": width}


def _hover(cols: Mapping[str, np.ndarray], t0: float, sel, with_sigma: bool) -> list[str]:
    parts = [f"t = {t - t0:.1f} s<br>lat {la:.7f}°, lon {lo:.7f}°<br>height {h:.2f} m"
             for t, la, lo, h in zip(cols["t"][sel], cols["lat"][sel], cols["lon"][sel],
                                     cols["alt"][sel], strict=True)]
    if with_sigma:
        sig = np.column_stack([cols[f"sigma_{a}"][sel] for a in "ned"])
        parts = [f"{p}<br>σ N/E/D {s[0]:.2f}/{s[1]:.2f}/{s[2]:.2f} m"
                 for p, s in zip(parts, sig, strict=True)]
    return parts


def flight_figure(flight: FlightTracks):
    """The plotly figure of one flight: north-east plane and height over time."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, column_widths=[0.58, 0.42], horizontal_spacing=0.08,
                        subplot_titles=("North-east plane [m about the reference point]",
                                        "Height above the reference [m]"))
    series = []
    if flight.truth is not None:
        series.append(("truth", "Truth", flight.truth, {"color": "black", "dash": "solid",
                                                         "width": 3.0}, False))
    for m in order_methods(flight.tracks):
        series.append((m, method_label(m), flight.tracks[m], _style(m), True))
    for key, name, cols, style, with_sigma in series:
        sel = slice(None, None, _stride(cols["t"].size))
        hover = [f"<b>{html.escape(name)}</b><br>{h}"
                 for h in _hover(cols, flight.t0, sel, with_sigma)]
        common = {"name": name, "legendgroup": key, "line": style, "mode": "lines",
                  "hovertext": hover, "hoverinfo": "text"}
        fig.add_trace(go.Scatter(x=cols["p_e"][sel], y=cols["p_n"][sel], **common),
                      row=1, col=1)
        fig.add_trace(go.Scatter(x=cols["t"][sel] - flight.t0, y=-cols["p_d"][sel],
                                 showlegend=False, **common), row=1, col=2)
    for i, (a, b) in enumerate(flight.outages):
        fig.add_vrect(x0=a - flight.t0, x1=b - flight.t0, fillcolor="#9a9a9a", opacity=0.25,
                      line_width=0, row=1, col=2)
        if flight.truth is not None:  # the truth under the outage, highlighted on the map
            t = flight.truth["t"]
            under = (t >= a) & (t < b)
            fig.add_trace(go.Scatter(
                x=flight.truth["p_e"][under], y=flight.truth["p_n"][under], mode="lines",
                name="GNSS outage (truth)", legendgroup="outage", showlegend=i == 0,
                line={"color": "#9a9a9a", "width": 12}, opacity=0.5, hoverinfo="skip"),
                row=1, col=1)
    fig.update_xaxes(title_text="East [m]", row=1, col=1)
    fig.update_yaxes(title_text="North [m]", scaleanchor="x", scaleratio=1, row=1, col=1)
    fig.update_xaxes(title_text="Time since the first IMU sample [s]", row=1, col=2)
    fig.update_layout(title=f"{flight.name}", height=640, template="plotly_white",
                      legend={"orientation": "h", "y": -0.15}, margin={"t": 70, "b": 40},
                      hovermode="closest")
    return fig


def write_map_page(path: str | os.PathLike, flights: Sequence[FlightTracks],
                   title: str = "BLENDS trajectories") -> Path:
    """Write the page (atomically); plotly.js is inlined once."""
    parts = []
    for i, flight in enumerate(flights):
        fig = flight_figure(flight)
        parts.append(fig.to_html(full_html=False, include_plotlyjs=i == 0,
                                 config={"scrollZoom": True, "displaylogo": False,
                                         "responsive": True}))
    body = "\n".join(f"<section>{p}</section>" for p in parts)
    doc = (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
           f"<title>{html.escape(title)}</title><style>body{{font-family:system-ui,sans-serif;"
           f"margin:1em auto;max-width:1400px;padding:0 1em;color:#222}}"
           f"section{{margin-bottom:2em}}</style></head><body><h1>{html.escape(title)}</h1>"
           "<p>Local east/north metres about each run's reference point (no map tiles, so "
           "the page works offline). Click a legend entry to hide or show a method; wheel "
           "to zoom, drag to pan, double-click to reset. Grey: the GNSS outages.</p>"
           f"{body}</body></html>")
    path = Path(path)
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(doc)
    return path
