#!/usr/bin/env python
"""How often a correctly calibrated offset lands outside a NEES band on one campaign.

    python benchmarks/bench_nees_by_chance.py [--campaign CAMPAIGN_DIR] [--band 1 6]

The issue-11 target asks for a position NEES between 1 and 6 on the test flights of each
zone kind. This bench draws many campaigns from exactly the model that
:class:`blends.learning.offset.OffsetCorrector` assumes. Each flight's constant GNSS
offset is its zone's mean plus an independent deviation, and the unseen zone is
exchangeable with the trained ones. It fits the corrector on the training flights as
``blends train`` does and scores the mean NEES of the test flights.

In the trained zones the predictor is calibrated by construction (the mean NEES over
campaigns is 3), and the fraction of campaigns outside the band is what chance alone
gives a correct covariance with this many flights. It depends only on the flight counts:
the NEES is invariant to the offsets' scale, so nothing here is tuned to the simulator.
In the unseen zone it depends on one more number, how far zone means lie apart against
a flight's deviation from its zone mean (``--zone-ratios``, the ratio of their standard
deviations): from a few trained zones that spread is barely known.

The counts come from a campaign's campaign.json (training flights per zone and test
flights per zone kind; validation flights are not fitted, as in ``blends train``) or from
the options.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from blends.learning.offset import OffsetCorrector


def campaign_shape(campaign: Path) -> tuple[list[int], int, int]:
    """(training flights per trained zone, trained-zone test flights, unseen-zone test
    flights) of a campaign directory."""
    flights = json.loads((campaign / "campaign.json").read_text())["flights"]
    trained = sorted({f["zone"] for f in flights if f["split"] == "train"})
    per_zone = [sum(f["split"] == "train" and f["zone"] == z for f in flights)
                for z in trained]
    tests = [f for f in flights if f["split"] == "test"]
    return (per_zone, sum(f["zone"] in trained for f in tests),
            sum(f["zone"] not in trained for f in tests))


def campaign_nees(per_zone: list[int], n_trained: int, n_unseen: int, zone_ratio: float,
                  rng: np.random.Generator) -> tuple[float, float]:
    """Mean 3-dof NEES of the trained-zone and unseen-zone test flights of one campaign
    drawn from the corrector's model: unit deviations of the flights about their zone's
    mean, zone means of standard deviation ``zone_ratio``."""
    zones = len(per_zone)
    zone_mean = zone_ratio * rng.standard_normal((zones + 1, 3))
    flights = {f"z{z}f{i}": (z, zone_mean[z] + rng.standard_normal(3))
               for z in range(zones) for i in range(per_zone[z])}
    oc = OffsetCorrector.fit(flights)
    trained = []
    for j in range(n_trained):  # the test flights spread over the trained zones in turn
        z = j % zones
        c, var, _ = oc.correction(z)
        trained.append(np.sum((zone_mean[z] + rng.standard_normal(3) - c) ** 2 / var))
    # The unseen zone is one more draw of the zone means.
    c, var, _ = oc.correction(zones)
    unseen_mean = zone_mean[zones]
    unseen = [np.sum((unseen_mean + rng.standard_normal(3) - c) ** 2 / var)
              for _ in range(n_unseen)]
    return float(np.mean(trained)), float(np.mean(unseen))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", type=Path, help="read the flight counts from this campaign")
    ap.add_argument("--train-per-zone", default="5,4",
                    help="training flights of each trained zone (without --campaign)")
    ap.add_argument("--test-trained", type=int, default=3)
    ap.add_argument("--test-unseen", type=int, default=3)
    ap.add_argument("--zone-ratios", default="0,0.5,1,2",
                    help="spreads of the zone means, in units of the flights' spread")
    ap.add_argument("--band", type=float, nargs=2, default=(1.0, 6.0))
    ap.add_argument("--campaigns", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--studied", type=int, default=3,
                    help="campaigns a study holds (the issue's 3 campaign seeds)")
    args = ap.parse_args()
    if args.campaign:
        per_zone, n_trained, n_unseen = campaign_shape(args.campaign)
    else:
        per_zone = [int(v) for v in args.train_per_zone.split(",")]
        n_trained, n_unseen = args.test_trained, args.test_unseen
    lo, hi = args.band
    print(f"training flights per trained zone {per_zone}; test flights: {n_trained} in "
          f"trained zones, {n_unseen} in the unseen zone; {args.campaigns} campaigns, "
          f"seed {args.seed}")
    print(f"| zone means' spread | zone kind | mean NEES | median | 5 % | 95 % | P(< {lo:g}) "
          f"| P(> {hi:g}) | both kinds inside, one campaign | all {args.studied} campaigns |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for ratio in (float(r) for r in args.zone_ratios.split(",")):
        rng = np.random.default_rng(args.seed)
        nees = np.array([campaign_nees(per_zone, n_trained, n_unseen, ratio, rng)
                         for _ in range(args.campaigns)])
        inside = np.mean(np.all((nees >= lo) & (nees <= hi), axis=1))
        for name, a in (("trained", nees[:, 0]), ("unseen", nees[:, 1])):
            q05, q95 = np.quantile(a, [0.05, 0.95])
            both = (f"{inside:.3f} | {inside ** args.studied:.3f}" if name == "trained"
                    else " | ")
            print(f"| {ratio:g} | {name} | {a.mean():.2f} | {np.median(a):.2f} | {q05:.2f} | "
                  f"{q95:.2f} | {np.mean(a < lo):.3f} | {np.mean(a > hi):.3f} | {both} |")

if __name__ == "__main__":
    main()
