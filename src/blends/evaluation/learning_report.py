"""Report sections about the learned methods: results per zone kind, covariance honesty
beside accuracy, and training curves.

Zone kind: a test flight is "trained" when its zone had training flights (the offset
corrector records them), "unseen" otherwise, "unknown" without zone information. Per kind,
figures are mean ± std over flights and outage placements (the seed paper's single outage
and the Monte Carlo placements of the same length).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from blends.evaluation import plots
from blends.evaluation.metrics import describe, method_label, order_methods, summarize_runs
from blends.evaluation.report import Table, _f, _pm

ZONE_KINDS = ("trained", "unseen", "unknown")


def zone_kind(zone: int | None, trained_zones: Sequence[int] | None) -> str:
    if zone is None or trained_zones is None:
        return "unknown"
    return "trained" if int(zone) in set(trained_zones) else "unseen"


def _ratio(runs: Sequence[Mapping], num: str, den: str) -> dict:
    """Per run, PRMSE 3D of ``num`` over that of ``den`` (paired, same outage)."""
    vals = []
    for r in runs:
        a, b = r["methods"].get(num), r["methods"].get(den)
        if a and b and a["prmse"].get("3d") and b["prmse"].get("3d"):
            vals.append(a["prmse"]["3d"] / b["prmse"]["3d"])
    return describe(vals)


def zone_kind_summary(runs_by_kind: Mapping[str, Sequence[Mapping]]) -> dict:
    """``{kind: summarize_runs(...) + "flights" + paired PRMSE ratios}``."""
    out = {}
    for kind in ZONE_KINDS:
        runs = list(runs_by_kind.get(kind) or [])
        if not runs:
            continue
        s = summarize_runs(runs)
        s["flights"] = sorted({r["flight"] for r in runs})
        s["ratios_3d"] = {f"{a}/{b}": _ratio(runs, a, b)
                          for a, b in (("blends", "tfs+offset"), ("blends", "tfs"),
                                       ("tfs+offset", "tfs"))}
        out[kind] = s
    return out


def zone_kind_table(summary: Mapping) -> Table:
    rows = []
    for kind, s in summary.items():
        for i, m in enumerate(order_methods(s["methods"])):
            f = s["methods"][m]
            rows.append([f"{kind} ({len(s['flights'])} flights, {s['n_runs']} runs)"
                         if i == 0 else "", method_label(m), _pm(f.get("prmse_3d")),
                         _pm(f.get("outage_prmse_3d")),
                         _pm(f.get("outage_max_horizontal_drift_m")),
                         _pm(f.get("nees_position_mean"), 2), _pm(f.get("pci_position_mean"), 1)])
    ratios = "; ".join(f"{kind}: " + ", ".join(
        f"{k.replace('blends', 'BLENDS').replace('tfs+offset', 'TFS+offset').replace('tfs', 'TFS')}"
        f" {_pm(v, 2)}" for k, v in s["ratios_3d"].items() if v["n"])
        for kind, s in summary.items())
    return Table(["Zone kind", "Method", "3D PRMSE [m]", "3D PRMSE in outage [m]",
                  "max horiz. error in outage [m]", "position NEES (3 dof)", "PCI position [%]"],
                 rows, caption=f"Paired 3D PRMSE ratios (mean ± std over runs): {ratios}.")


def zone_kind_lines(summary: Mapping) -> list[str]:
    """Console lines: per zone kind, 3D PRMSE and position NEES of every method."""
    lines = []
    for kind, s in summary.items():
        parts = []
        for m in order_methods(s["methods"]):
            if "oracle" in m:
                continue
            f = s["methods"][m]
            parts.append(f"{method_label(m)} {_pm(f.get('prmse_3d'), 2)} m "
                         f"(NEES {_f((f.get('nees_position_mean') or {}).get('mean'), 1)})")
        r = s["ratios_3d"]["blends/tfs+offset"]
        ratio = f"; BLENDS/TFS+offset {_pm(r, 2)}" if r["n"] else ""
        lines.append(f"{kind} zones ({len(s['flights'])} flights x placements, {s['n_runs']} "
                     f"runs): " + ", ".join(parts) + ratio)
    return lines


def accuracy_honesty_table(metrics: Mapping) -> Table:
    """Per flight and method: 3D PRMSE, position NEES and PCI side by side."""
    rows = []
    for flight, fm in metrics["flights"].items():
        for i, m in enumerate(order_methods(fm["methods"])):
            v = fm["methods"][m]
            nees = (v.get("nees") or {}).get("position") or {}
            pci = ((v.get("pci") or {}).get("position") or {})
            rows.append([flight if i == 0 else "", method_label(m), _f(v["prmse"]["3d"]),
                         _f(nees.get("mean"), 2), _f(pci.get("mean"), 1)])
    return Table(["Flight", "Method", "3D PRMSE [m]", "position NEES (3 dof, consistent: 3)",
                  "PCI position [%]"], rows,
                 caption="A PCI gain is worth as much as the NEES says the covariance is "
                         "honest: NEES far above 3 means P is too small.")


def plot_training_curves(members: Sequence[Mapping], path: str | os.PathLike) -> Path:
    """Training loss and validation score (the checkpoint criterion) per epoch of every
    member, each as its change from epoch 0 (the untrained start, tfs+offset): the two
    differ in units, flights and outage lengths, so only changes compare."""
    fig = plots._figure(8, 4.5)
    ax = fig.subplots()
    for m in members:
        h = m["history"]
        ep = np.array([e["epoch"] for e in h])
        tr = np.array([np.nan if e["train_loss"] is None else e["train_loss"] for e in h])
        va = np.array([np.nan if e.get("val_criterion") is None else e["val_criterion"]
                       for e in h])
        va, tr = va - va[0], tr - tr[0]
        line = ax.plot(ep, va, "-", lw=1.5,
                       label=f"member {m['member']} validation score")[0]
        ax.plot(ep, tr, ":", color=line.get_color(), lw=1.2,
                label=f"member {m['member']} training loss")
        ax.plot([m["best_epoch"]], [va[m["best_epoch"]]], "o", color=line.get_color())
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("epoch (0 = tfs+offset, the untrained start)")
    ax.set_ylabel("change from epoch 0 (below 0: better than the start)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title("Training curves (dot: the epoch kept)")
    return plots._save(fig, path)
