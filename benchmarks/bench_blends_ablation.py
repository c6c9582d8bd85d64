#!/usr/bin/env python
"""Ablation of the per-flight context groups of BLENDS's "flight" feature set.

    python benchmarks/bench_blends_ablation.py                   # campaign 2021, seed 0
    python benchmarks/bench_blends_ablation.py --revealing       # GNSS errors a flight reveals
    python benchmarks/bench_blends_ablation.py --train-seeds 0,100 --members 3 --epochs 30
    python benchmarks/bench_blends_ablation.py --variants all,-accuracy

One campaign (simulated, or reused from --out, as bench_blends_seeds.py does), its
training samples built once, then for each variant the ensemble is trained with the same
training seeds and evaluated on the campaign's test flights (the seed paper's 10 s outage
plus ``--monte-carlo`` placements). Variants (``blends.context_groups``, among its default
groups; the optional group "steps" is tried with bench_blends_seeds.py --context-groups):

* ``all``: every default group (innovation sequence and statistics, GNSS-minus-inertial
  residual histories, reported eph/epv, forward/backward disagreement);
* ``-GROUP``: every group but that one;
* ``none``: no group (the "context" features only).

Printed per variant and zone kind: mean 3D PRMSE of TFS, tfs+offset and BLENDS over the
test flights and placements, BLENDS / tfs+offset (paired, mean over flights), BLENDS's and
tfs+offset's position NEES, and the epochs the members kept (0 = tfs+offset). A group
helps if removing it raises BLENDS / tfs+offset. Defaults are the smallest honest run
(1 training seed, 2 members, 12 epochs, patience 4, 1 + 1 placements).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from bench_blends_seeds import _ints, campaign_data, zone_kind_figures


def variant_groups(name: str, groups: tuple[str, ...]) -> tuple[str, ...]:
    if name == "all":
        return groups
    if name == "none":
        return ()
    if name.startswith("-") and name[1:] in groups:
        return tuple(g for g in groups if g != name[1:])
    raise SystemExit(f"variant {name!r}: expected all, none or -GROUP with GROUP among "
                     f"{', '.join(groups)}")


def main() -> None:
    from blends.config import BlendsConfig

    groups = BlendsConfig().context_groups
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/bench_seeds"),
                   help="campaigns are reused from here (default: bench_blends_seeds.py's)")
    p.add_argument("--campaign-seed", type=int, default=2021)
    p.add_argument("--train-seeds", type=_ints, default=[0])
    p.add_argument("--members", type=int, default=2)
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--patience", type=int, default=4)
    p.add_argument("--monte-carlo", type=int, default=1)
    p.add_argument("--revealing", action="store_true",
                   help="simulate GNSS errors that the flight reveals (gnss.revealing_errors)")
    p.add_argument("--variants", default=",".join(["all"] + [f"-{g}" for g in groups]
                                                  + ["none"]))
    args = p.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    chosen = {v: variant_groups(v, groups) for v in variants}

    from blends.config import Config
    from blends.experiment import evaluate_flights
    from blends.learning.ensemble import train_ensemble

    config = Config()
    blends = dataclasses.replace(config.blends, feature_set="flight", epochs=args.epochs,
                                 patience_epochs=args.patience, ensemble_members=args.members)
    sim = config.simulator
    if args.revealing:
        sim = dataclasses.replace(sim, gnss=dataclasses.replace(sim.gnss, revealing_errors=True))
    config = dataclasses.replace(config, blends=blends, simulator=sim)
    sim_tag = "revealing" if args.revealing else "default"
    cs = args.campaign_seed

    flights, train_samples, val_samples, offset, samples_s = campaign_data(
        args.out / f"{sim_tag}_campaign_{cs}", config, cs)
    print(f"{sim_tag} campaign {cs}: samples {samples_s:.0f} s ({len(train_samples)} training,"
          f" {len(val_samples)} validation); {args.members} members, {args.epochs} epochs, "
          f"patience {args.patience}, {args.monte_carlo} + 1 placements per test flight",
          flush=True)
    out = args.out / f"ablation_{sim_tag}_{cs}"
    table, rows = {}, []
    for v, ctx in chosen.items():
        for ts in args.train_seeds:
            cfg = dataclasses.replace(config, blends=dataclasses.replace(
                config.blends, seed=ts, context_groups=ctx))
            start = time.perf_counter()
            result = train_ensemble(train_samples, val_samples, cfg, offset,
                                    out_dir=out / f"model_{v}_{ts}")
            train_s = time.perf_counter() - start
            start = time.perf_counter()
            metrics = evaluate_flights(flights, result.ensemble, cfg, out / f"report_{v}_{ts}",
                                       monte_carlo=args.monte_carlo,
                                       outage_lengths=(cfg.experiment.test_outage_s,))
            eval_s = time.perf_counter() - start
            kept = [m["best_epoch"] for m in result.members]
            score = [m["history"][m["best_epoch"]]["val_criterion"] for m in result.members]
            for kind, fig in zone_kind_figures(metrics).items():
                table[(v, ts, kind)] = dict(fig, kept=kept, val_score=score)
                rows.append(f"{v:>14} train {ts:>3} {kind:>7}: TFS {fig['tfs']:.3f}  TFS+offset "
                            f"{fig['tfs+offset']:.3f}  BLENDS {fig['blends']:.3f} m  "
                            f"BLENDS/offset {fig['ratio_offset']:.3f}  NEES BLENDS "
                            f"{fig['nees_blends']:.2f} (offset {fig['nees_offset']:.2f})  "
                            f"kept {kept}, val score {[round(x, 4) for x in score]} "
                            f"(train {train_s:.0f} s, eval {eval_s:.0f} s)")
                print(rows[-1], flush=True)

    print(f"\nAblation ({sim_tag} campaign {cs}, training seeds {args.train_seeds}): mean over "
          "training seeds, per zone kind: BLENDS PRMSE [m], BLENDS / tfs+offset, NEES")
    summary = {}
    for v in chosen:
        line = [f"{v:>14}:"]
        for kind in ("trained", "unseen"):
            figs = [table[k] for k in table if k[0] == v and k[2] == kind]
            if not figs:
                continue

            def mean(f, figs=figs):
                return float(np.mean([x[f] for x in figs]))

            summary.setdefault(v, {})[kind] = {f: mean(f) for f in (
                "tfs", "tfs+offset", "blends", "ratio_offset", "nees_blends", "nees_offset")}
            line.append(f"{kind} {mean('blends'):.3f} ({mean('ratio_offset'):.3f}, NEES "
                        f"{mean('nees_blends'):.2f})")
        print("  ".join(line))
    out.mkdir(parents=True, exist_ok=True)
    seeds = "_".join(str(ts) for ts in args.train_seeds)
    (out / f"summary_seeds_{seeds}.json").write_text(json.dumps(
        {"groups": {v: list(g) for v, g in chosen.items()}, "rows": rows, "summary": summary},
        indent=1))


if __name__ == "__main__":
    main()
