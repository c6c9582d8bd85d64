#!/usr/bin/env python
"""How much of a flight's GNSS error do its satellite-set changes reveal? Simulator truth.

    python benchmarks/bench_revealed_fraction.py                  # seed 2021, NLOS as configured
    python benchmarks/bench_revealed_fraction.py --seeds 2021,1234,7 --nlos 0

On the campaign with ``gnss.revealing_errors`` and ``gnss.satellite_geometry`` (no
filters; each flight simulated in memory exactly as ``simulate_campaign`` does), per
flight: the GNSS error left by tfs+offset in a trained zone, e = error - (campaign + zone
offset), and its mean weighted as a filter weights the fixes (1 / reported variance): a
smoother's error on the flight is about that constant. Printed over all flights, as
fractions of the sum of its squares:

* ``steps``: the weighted mean of the geometry error relative to the flight's
  best-geometry stretch (all satellites tracked): what the steps at set changes tell
  (measured exactly here; a flight's inertial solution measures them up to noise);
* ``left``: what remains after removing it (more than 1: removing it hurts);
* ``nlos``: the weighted mean of the NLOS satellites' contribution G_k b_k, and
  ``nlos revealed``: that of the NLOS satellites that are lost at some time in the flight
  (only then does a step show their bias).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="2021")
    p.add_argument("--nlos", type=float, default=None, help="gnss.nlos_probability")
    args = p.parse_args()

    from blends.config import SimulatorConfig
    from blends.data import constellation as cn
    from blends.data.simulator import (
        _seed_sequence,
        campaign_plans,
        draw_gnss_offsets,
        simulate_flight,
    )

    g = dataclasses.replace(SimulatorConfig().gnss, revealing_errors=True,
                            satellite_geometry=True)
    if args.nlos is not None:
        g = dataclasses.replace(g, nlos_probability=args.nlos)
    cfg = dataclasses.replace(SimulatorConfig(), gnss=g)
    table = {n: i for i, n in enumerate(cfg.campaign.flight_names)}
    for seed in (int(s) for s in args.seeds.split(",")):
        offs = draw_gnss_offsets(cfg, np.random.default_rng(_seed_sequence(seed, 0, 0)))
        total = steps = left = nlos = nlos_seen = 0.0
        changes = []
        for plan in campaign_plans(cfg, seed=seed):
            zone_offset = offs["campaign"] + offs["zones"][plan.zone - 1]
            f = simulate_flight(plan, cfg,
                                np.random.default_rng(_seed_sequence(seed, 1, table[plan.name])),
                                gnss_offset_ned_m=zone_offset,
                                multipath_sites_ne=offs["multipath_sites"][plan.zone - 1])
            parts = f.meta["gnss_error_parts"]
            used = parts["satellite_tracked"]
            el = parts["satellite_elevation"]
            geometry, _ = cn.fix_geometry(cn.line_of_sight(parts["satellite_azimuth"], el),
                                          cn.elevation_weights(el), used)
            w = 1.0 / f.gnss.var_ned

            def wmean(x, w=w):
                return (w * x).sum(axis=0) / w.sum(axis=0)

            e = wmean(parts["error_ned"] - zone_offset)
            n_used = used.sum(axis=1)
            geo = parts["geometry_ned"]
            d = wmean(geo - geo[n_used == n_used.max()].mean(axis=0))
            b = parts["satellite_nlos_bias"]
            lost = ~used.all(axis=0)
            total += e @ e
            steps += d @ d
            left += (e - d) @ (e - d)
            c_all = wmean(np.einsum("nik,k->ni", geometry, b))
            c_seen = wmean(np.einsum("nik,k->ni", geometry, b * lost))
            nlos += c_all @ c_all
            nlos_seen += c_seen @ c_seen
            changes.append(int(np.any(used[1:] != used[:-1], axis=1).sum()))
        print(f"seed {seed} (nlos_probability {g.nlos_probability:g}): {len(changes)} flights, "
              f"{np.mean(changes):.1f} set changes per flight; of the flights' weighted-mean "
              f"error (RMS {np.sqrt(total / len(changes)):.2f} m 3D): steps {steps / total:.3f}, "
              f"left {left / total:.3f}, nlos {nlos / total:.3f}, nlos revealed "
              f"{nlos_seen / total:.3f}")


if __name__ == "__main__":
    main()
