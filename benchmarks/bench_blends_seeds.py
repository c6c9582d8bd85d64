#!/usr/bin/env python
"""BLENDS against the TFS and tfs+offset over campaign seeds and training seeds.

    python benchmarks/bench_blends_seeds.py                       # 3 campaigns x 3 trainings
    python benchmarks/bench_blends_seeds.py --small               # 2 x 2, fewer epochs
    python benchmarks/bench_blends_seeds.py --revealing           # GNSS errors a flight reveals
    python benchmarks/bench_blends_seeds.py --revealing --satellites   # ... satellite geometry
    python benchmarks/bench_blends_seeds.py --campaign-seeds 2021 --train-seeds 0,10
    python benchmarks/bench_blends_seeds.py --gnss-error-state gauss_markov  # the GM base
    python benchmarks/bench_blends_seeds.py --revealing --feature-set flight \
        --context-groups residual,accuracy,disagreement        # ablation: no innovation

For each campaign seed the built-in campaign is simulated (or reused from --out), and for
each training seed the whole ensemble is trained (``blends.seed`` = training seed; members
use seed, seed+1, ...) and evaluated on the campaign's test flights: the seed paper's one
10 s outage plus ``--monte-carlo`` placements of it. Per zone kind (trained / unseen) the
mean 3D PRMSE over flights and placements is taken for TFS, tfs+offset and BLENDS, with
BLENDS's position NEES. Printed: one row per (campaign, training seed), then per zone
kind the mean ± std over all runs of the ratios BLENDS / tfs+offset and BLENDS / TFS, and
the spread across training seeds of the mean gain over the TFS (percentage points, the
issue's "at most 3 points" target), per campaign.

``--small`` (2 campaign seeds x 2 training seeds, at most 12 epochs with patience 4, 2
members, 1 + 1 placements) is the documented cheaper option for a busy machine; its
spread is a weaker estimate. The training flights' classical chain runs once per campaign.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def _std(a: np.ndarray) -> float:
    """Sample std; 0 for a single run."""
    return float(a.std(ddof=1)) if a.size > 1 else 0.0


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def campaign_data(data: Path, config, seed: int):
    """The campaign of ``seed`` in ``data`` (simulated if absent): its test flights, the
    training and validation samples (classical chain on the training outages, which does
    not depend on the network's configuration or seed), the tfs+offset corrector fitted
    on them, and the seconds the samples took."""
    from blends.data.simulator import simulate_campaign
    from blends.experiment import (
        campaign_runs,
        flight_samples,
        load_flights,
        training_outages,
        validation_outages,
    )
    from blends.learning.ensemble import fit_offset

    if not (data / "campaign.json").exists():
        simulate_campaign(data, config, seed=seed, overwrite=True)
    runs = campaign_runs(data)
    flights = load_flights(runs, runs.splits["test"])
    start = time.perf_counter()
    rng = np.random.default_rng(config.experiment.seed)
    train_samples, val_samples, by_flight = [], [], {}
    for f in load_flights(runs, runs.splits["train"]):
        by_flight[f.name] = (f.zone, flight_samples(f, config, training_outages(f, config, rng)))
        train_samples += by_flight[f.name][1]
    for f in load_flights(runs, runs.splits["val"]):
        val_samples += flight_samples(f, config, validation_outages(f, config, rng))
    return flights, train_samples, val_samples, fit_offset(by_flight), time.perf_counter() - start


def zone_kind_figures(metrics: dict) -> dict:
    """Per zone kind of an evaluation: mean 3D PRMSE of TFS, tfs+offset and BLENDS, the
    paired ratios, and the position NEES of TFS, tfs+offset and BLENDS."""
    out = {}
    for kind, s in metrics["zone_kinds"].items():
        m = s["methods"]
        fig = {k: m[k]["prmse_3d"]["mean"] for k in ("tfs", "tfs+offset", "blends")}
        fig["nees_tfs"] = m["tfs"]["nees_position_mean"]["mean"]
        fig["nees_blends"] = m["blends"]["nees_position_mean"]["mean"]
        fig["nees_offset"] = m["tfs+offset"]["nees_position_mean"]["mean"]
        fig["ratio_offset"] = s["ratios_3d"]["blends/tfs+offset"]["mean"]
        fig["ratio_tfs"] = s["ratios_3d"]["blends/tfs"]["mean"]
        out[kind] = fig
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/bench_seeds"))
    p.add_argument("--campaign-seeds", type=_ints, default=None)
    p.add_argument("--train-seeds", type=_ints, default=None)
    p.add_argument("--monte-carlo", type=int, default=None)
    p.add_argument("--small", action="store_true", help="2 x 2 runs, 16 epochs, 2 members")
    p.add_argument("--revealing", action="store_true",
                   help="simulate GNSS errors that the flight reveals (gnss.revealing_errors)")
    p.add_argument("--satellites", action="store_true",
                   help="with --revealing: the satellite-geometry model (gnss.satellite_geometry)")
    p.add_argument("--feature-set", default=None, help="blends.feature_set to train")
    p.add_argument("--context-groups", default=None,
                   help="comma-separated blends.context_groups of the 'flight' feature set "
                        "(an ablation leaves one out)")
    p.add_argument("--reuse-models", action="store_true",
                   help="evaluate the ensembles a previous run saved under --out instead of "
                        "training them again (after a change of the evaluation or of "
                        "tfs+offset's unseen-zone rule; training is seeded, so a run trains "
                        "the same models)")
    p.add_argument("--gnss-error-state", default="off", choices=("off", "gauss_markov"),
                   help="filter.gnss_error_state of the classical base (BLENDS and "
                        "tfs+offset are trained and evaluated on it)")
    args = p.parse_args()

    from blends.config import Config
    from blends.experiment import evaluate_flights
    from blends.learning.ensemble import BlendsEnsemble, train_ensemble

    config = Config()
    small = args.small
    camp_seeds = args.campaign_seeds or ([2021, 1234] if small else [2021, 1234, 7])
    train_seeds = args.train_seeds or ([0, 100] if small else [0, 100, 200])
    n_mc = args.monte_carlo if args.monte_carlo is not None else (1 if small else 4)
    blends = config.blends
    if small:
        blends = dataclasses.replace(blends, epochs=12, patience_epochs=4, ensemble_members=2)
    if args.feature_set:
        blends = dataclasses.replace(blends, feature_set=args.feature_set)
    if args.context_groups is not None:
        blends = dataclasses.replace(blends, context_groups=tuple(
            g for g in args.context_groups.split(",") if g))
    sim = config.simulator
    if args.satellites and not args.revealing:
        p.error("--satellites is a sub-option of --revealing")
    if args.revealing:
        sim = dataclasses.replace(sim, gnss=dataclasses.replace(
            sim.gnss, revealing_errors=True, satellite_geometry=args.satellites))
    filt = dataclasses.replace(config.filter, gnss_error_state=args.gnss_error_state)
    config = dataclasses.replace(config, blends=blends, simulator=sim, filter=filt)
    sim_tag = "satellites" if args.satellites else "revealing" if args.revealing else "default"
    tag = f"{sim_tag}_{blends.feature_set}"
    if args.context_groups is not None:
        tag += "_" + "+".join(blends.context_groups)
    if args.gnss_error_state != "off":
        tag += "_gm"

    rows, table = [], {}
    for cs in camp_seeds:
        flights, train_samples, val_samples, offset, samples_s = campaign_data(
            args.out / f"{sim_tag}_campaign_{cs}", config, cs)
        for ts in train_seeds:
            cfg = dataclasses.replace(config, blends=dataclasses.replace(config.blends, seed=ts))
            start = time.perf_counter()
            model_dir = args.out / f"{tag}_model_{cs}_{ts}"
            if args.reuse_models and (model_dir / "ensemble.json").exists():
                ensemble = BlendsEnsemble.load(model_dir)
                info = {"members": ensemble.training["members"]}
            else:
                result = train_ensemble(train_samples, val_samples, cfg, offset,
                                        out_dir=model_dir)
                ensemble, info = result.ensemble, {"members": result.members}
            train_s = time.perf_counter() - start
            start = time.perf_counter()
            metrics = evaluate_flights(flights, ensemble, cfg,
                                       args.out / f"{tag}_report_{cs}_{ts}", monte_carlo=n_mc,
                                       outage_lengths=(cfg.experiment.test_outage_s,))
            eval_s = time.perf_counter() - start
            for kind, fig in zone_kind_figures(metrics).items():
                table[(cs, ts, kind)] = fig
                rows.append(f"campaign {cs} train {ts:>3} {kind:>7}: TFS {fig['tfs']:.3f}  "
                            f"TFS+offset {fig['tfs+offset']:.3f}  BLENDS {fig['blends']:.3f} m"
                            f"  BLENDS/offset {fig['ratio_offset']:.3f}  BLENDS/TFS "
                             f"{fig['ratio_tfs']:.3f}  NEES TFS {fig['nees_tfs']:.1f} TFS+offset "
                             f"{fig['nees_offset']:.2f} BLENDS {fig['nees_blends']:.2f}  "
                            f"(samples {samples_s:.0f} s, train {train_s:.0f} s, eval "
                            f"{eval_s:.0f} s, kept "
                            f"{[mm['best_epoch'] for mm in info['members']]})")
            print(rows[-2] if len(metrics["zone_kinds"]) > 1 else "", rows[-1], sep="\n",
                  flush=True)

    print(f"\nBLENDS vs TFS and tfs+offset ({tag} campaign, {len(camp_seeds)} campaign seeds x "
          f"{len(train_seeds)} training seeds, {blends.ensemble_members} members, "
          f"{n_mc} + 1 placements per test flight)")
    summary = {}
    for kind in ("trained", "unseen"):
        keys = [k for k in table if k[2] == kind]
        if not keys:
            continue

        def get(f, keys=keys):
            return np.array([table[k][f] for k in keys])

        r_off, r_tfs = get("ratio_offset"), get("ratio_tfs")
        # Spread across training seeds of the mean gain over the TFS, per campaign.
        spreads = []
        for cs in camp_seeds:
            gains = [100 * (1 - table[(cs, ts, kind)]["blends"] / table[(cs, ts, kind)]["tfs"])
                     for ts in train_seeds if (cs, ts, kind) in table]
            spreads.append(float(np.max(gains) - np.min(gains)) if gains else float("nan"))
        summary[kind] = {"blends_over_offset": [float(r_off.mean()), _std(r_off)],
                         "blends_over_tfs": [float(r_tfs.mean()), _std(r_tfs)],
                         "mean_prmse_3d": {f: float(get(f).mean())
                                           for f in ("tfs", "tfs+offset", "blends")},
                         "nees_blends": [float(get("nees_blends").min()),
                                         float(get("nees_blends").max())],
                         "gain_spread_points": spreads}
        print(f"{kind:>7} zones: mean 3D PRMSE TFS {get('tfs').mean():.3f}, TFS+offset "
              f"{get('tfs+offset').mean():.3f}, BLENDS {get('blends').mean():.3f} m; "
              f"BLENDS/offset {r_off.mean():.3f} ± {_std(r_off):.3f}, BLENDS/TFS "
              f"{r_tfs.mean():.3f} ± {_std(r_tfs):.3f}; BLENDS NEES "
              f"{get('nees_blends').min():.2f}..{get('nees_blends').max():.2f}; spread of the "
              f"gain over the TFS across training seeds (max - min, points) per campaign: "
              + ", ".join(f"{v:.1f}" for v in spreads))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{tag}_summary.json").write_text(json.dumps(
        {"rows": rows, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
