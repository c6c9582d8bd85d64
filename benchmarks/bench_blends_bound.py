#!/usr/bin/env python
"""How much is there to learn beyond tfs+offset? Bounds on a campaign, no network.

    python benchmarks/bench_blends_bound.py                      # built-in campaign
    python benchmarks/bench_blends_bound.py --revealing          # GNSS errors a flight reveals
    python benchmarks/bench_blends_bound.py --revealing --satellites   # ... from satellite geometry
    python benchmarks/bench_blends_bound.py --campaign DIR       # a campaign on disk

The training flights' classical chain is run on the training outages (as ``blends train``
does) and the test flights' on the validation outages; labels are the configured ones.
Printed, as the 3D RMS over the test flights' epochs of the position residual
(label - corrected TFS) [m]:

* ``tfs`` and ``tfs+offset``: the classical TFS and the constant-offset corrector;
* ``ridge``: a ridge regression from the per-epoch input features of BLENDS's
  ``flight`` feature set to the residual of tfs+offset, fitted on the training flights
  (leave-one-flight-out offsets, as BLENDS's labels), for several penalties. A learner of
  the per-epoch features that cannot beat this on held-out flights has little to find;
* ``accuracy steps``: the TFS corrected by the GNSS error's steps at jumps of the reported
  accuracy (:func:`blends.learning.features.accuracy_step_level`, observables only), as
  they are (gain -1 on the residual) and with a per-axis gain fitted on the training
  flights: how much of a test flight's error the changes of its satellite set reveal;
* ``own mean``: the residual left after removing each test flight's own mean residual,
  an oracle (it uses the test labels): the part of the error that varies within a
  flight. The gap between tfs+offset and this is the per-flight constant that only
  information about that flight could remove.

Also printed: the realizations whose TFS attitude is more than ``--gross-deg`` off its
label somewhere (a classical failure no correction learns), per split.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np


def rms3(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=-1))))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--campaign", type=Path, default=None)
    p.add_argument("--out", type=Path, default=Path("runs/bench_bound"))
    p.add_argument("--seed", type=int, default=2021, help="campaign seed when simulating")
    p.add_argument("--revealing", action="store_true")
    p.add_argument("--satellites", action="store_true",
                   help="with --revealing: the satellite-geometry model "
                   "(gnss.satellite_geometry)")
    p.add_argument("--gross-deg", type=float, default=5.0)
    p.add_argument("--context-groups", default=None,
                   help="comma-separated blends.context_groups of the ridge's 'flight' features")
    args = p.parse_args()

    from blends.config import Config
    from blends.data.simulator import simulate_campaign
    from blends.experiment import (
        campaign_runs,
        flight_samples,
        load_flights,
        training_outages,
        validation_outages,
    )
    from blends.learning.ensemble import fit_offset
    from blends.learning.features import accuracy_step_level, compute_features
    from blends.learning.training import tfs_fusion
    from blends.navigation.state import DP, PSI

    if args.satellites and not args.revealing:
        p.error("--satellites is a sub-option of --revealing")
    config = Config()
    if args.revealing:
        sim = config.simulator
        config = dataclasses.replace(config, simulator=dataclasses.replace(
            sim, gnss=dataclasses.replace(sim.gnss, revealing_errors=True,
                                          satellite_geometry=args.satellites)))
    root = args.campaign
    kind = "satellites" if args.satellites else "revealing" if args.revealing else "default"
    if root is None:
        root = args.out / f"{kind}_campaign_{args.seed}"
        if not (root / "campaign.json").exists():
            simulate_campaign(root, config, seed=args.seed, overwrite=True)
    runs = campaign_runs(root)
    rng = np.random.default_rng(config.experiment.seed)
    per = {}
    for split, outages in (("train", training_outages), ("test", validation_outages)):
        per[split] = {f.name: (f.zone, flight_samples(f, config, outages(f, config, rng)))
                      for f in load_flights(runs, runs.splits[split])}
    offset = fit_offset(per["train"])
    blends = dataclasses.replace(config.blends, feature_set="flight")
    if args.context_groups is not None:
        blends = dataclasses.replace(blends, context_groups=tuple(
            g for g in args.context_groups.split(",") if g))

    def rows(split: str):
        out, gross, total = [], 0, 0
        for name, (zone, samples) in per[split].items():
            for s in samples:
                dx, _ = tfs_fusion(s)
                c, _ = offset.state_correction(zone, exclude=name if split == "train" else None)
                total += 1
                bad = np.degrees(np.abs(s.d_label[:, PSI] - dx[:, PSI]).max()) > args.gross_deg
                gross += int(bad)
                used = np.all(np.isfinite(s.innovation), axis=1)
                level = accuracy_step_level(s.t, s.innovation, used, s.gnss_sigma)
                out.append((name, compute_features(s, blends), s.d_label[:, DP] - dx[:, DP],
                            s.d_label[:, DP] - dx[:, DP] - c[DP], level))
        return out, gross, total

    train, g_tr, n_tr = rows("train")
    test, g_te, n_te = rows("test")
    x = np.concatenate([r[1] for r in train])
    mu, sd = x.mean(0), x.std(0) + 1e-9

    def z(f):
        return np.clip((f - mu) / sd, -10.0, 10.0)

    a, y = z(x), np.concatenate([r[3] for r in train])
    res_tfs = np.concatenate([r[2] for r in test])
    res_off = np.concatenate([r[3] for r in test])
    own = np.concatenate([r[3] - r[3].mean(0) for r in test])
    print(f"campaign {root}: {len(per['train'])} training flights ({n_tr} realizations), "
          f"{len(per['test'])} test flights ({n_te})")
    print(f"TFS attitude > {args.gross_deg:g} deg off its label: {g_tr} of {n_tr} training and "
          f"{g_te} of {n_te} test realizations")
    print(f"test 3D RMS residual [m]: tfs {rms3(res_tfs):.3f}   tfs+offset {rms3(res_off):.3f}   "
          f"own-mean oracle {rms3(own):.3f}")
    x_step = np.concatenate([r[4] for r in train])
    gain = (x_step * y).sum(0) / np.maximum((x_step * x_step).sum(0), 1e-12)
    step_raw = np.concatenate([r[3] + r[4] for r in test])
    step_fit = np.concatenate([r[3] - gain * r[4] for r in test])
    print(f"  accuracy steps: test tfs+offset {rms3(res_off):.3f} -> {rms3(step_raw):.3f} as "
          f"measured, {rms3(step_fit):.3f} with the training flights' gain "
          f"{np.array2string(gain, precision=2)} (N, E, D)")
    # the flight's mean step level: how much of its constant the set changes tell
    x_mean = np.concatenate([np.broadcast_to(r[4].mean(0), r[4].shape) for r in train])
    gain_m = (x_mean * y).sum(0) / np.maximum((x_mean * x_mean).sum(0), 1e-12)
    mean_fit = np.concatenate([r[3] - gain_m * r[4].mean(0) for r in test])
    print(f"  flight-mean accuracy steps: test tfs+offset {rms3(res_off):.3f} -> "
          f"{rms3(mean_fit):.3f} with the training flights' gain "
          f"{np.array2string(gain_m, precision=2)} (N, E, D)")
    for lam in (1e1, 1e3, 1e5):
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y)
        pred = np.concatenate([r[3] - z(r[1]) @ w for r in test])
        print(f"  ridge (penalty {lam:g}) on the flight features: train {rms3(y):.3f} -> "
              f"{rms3(y - a @ w):.3f}, test tfs+offset {rms3(res_off):.3f} -> {rms3(pred):.3f}")


if __name__ == "__main__":
    main()
