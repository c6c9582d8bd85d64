#!/usr/bin/env python
"""tfs+offset's position NEES with and without the within-flight variance of its residual.

    python benchmarks/bench_blends_offset_nees.py CAMPAIGN_DIR

The offset is fitted on one outage realization per training flight (as ``blends train``
does, with fewer realizations); each test flight gets one 10 s outage at a random place.
Printed per test flight: zone, then (3D PRMSE [m], mean position NEES) of the EKF, of
tfs+offset with the between-flight spread only ("between") and with the within-flight
variance added ("with_within", the default of :class:`OffsetCorrector`). No network.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np


def offset_study(campaign: Path, seed: int, cfg):
    """The training flights' samples (one outage realization each, ``{name: (zone,
    samples)}``) and a generator of the test flights' (flight, outages, classical result,
    sample) with one test outage each, drawn from the same seeded stream."""
    from blends.experiment import campaign_runs, flight_samples, load_flights, training_outages
    from blends.learning.samples import build_sample, random_outages
    from blends.pipeline import run_classical

    cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment,
                                                                  train_realizations=1))
    runs = campaign_runs(campaign)
    rng = np.random.default_rng(seed)
    by_flight = {f.name: (f.zone, flight_samples(f, cfg, training_outages(f, cfg, rng)))
                 for f in load_flights(runs, runs.splits["train"])}

    def tests():
        for f in load_flights(runs, runs.splits["test"]):
            outs = random_outages(f, 1, cfg.experiment.test_outage_s, rng,
                                  cfg.experiment.outage_margin_s)
            res = run_classical(f, cfg.filter, outs, ("ekf", "tfs"))
            yield f, outs, res, build_sample(res)

    return by_flight, tests()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("campaign", type=Path)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    from blends.config import Config
    from blends.evaluation.metrics import evaluate_methods
    from blends.learning.ensemble import fit_offset
    from blends.learning.offset import OffsetCorrector
    from blends.learning.samples import blends_trajectory
    from blends.learning.training import tfs_fusion

    by_flight, tests = offset_study(args.campaign, args.seed, Config())
    with_within = fit_offset(by_flight)
    between = OffsetCorrector(with_within.flight_offsets, with_within.flight_zones)
    for f, outs, res, s in tests:
        dx, P = tfs_fusion(s)
        trs = {"ekf": res.trajectories["ekf"]}
        for name, oc in (("between", between), ("with_within", with_within)):
            trs[name] = blends_trajectory(s, *oc.apply(dx, P, f.zone), name)
        m = evaluate_methods(f, trs, outs)
        print(f.name, f.zone, {k: (round(v["prmse"]["3d"], 3),
                                   round(v["nees"]["position"]["mean"], 2))
                               for k, v in m["methods"].items()}, flush=True)


if __name__ == "__main__":
    main()
