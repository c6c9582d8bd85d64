#!/usr/bin/env python
"""BLENDS's worst in-outage error against tfs+offset's for outages of 10 to 120 s.

    python benchmarks/bench_blends_outage_lengths.py --model MODEL_DIR
    python benchmarks/bench_blends_outage_lengths.py --model M --campaign-seed 1234 \
        --lengths 10,30,60,120 --placements 4 --test-duration 300

The built-in campaign's test flights (104-156 s) cannot hold a 120 s outage with the
protocol's margins, so this simulates the campaign's test flights again with the same
campaign seed and a longer duration (``--test-duration``). The campaign and zone offsets
are drawn first from the seed, so the new flights share the GNSS errors of the zones the
model was trained on; only their motion and slowly varying parts are new. ``MODEL_DIR``
must come from ``blends train`` on that campaign (e.g. ``bench_blends_seeds.py``'s
``default_paper_model_<campaign>_<seed>``).

Per test flight, outage length and placement (seeded): one outage, the whole chain and
BLENDS, the maximum horizontal error inside the outage for TFS, tfs+offset and BLENDS.
Printed per length and zone kind: the mean over flights and placements, and BLENDS /
tfs+offset of the means (issue 11's target: at most 1.10 for every length).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

METHODS = ("tfs", "tfs+offset", "blends")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--campaign-seed", type=int, default=2021)
    p.add_argument("--test-duration", type=float, default=300.0, help="s")
    p.add_argument("--lengths", default="10,30,60,120", help="outage lengths [s]")
    p.add_argument("--placements", type=int, default=4, help="per flight and length")
    p.add_argument("--seed", type=int, default=0, help="of the placements")
    p.add_argument("--out", type=Path, default=Path("runs/bench_outage_lengths"))
    args = p.parse_args()

    from blends.config import Config
    from blends.data.simulator import simulate_campaign
    from blends.evaluation.learning_report import zone_kind
    from blends.evaluation.metrics import evaluate_methods
    from blends.experiment import campaign_runs, load_flights, load_model, smooth_flight
    from blends.learning.samples import random_outages

    config = Config()
    camp = config.simulator.campaign
    tests = [n for n, s in zip(camp.flight_names, camp.flight_splits, strict=True)
             if s == "test"]
    durations = tuple(args.test_duration if s == "test" else d
                      for d, s in zip(camp.flight_durations_s, camp.flight_splits, strict=True))
    sim = dataclasses.replace(config.simulator, campaign=dataclasses.replace(
        camp, flight_durations_s=durations))
    data = args.out / f"campaign_{args.campaign_seed}_{args.test_duration:g}s"
    if not (data / "campaign.json").exists():
        simulate_campaign(data, sim, seed=args.campaign_seed, flights=tests, overwrite=True)
    runs = campaign_runs(data)
    flights = load_flights(runs, tests)
    model = load_model(args.model)
    trained = model.offset.zones if model.offset is not None else None
    lengths = [float(v) for v in args.lengths.split(",")]
    rng = np.random.default_rng(args.seed)
    worst: dict[tuple[float, str], dict[str, list[float]]] = {}
    start = time.perf_counter()
    for flight in flights:
        kind = zone_kind(flight.zone, trained)
        for length in lengths:
            for _ in range(args.placements):
                outages = random_outages(flight, 1, length, rng, config.experiment.outage_margin_s)
                smoothed = smooth_flight(flight, model, config, outages)
                run = evaluate_methods(flight, smoothed.trajectories, outages)
                cell = worst.setdefault((length, kind), {m: [] for m in METHODS})
                for m in METHODS:
                    cell[m].append(run["methods"][m]["outage"]["max_horizontal_error_m"])
        print(f"{flight.name} ({kind}) done, {time.perf_counter() - start:.0f} s", flush=True)
    print(f"model {args.model}; campaign seed {args.campaign_seed}; {len(flights)} test flights "
          f"of {args.test_duration:g} s; {args.placements} placements per length")
    print("length | zone kind | n | worst in-outage horizontal error [m]: TFS | tfs+offset | "
          "BLENDS | BLENDS / tfs+offset | target <= 1.10")
    rows = []
    for (length, kind), cell in sorted(worst.items()):
        mean = {m: float(np.mean(v)) for m, v in cell.items()}
        ratio = mean["blends"] / mean["tfs+offset"]
        rows.append({"length_s": length, "zone_kind": kind, "n": len(cell["blends"]),
                     **mean, "ratio": ratio})
        print(f"{length:5g} s | {kind:7s} | {len(cell['blends']):2d} | {mean['tfs']:.3f} | "
              f"{mean['tfs+offset']:.3f} | {mean['blends']:.3f} | {ratio:.3f} | "
              f"{'met' if ratio <= 1.10 else 'NOT met'}")
    print("JSON " + json.dumps(rows))


if __name__ == "__main__":
    main()
