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
  (only then does a step show their bias);
* ``outlier rule``: an estimator of the constant from the fixes and a perfect short-term
  inertial solution (the steps measured on GNSS minus truth over 1 s on either side of
  each jump of the reported accuracy). At a loss (eph and epv rise) whose step is too
  large for the DOP change (a Hausman test: |step_h|^2 / (eph_a^2 - eph_b^2) +
  step_d^2 / (epv_a^2 - epv_b^2) > ``--chi2``), the satellite lost carried a bias: the
  fixes as good as the one before it are taken to carry minus the step. Printed: the
  significant losses per flight and the part of the error left.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="2021")
    p.add_argument("--nlos", type=float, default=None, help="gnss.nlos_probability")
    p.add_argument("--chi2", type=float, default=4.0, help="the outlier rule's threshold")
    args = p.parse_args()

    from blends.config import SimulatorConfig
    from blends.data import constellation as cn
    from blends.data.simulator import (
        _seed_sequence,
        campaign_plans,
        draw_gnss_offsets,
        simulate_flight,
    )
    from blends.learning.features import ACCURACY_JUMP, RATIO_JUMP, STEP_WINDOW_S

    g = dataclasses.replace(SimulatorConfig().gnss, revealing_errors=True,
                            satellite_geometry=True)
    if args.nlos is not None:
        g = dataclasses.replace(g, nlos_probability=args.nlos)
    cfg = dataclasses.replace(SimulatorConfig(), gnss=g)
    table = {n: i for i, n in enumerate(cfg.campaign.flight_names)}
    for seed in (int(s) for s in args.seeds.split(",")):
        offs = draw_gnss_offsets(cfg, np.random.default_rng(_seed_sequence(seed, 0, 0)))
        total = steps = left = nlos = nlos_seen = rule_left = 0.0
        changes, outliers = [], []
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
            guess, n_out = outlier_rule(f.gnss.t, parts["error_ned"], np.sqrt(f.gnss.var_ned),
                                        w, args.chi2, RATIO_JUMP, ACCURACY_JUMP,
                                        STEP_WINDOW_S)
            rule_left += (e - guess) @ (e - guess)
            outliers.append(n_out)
        print(f"seed {seed} (nlos_probability {g.nlos_probability:g}): {len(changes)} flights, "
              f"{np.mean(changes):.1f} set changes per flight; of the flights' weighted-mean "
              f"error (RMS {np.sqrt(total / len(changes)):.2f} m 3D): steps {steps / total:.3f}, "
              f"left {left / total:.3f}, nlos {nlos / total:.3f}, nlos revealed "
              f"{nlos_seen / total:.3f}; outlier rule (chi2 > {args.chi2:g}): "
              f"{np.mean(outliers):.1f} per flight, left {rule_left / total:.3f}")


def outlier_rule(t, error, sigma, w, chi2, ratio_jump, accuracy_jump, window_s):
    """The outlier rule's estimate of a flight's weighted-mean error (see the docstring)
    and the number of significant losses."""
    log_h, log_v = np.log(sigma[:, 0]), np.log(sigma[:, 2])
    change = ((np.abs(np.diff(log_v - log_h)) > ratio_jump)
              | (np.abs(np.diff(log_h)) > accuracy_jump)) & (np.diff(t) <= window_s)
    bounds = np.concatenate([[0], np.flatnonzero(change) + 1, [t.size]])
    guess, n = np.zeros(3), 0
    for a, b, c in zip(bounds[:-2], bounds[1:-1], bounds[2:], strict=True):
        before = slice(max(a, np.searchsorted(t, t[b - 1] - window_s)), b)
        after = slice(b, min(c, np.searchsorted(t, t[b] + window_s, side="right")))
        step = error[after].mean(axis=0) - error[before].mean(axis=0)
        (hb, vb), (ha, va) = sigma[before][:, [0, 2]].mean(0), sigma[after][:, [0, 2]].mean(0)
        if ha > hb and va > vb and ((step[:2] @ step[:2]) / (ha**2 - hb**2)
                                    + step[2] ** 2 / (va**2 - vb**2)) > chi2:
            n += 1
            like = (sigma[:, 0] <= hb * (1.0 + accuracy_jump))[:, None]
            guess -= step * (w * like).sum(axis=0) / w.sum(axis=0)
    return guess, n


if __name__ == "__main__":
    main()
