#!/usr/bin/env python
"""tfs+offset on the Gauss-Markov GNSS error base: the learned offset as b's prior in place
of the generic one (what ``blends`` does) against a plain Kalman update of the TFS by it
(the generic prior kept as well).

    python benchmarks/bench_blends_gm_offset.py CAMPAIGN_DIR [--seed 0]

``filter.gnss_error_state: gauss_markov``. The offset is fitted on one outage realization
per training flight (as ``blends train`` does, with fewer realizations); each test flight
gets one 10 s outage at a random place. Printed per test flight: zone, then (3D PRMSE [m],
mean position NEES) of the TFS, of tfs+offset ("replace") and of the Kalman-update variant
("keep"), and the mean over the test flights. No network.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from bench_blends_offset_nees import offset_study


def keep_generic_prior(dx: np.ndarray, P: np.ndarray, m: np.ndarray, var: np.ndarray):
    """Kalman update of the 18-state TFS (dx, P about x_ref) by the measurement m of b
    (absolute; ``b_ref`` subtracted by the caller) with noise diag(var)."""
    H = np.zeros((3, 18))
    H[:, 15:] = np.eye(3)
    S = P[:, 15:, 15:] + np.diag(var)
    gain = np.swapaxes(np.linalg.solve(S, P[:, 15:, :]), 1, 2)  # P H^T S^-1
    dx = dx + np.einsum("kij,kj->ki", gain, m - dx[:, 15:])
    return dx, P - gain @ (H @ P)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("campaign", type=Path)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    from blends.config import Config
    from blends.evaluation.metrics import evaluate_methods
    from blends.learning.ensemble import fit_offset
    from blends.learning.samples import blends_trajectory
    from blends.learning.training import tfs_fusion

    cfg = Config()
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter,
                                                              gnss_error_state="gauss_markov"))
    by_flight, tests = offset_study(args.campaign, args.seed, cfg)
    offset = fit_offset(by_flight)
    rows = {}
    for f, outs, _, s in tests:
        m, var, _ = offset.correction(f.zone)
        dx, P = tfs_fusion(s)
        variants = {"tfs": (dx, P), "replace": tfs_fusion(s, (m, var)),
                    "keep": keep_generic_prior(dx, P, m - s.x_ref[:, 16:19], var)}
        trs = {k: blends_trajectory(s, d[:, :15], c[:, :15, :15], k)
               for k, (d, c) in variants.items()}
        ms = evaluate_methods(f, trs, outs)["methods"]
        rows[f.name] = {k: (v["prmse"]["3d"], v["nees"]["position"]["mean"])
                        for k, v in ms.items()}
        print(f.name, f.zone, {k: (round(a, 3), round(b, 2)) for k, (a, b) in rows[f.name].items()},
              flush=True)
    for k in ("tfs", "replace", "keep"):
        a = np.array([r[k] for r in rows.values()])
        print(f"mean over {len(a)} test flights: {k}: 3D PRMSE {a[:, 0].mean():.3f} m, "
              f"position NEES {a[:, 1].mean():.2f}")


if __name__ == "__main__":
    main()
