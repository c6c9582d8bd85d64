"""The report: ``metrics.json``, ``report.md`` and a self-contained ``report.html``.

All three come from one list of blocks (headings, paragraphs, links, tables, figures and
folded sections), so the Markdown and the HTML always say the same. The order is what a
reader wants first: the headline tables, the figures, the detailed tables, the timings,
the definitions, and last the configuration, folded. Tables mark the best value per column and
flight in bold (lowest PRMSE or drift); methods whose key contains ``oracle`` are shown
but never marked best: the oracle is a bound, not a competitor. The HTML embeds figures
as base64 PNG and uses inline CSS only.

Inputs
------
metrics
    ``{"flights": {flight: evaluate_methods(...) result}, ...}``; a mapping of flight
    name to per-flight results without the ``"flights"`` level is accepted too. Other
    top-level keys are copied to ``metrics.json`` unchanged.
monte_carlo
    ``{flight: summarize_runs(...)}`` or one ``summarize_runs(...)`` result (all flights).
outage_lengths
    ``summarize_outage_lengths(...)`` (``{"10": summary, ...}``) or ``{flight: that}``.
timings
    Wall times in seconds, any nesting (``{stage: s}`` or ``{flight: {stage: s}}``).
config_echo
    The human-unit configuration (:func:`blends.config.to_dict`); key suffixes such as
    ``_deg_h`` or ``_m`` name the unit and are shown as a unit column.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as _dt
import html
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from blends.evaluation.metrics import method_label, order_methods, to_jsonable
from blends.evaluation.trajectory_io import atomic_open

_DASH = "–"
# The outage figures: errors against the truth, not drift from the outage start.
_MAX_ERR = "max horiz. error in outage [m]"
_FINAL_ERR = "horiz. error at outage end [m]"


# --------------------------------------------------------------------------- blocks


@dataclasses.dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    bold: set[tuple[int, int]] = dataclasses.field(default_factory=set)
    caption: str = ""


@dataclasses.dataclass
class Heading:
    text: str
    level: int = 2


@dataclasses.dataclass
class Paragraph:
    text: str


@dataclasses.dataclass
class FigureRef:
    name: str
    path: Path | None  # None: the file is missing


@dataclasses.dataclass
class Link:
    text: str
    href: str  # relative to the report folder


@dataclasses.dataclass
class Details:
    """A folded section (HTML and GitHub Markdown ``<details>``)."""

    summary: str
    blocks: list


def _f(v, nd: int = 3, signed: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return _DASH
    return f"{v:+.{nd}f}" if signed else f"{v:.{nd}f}"


def _pm(d: Mapping | None, nd: int = 3) -> str:
    """``mean ± std`` of a :func:`~blends.evaluation.metrics.describe` dict."""
    if not d or d.get("mean") is None:
        return _DASH
    std = d.get("std")
    return f"{d['mean']:.{nd}f} ± {std:.{nd}f}" if std is not None else f"{d['mean']:.{nd}f}"


def _is_oracle(method: str) -> bool:
    return "oracle" in method.lower()


def _mark_best(table: Table, row_methods: list[str], cols: Sequence[int],
               values: list[list[float | None]], lower_is_better: bool = True) -> None:
    """Bold the best value per column among ``row_methods`` (ties at display precision all
    marked). ``values[r][j]`` is the raw value of row r at ``cols[j]``."""
    for j, c in enumerate(cols):
        cand = [(table.rows[r][c], values[r][j]) for r in range(len(row_methods))
                if not _is_oracle(row_methods[r]) and values[r][j] is not None
                and math.isfinite(values[r][j])]
        if not cand:
            continue
        best = (min if lower_is_better else max)(v for _, v in cand)
        best_text = next(t for t, v in cand if v == best)
        for r in range(len(row_methods)):
            if not _is_oracle(row_methods[r]) and table.rows[r][c] == best_text:
                table.bold.add((r, c))


def _merge(tables: list[tuple[str, Table]], header: list[str]) -> Table:
    """Stack per-flight tables under one header, with the flight in the first column."""
    out = Table(["Flight", *header], [])
    for flight, t in tables:
        base = len(out.rows)
        for r, row in enumerate(t.rows):
            out.rows.append([flight if r == 0 else "", *row])
        out.bold |= {(base + r, c + 1) for r, c in t.bold}
    return out


# --------------------------------------------------------------------------- inputs


def _flights(metrics: Mapping) -> dict[str, Mapping]:
    if "flights" in metrics:
        return dict(metrics["flights"])
    if metrics and all(isinstance(v, Mapping) and "methods" in v for v in metrics.values()):
        return dict(metrics)
    if "methods" in metrics:  # one evaluate_methods result
        return {metrics.get("flight", "flight"): metrics}
    raise ValueError("metrics: expected {'flights': {name: evaluate_methods(...)}}")


def _monte_carlo_groups(mc: Mapping | None) -> dict[str, Mapping]:
    """``{group: summarize_runs(...)}``; one bare summary becomes the group "all flights"."""
    if not mc:
        return {}
    return {"all flights": mc} if "n_runs" in mc else dict(mc)


def _length_groups(ol: Mapping | None) -> dict[str, Mapping]:
    """``{group: {length: summary}}``; a bare ``{length: summary}`` becomes "all flights"."""
    if not ol:
        return {}
    if all(isinstance(v, Mapping) and "n_runs" in v for v in ol.values()):
        return {"all flights": ol}
    return dict(ol)


# --------------------------------------------------------------------------- tables


def paper_table(metrics: Mapping) -> Table:
    """PRMSE N, E, D, 3D per flight and method (best in bold) and the improvement over
    the reference in percent (the seed paper's table, extended)."""
    parts = []
    for flight, fm in _flights(metrics).items():
        methods = order_methods(fm["methods"])
        t = Table([], [])
        vals = []
        for m in methods:
            e = fm["methods"][m]
            p, imp = e["prmse"], e.get("improvement_pct") or {}
            t.rows.append([method_label(m), *(_f(p.get(k)) for k in ("n", "e", "d", "3d")),
                           *(_f(imp.get(k), 1, signed=True) for k in ("n", "e", "d", "3d"))])
            vals.append([p.get(k) for k in ("n", "e", "d", "3d")])
        _mark_best(t, methods, [1, 2, 3, 4], vals)
        parts.append((flight, t))
    ref = next((fm.get("reference") for fm in _flights(metrics).values()), None)
    r = method_label(ref) if ref else "reference"
    return _merge(parts, ["Method", "N [m]", "E [m]", "D [m]", "3D [m]",
                          f"ΔN vs {r} [%]", f"ΔE vs {r} [%]", f"ΔD vs {r} [%]",
                          f"Δ3D vs {r} [%]"])


def outage_table(metrics: Mapping) -> Table:
    parts = []
    for flight, fm in _flights(metrics).items():
        methods = order_methods(fm["methods"])
        t = Table([], [])
        vals = []
        for m in methods:
            o = fm["methods"][m]["outage"]
            p, imp = o["prmse"], o.get("improvement_pct") or {}
            row = [p.get("n"), p.get("e"), p.get("d"), p.get("3d"),
                   o.get("max_horizontal_error_m"), o.get("mean_final_horizontal_error_m")]
            t.rows.append([method_label(m), *(_f(v) for v in row),
                           _f(imp.get("3d"), 1, signed=True), str(p.get("n_epochs", 0))])
            vals.append(row)
        _mark_best(t, methods, [1, 2, 3, 4, 5, 6], vals)
        parts.append((flight, t))
    return _merge(parts, ["Method", "N [m]", "E [m]", "D [m]", "3D [m]",
                          _MAX_ERR, _FINAL_ERR, "Δ3D [%]", "epochs"])


def per_outage_table(metrics: Mapping) -> Table | None:
    """One row per outage and method; only worth showing with several outages."""
    rows, bold = [], set()
    for flight, fm in _flights(metrics).items():
        outs = fm.get("outages") or []
        if len(outs) < 2:
            continue
        for i, o in enumerate(outs):
            methods = order_methods(fm["methods"])
            t = Table([], [])
            vals = []
            for m in methods:
                po = fm["methods"][m]["outage"]["per_outage"][i]
                row = [po["prmse"].get("3d"), po.get("max_horizontal_error_m"),
                       po.get("final_horizontal_error_m")]
                t.rows.append([method_label(m), *(_f(v) for v in row)])
                vals.append(row)
            _mark_best(t, methods, [1, 2, 3], vals)
            base = len(rows)
            where = f"{o['start_after_t0_s']:.1f} s + {o['duration_s']:.1f} s"
            for r, row in enumerate(t.rows):
                rows.append([flight if r == 0 else "", where if r == 0 else "", *row])
            bold |= {(base + r, c + 2) for r, c in t.bold}
    if not rows:
        return None
    return Table(["Flight", "Outage (start after t0 + length)", "Method", "3D PRMSE [m]",
                  _MAX_ERR, _FINAL_ERR], rows, bold)


def pci_table(metrics: Mapping) -> Table:
    parts = []
    for flight, fm in _flights(metrics).items():
        ref = fm.get("reference")
        methods = [m for m in order_methods(fm["methods"]) if m != ref]
        t = Table([], [])
        vals = []
        for m in methods:
            pc = fm["methods"][m].get("pci") or {}
            pos, full = pc.get("position") or {}, pc.get("full") or {}
            row = [pos.get("mean"), pos.get("median"), pos.get("min"), pos.get("mean_outage"),
                   full.get("mean"), full.get("mean_outage")]
            t.rows.append([method_label(m), *(_f(v, 1) for v in row)])
            vals.append(row)
        _mark_best(t, methods, [1, 2, 3, 4, 5, 6], vals, lower_is_better=False)
        parts.append((flight, t))
    return _merge(parts, ["Method", "pos. mean [%]", "pos. median [%]", "pos. min [%]",
                          "pos. in outage [%]", "full mean [%]", "full in outage [%]"])


def nees_table(metrics: Mapping) -> Table:
    rows = []
    for flight, fm in _flights(metrics).items():
        for i, m in enumerate(order_methods(fm["methods"])):
            n = fm["methods"][m]["nees"]
            pos, att, nav = n.get("position") or {}, n.get("attitude") or {}, n.get("nav9")
            band = pos.get("band95") or [None, None]
            verdict = {True: "yes", False: "no"}.get(pos.get("consistent"), _DASH)
            rows.append([flight if i == 0 else "", method_label(m), _f(pos.get("mean"), 2),
                         f"[{_f(band[0], 2)}, {_f(band[1], 2)}]", verdict,
                         _f(100 * pos["fraction_in_epoch_band"], 0)
                         if pos.get("fraction_in_epoch_band") is not None else _DASH,
                         _f((n.get("position_outage") or {}).get("mean"), 2),
                         _f(att.get("mean"), 2),
                         _f(nav.get("mean"), 2) if nav else "no truth velocity",
                         str(pos.get("n_not_pd", _DASH))])
    return Table(["Flight", "Method", "position (3 dof) mean", "95 % band for the mean",
                  "inside", "epochs in 1-epoch band [%]", "position in outage",
                  "attitude (3 dof) mean", "dp, dv, psi (9 dof) mean",
                  "epochs with P not PD"], rows)


def monte_carlo_table(monte_carlo: Mapping) -> Table:
    parts = []
    figures = ("prmse_3d", "outage_prmse_3d", "outage_max_horizontal_error_m",
               "improvement_3d_pct", "pci_position_mean")
    for group, summary in _monte_carlo_groups(monte_carlo).items():
        methods = order_methods(summary["methods"])
        t = Table([], [])
        vals = []
        for m in methods:
            d = summary["methods"][m]
            t.rows.append([method_label(m), str(summary["n_runs"]),
                           *(_pm(d.get(k), 1 if k.endswith("pct") or k.startswith("pci")
                                 else 3) for k in figures)])
            vals.append([(d.get(k) or {}).get("mean") for k in figures[:3]])
        _mark_best(t, methods, [2, 3, 4], vals)
        parts.append((group, t))
    return _merge(parts, ["Method", "runs", "3D PRMSE [m]", "3D PRMSE in outage [m]",
                          _MAX_ERR, "Δ3D vs EKF [%]", "PCI position [%]"])


def outage_length_table(outage_lengths: Mapping) -> Table:
    rows, bold = [], set()
    for group, by_len in _length_groups(outage_lengths).items():
        first_group_row = True
        for length, summary in sorted(by_len.items(), key=lambda kv: float(kv[0])):
            methods = order_methods(summary["methods"])
            t = Table([], [])
            vals = []
            for m in methods:
                d = summary["methods"][m]
                t.rows.append([method_label(m), str(summary["n_runs"]),
                               _pm(d.get("outage_max_horizontal_error_m")),
                               _pm(d.get("outage_final_horizontal_error_m")),
                               _pm(d.get("outage_prmse_3d"))])
                vals.append([(d.get(k) or {}).get("mean") for k in (
                    "outage_max_horizontal_error_m", "outage_final_horizontal_error_m",
                    "outage_prmse_3d")])
            _mark_best(t, methods, [2, 3, 4], vals)
            base = len(rows)
            for r, row in enumerate(t.rows):
                rows.append([group if first_group_row and r == 0 else "",
                             f"{float(length):g}" if r == 0 else "", *row])
                first_group_row = False
            bold |= {(base + r, c + 2) for r, c in t.bold}
    return Table(["Flights", "Outage [s]", "Method", "runs", _MAX_ERR, _FINAL_ERR,
                  "3D PRMSE in outage [m]"], rows, bold)


def _flatten(d, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    if isinstance(d, Mapping):
        for k, v in d.items():
            out += _flatten(v, f"{prefix}.{k}" if prefix else str(k))
    else:
        out.append((prefix, d))
    return out


def timing_table(timings: Mapping) -> Table:
    rows = [[k, _f(v, 3) if isinstance(v, (int, float)) else str(v)]
            for k, v in _flatten(timings)]
    return Table(["Stage", "Wall time [s]"], rows)


# Key suffix -> unit shown in the configuration echo. The longest matching suffix wins,
# so "_rad_s" (rad/s) is never read as "_s" (s).
_UNITS = {
    "_deg_rt_h": "deg/√h", "_m_s_rt_h": "m/s/√h", "_deg_h": "deg/h", "_deg_s": "deg/s",
    "_rad_s": "rad/s", "_rad_s2": "rad/s²", "_m_s2": "m/s²", "_m_s": "m/s", "_deg": "deg",
    "_rad": "rad", "_mg": "mg", "_hz": "Hz", "_pct": "%", "_km": "km", "_m": "m",
    "_ms": "ms", "_s": "s",
}


def config_unit(key: str) -> str:
    """The unit a configuration key's suffix names ('' for a plain number)."""
    leaf = key.rsplit(".", 1)[-1]
    hits = [suffix for suffix in _UNITS if leaf.endswith(suffix)]
    return _UNITS[max(hits, key=len)] if hits else ""


def _config_value(v) -> str:
    # str(float) is the shortest text that reads back as the same number: every digit
    # the user gave, none invented (30.599929, 0.0008, 1633500000.0).
    return str(v)


def config_table(config_echo: Mapping) -> Table:
    rows = []
    for key, value in _flatten(config_echo):
        unit = config_unit(key)
        if isinstance(value, float):
            text = _config_value(value)
        elif isinstance(value, (list, tuple)):
            text = "(" + ", ".join(_config_value(v) for v in value) + ")"
        elif value is None:
            text = "none"
        else:
            text = str(value)
        rows.append([key, text, unit])
    return Table(["Setting", "Value", "Unit"], rows)


# --------------------------------------------------------------------------- document

_DEFINITIONS = (
    "PRMSE per axis is sqrt(mean(e_i^2)) of the position error e = estimate - truth in local "
    "NED metres about the run's reference point; 3D is sqrt(mean(|e|^2)) (seed paper eq. 1), "
    "so 3D^2 = N^2 + E^2 + D^2. Only epochs inside the truth span are scored. "
    "Improvement is 100 (PRMSE_EKF - PRMSE) / PRMSE_EKF: positive is better. "
    "Outages are half-open [start, end); inside them the horizontal error norm |e_NE| is "
    "reported as its maximum and its value at the last epoch before GNSS returns (errors "
    "against the truth, not growth from the outage start). "
    "The forward/backward separation is the forward minus the backward filter position "
    "(each from its own data) against the sum of their covariances; about 0.3 % of "
    "epochs fall outside 3 sigma when both filters are consistent; it needs no truth. "
    "PCI is 100 (Tr P_EKF - Tr P) / Tr P_EKF per epoch, on the position block (unit "
    "consistent) and on the full 15-state trace (the paper's formula, mixing units). "
    "NEES uses the error state boxminus(truth, estimate) against P; the band for the mean "
    "assumes independent epochs, which filter errors are not, so it is optimistic; the "
    "fraction of epochs inside the single-epoch band is shown beside it. "
    "Bold: best per column and flight; oracle rows are bounds and never marked."
)


def separation_table(metrics: Mapping) -> Table | None:
    """Forward/backward separation per flight and axis (from ``separation_summary``)."""
    rows = []
    for flight, fm in _flights(metrics).items():
        sep = fm.get("separation")
        if not sep:
            continue
        for i, axis in enumerate("ned"):
            a = sep.get(axis) or {}
            frac = a.get("fraction_outside")
            rows.append([flight if i == 0 else "", axis.upper(), str(a.get("n_epochs", 0)),
                         _f(None if frac is None else 100 * frac, 2),
                         _f(a.get("max_normalized"), 1), _f(a.get("rms_m"), 3)])
    if not rows:
        return None
    return Table(["Flight", "Axis", "epochs", "outside ±3σ [%]", "max |d|/σ", "RMS d [m]"],
                 rows, caption="d = forward - backward filter position")


def build_blocks(metrics: Mapping, figures: Mapping[str, os.PathLike | str],
                 config_echo: Mapping, *, monte_carlo: Mapping | None = None,
                 outage_lengths: Mapping | None = None, timings: Mapping | None = None,
                 feature_set: str | None = None, title: str = "BLENDS evaluation report",
                 notes: Sequence[str] = (), links: Mapping[str, str] | None = None,
                 sections: Sequence[tuple[str, object]] = ()) -> list:
    """The report's blocks; ``links`` maps a text to a path relative to the report (the
    map page); ``sections`` are extra (heading, table) pairs shown after the PRMSE
    table (the per-zone-kind results). Figures named ``"<flight>: ..."`` go under their
    flight, the others after the Monte Carlo tables."""
    flights = _flights(metrics)
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    methods = order_methods({m for fm in flights.values() for m in fm["methods"]})
    blocks: list = [Heading(title, 1), Paragraph(
        f"Generated {now}. Flights: {', '.join(flights) or 'none'}. Methods: "
        f"{', '.join(method_label(m) for m in methods) or 'none'}. BLENDS input features: "
        f"{feature_set or 'not reported'}.")]
    blocks += [Link(text, href) for text, href in (links or {}).items()]
    outs = []
    for name, fm in flights.items():
        for o in fm.get("outages") or []:
            outs.append(f"{name}: {o['start_after_t0_s']:.1f} s after the first IMU sample "
                        f"for {o['duration_s']:.1f} s")
    if outs:
        blocks.append(Paragraph("GNSS outages: " + "; ".join(outs) + "."))
    blocks += [Paragraph(n) for n in notes]
    blocks += [Heading("PRMSE over the whole flight"), paper_table(metrics)]
    for heading, block in sections:  # the caller's extra sections (learned methods)
        blocks += [Heading(heading), block]
    blocks += [Heading("Inside the outages"), outage_table(metrics)]
    po = per_outage_table(metrics)
    if po is not None:
        blocks.append(po)

    def figure_blocks(names):
        return [FigureRef(n, Path(figures[n]) if Path(figures[n]).is_file() else None)
                for n in names]

    by_flight = {f: [n for n in figures if n.startswith(f"{f}:")] for f in flights}
    placed = {n for names in by_flight.values() for n in names}
    for flight, names in by_flight.items():
        if names:
            blocks += [Heading(f"Figures: {flight}"), *figure_blocks(names)]
    if monte_carlo:
        blocks += [Heading("Monte Carlo over outage placements (mean ± std)"),
                   monte_carlo_table(monte_carlo)]
    if outage_lengths:
        blocks += [Heading("Outage length (mean ± std over placements)"),
                   outage_length_table(outage_lengths)]
    rest = [n for n in figures if n not in placed]
    if rest:
        blocks += [Heading("Figures over outage placements"), *figure_blocks(rest)]
    sep = separation_table(metrics)
    if sep is not None:
        blocks += [Heading("Forward/backward separation (no truth needed)"), sep]
    blocks += [Heading("Percent covariance improvement over the EKF"), pci_table(metrics)]
    blocks += [Heading("Consistency (NEES)"), nees_table(metrics)]
    timings = timings or {n: fm["timings_s"] for n, fm in flights.items()
                          if fm.get("timings_s")}
    if timings:
        blocks += [Heading("Stage timings"), timing_table(timings)]
    blocks += [Heading("Definitions"), Paragraph(_DEFINITIONS)]
    blocks += [Heading("Configuration"),
               Details("The configuration of this run (human units; click to show)",
                       [config_table(config_echo)])]
    return blocks


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def render_markdown(blocks: list, out_dir: Path) -> str:
    lines: list[str] = []
    for b in blocks:
        if isinstance(b, Details):
            lines += ["<details>", f"<summary>{html.escape(b.summary)}</summary>", "",
                      render_markdown(b.blocks, out_dir), "</details>", ""]
        elif isinstance(b, Link):
            lines += [f"[{b.text}]({b.href})", ""]
        elif isinstance(b, Heading):
            lines += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Paragraph):
            lines += [b.text, ""]
        elif isinstance(b, Table):
            lines.append("| " + " | ".join(_md_cell(h) for h in b.header) + " |")
            lines.append("|" + "|".join("---" for _ in b.header) + "|")
            for r, row in enumerate(b.rows):
                cells = [f"**{_md_cell(c)}**" if (r, j) in b.bold and c else _md_cell(c)
                         for j, c in enumerate(row)]
                lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
        elif isinstance(b, FigureRef):
            if b.path is None:
                lines += [f"*Figure {b.name}: file missing.*", ""]
            else:
                rel = Path(os.path.relpath(b.path, out_dir)).as_posix()
                lines += [f"![{b.name}]({rel})", ""]
    return "\n".join(lines)


_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1200px;
color:#222;line-height:1.45;padding:0 1em}
h1{border-bottom:2px solid #444}h2{margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:0.6em 0 1.2em;font-size:0.92em}
th,td{border:1px solid #ccc;padding:0.25em 0.6em;text-align:right}
th{background:#f0f0f0}td:first-child,td:nth-child(2),th:first-child{text-align:left}
tr:nth-child(even){background:#fafafa}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#555}
details{margin:0.6em 0 1.2em}summary{cursor:pointer;color:#245;font-weight:600}
p.link a{font-size:1.1em;font-weight:600}
"""


_MIME = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg",
         ".jpeg": "image/jpeg"}


def render_html(blocks: list) -> str:
    esc = html.escape
    title = next((b.text for b in blocks if isinstance(b, Heading)), "report")
    return "\n".join(["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
                      f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>",
                      *_html_blocks(blocks), "</body></html>"])


def _html_blocks(blocks: list) -> list[str]:
    esc = html.escape
    out = []
    for b in blocks:
        if isinstance(b, Details):
            out.append(f"<details><summary>{esc(b.summary)}</summary>")
            out += _html_blocks(b.blocks)
            out.append("</details>")
        elif isinstance(b, Link):
            out.append(f'<p class="link"><a href="{esc(b.href, quote=True)}">{esc(b.text)}'
                       "</a></p>")
        elif isinstance(b, Heading):
            out.append(f"<h{b.level}>{esc(b.text)}</h{b.level}>")
        elif isinstance(b, Paragraph):
            out.append(f"<p>{esc(b.text)}</p>")
        elif isinstance(b, Table):
            out.append("<table><thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in b.header)
                       + "</tr></thead><tbody>")
            for r, row in enumerate(b.rows):
                cells = [f"<td><b>{esc(c)}</b></td>" if (r, j) in b.bold and c
                         else f"<td>{esc(c)}</td>" for j, c in enumerate(row)]
                out.append("<tr>" + "".join(cells) + "</tr>")
            out.append("</tbody></table>")
        elif isinstance(b, FigureRef):
            if b.path is None:
                out.append(f"<p><i>Figure {esc(b.name)}: file missing.</i></p>")
            else:
                data = base64.b64encode(b.path.read_bytes()).decode("ascii")
                mime = _MIME.get(b.path.suffix.lower(), "image/png")
                out.append(f'<figure><img alt="{esc(b.name)}" src="data:{mime};base64,'
                           f'{data}"><figcaption>{esc(b.name)}</figcaption></figure>')
    return out


def write_report(out_dir: str | os.PathLike, metrics: Mapping,
                 figures: Mapping[str, os.PathLike | str], config_echo: Mapping, *,
                 monte_carlo: Mapping | None = None, outage_lengths: Mapping | None = None,
                 timings: Mapping | None = None, feature_set: str | None = None,
                 title: str = "BLENDS evaluation report",
                 notes: Sequence[str] = (), links: Mapping[str, str] | None = None,
                 sections: Sequence[tuple[str, object]] = ()) -> dict[str, Path]:
    """Write ``metrics.json``, ``report.md`` and ``report.html`` into ``out_dir``
    (each atomically); returns their paths. See the module docstring for the inputs."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    blocks = build_blocks(metrics, figures, config_echo, monte_carlo=monte_carlo,
                          outage_lengths=outage_lengths, timings=timings,
                          feature_set=feature_set, title=title, notes=notes, links=links,
                          sections=sections)
    doc = {k: v for k, v in metrics.items() if k != "flights"} if "flights" in metrics else {}
    doc.update({
        "generated_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "feature_set": feature_set,
        "flights": _flights(metrics),
        "monte_carlo": monte_carlo,
        "outage_lengths": outage_lengths,
        "timings_s": timings,
        "config": config_echo,
        "figures": {n: Path(os.path.relpath(p, out_dir)).as_posix() for n, p in figures.items()},
        "figures_missing": [n for n, p in figures.items() if not Path(p).is_file()],
    })
    text = json.dumps(to_jsonable(doc), indent=1, allow_nan=False)
    paths = {"json": out_dir / "metrics.json", "md": out_dir / "report.md",
             "html": out_dir / "report.html"}
    with atomic_open(paths["json"], "w", encoding="utf-8") as fh:
        fh.write(text + "\n")
    with atomic_open(paths["md"], "w", encoding="utf-8") as fh:
        fh.write(render_markdown(blocks, out_dir))
    with atomic_open(paths["html"], "w", encoding="utf-8") as fh:
        fh.write(render_html(blocks))
    return paths


# --------------------------------------------------------------------------- terminal


def paper_table_text(metrics: Mapping) -> str:
    """The paper-style table as plain text; the best value per column is marked ``*``."""
    t = paper_table(metrics)
    rows = [[c + ("*" if (r, j) in t.bold else "") for j, c in enumerate(row)]
            for r, row in enumerate(t.rows)]
    widths = [max(len(x) for x in col) for col in zip(t.header, *rows, strict=True)]
    fmt = lambda row: "  ".join(  # noqa: E731
        c.ljust(w) if j < 2 else c.rjust(w) for j, (c, w) in enumerate(zip(row, widths,
                                                                           strict=True)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([fmt(t.header), sep, *(fmt(r) for r in rows),
                      "* best per column and flight"])


def paper_table_rich(metrics: Mapping, title: str = "PRMSE [m] and improvement over the EKF"):
    """The paper-style table as a :class:`rich.table.Table` (best values in bold)."""
    return table_rich(paper_table(metrics), title)


def table_rich(t: Table, title: str):
    """Any report table as a :class:`rich.table.Table` (best values in bold)."""
    from rich.markup import escape
    from rich.table import Table as RichTable

    rt = RichTable(title=escape(title))  # "[m]" would otherwise be read as markup
    for j, h in enumerate(t.header):
        rt.add_column(escape(h), justify="left" if j < 2 else "right")
    for r, row in enumerate(t.rows):
        rt.add_row(*(f"[bold]{escape(c)}[/bold]" if (r, j) in t.bold else escape(c)
                     for j, c in enumerate(row)),
                   end_section=r + 1 < len(t.rows) and bool(t.rows[r + 1][0]))
    return rt
