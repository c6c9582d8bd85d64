"""The navigation core on the scenarios of blends.data.scenarios, over several seeds.

    python benchmarks/scenario_table.py [--seeds 5] [--scenarios carried_start,...]

Per scenario and seed: the 3-D RMS error of the forward filter once aligned (and from
its last reset on, if any) and of the TFS over the whole log against the truth, as a
ratio to the fixes' own 3-D RMS error (pass: < 1.25), the resets, the fixes rejected
after alignment, whether the filter refused (AlignmentError) and the quality verdict
(its first reason; a failed verdict is exit 3 on the command line). Prints a Markdown
table. ``--adaptive-gnss-noise`` runs with ``filter.adaptive_gnss_noise`` on.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "navigation"))

from motion import truth_states  # noqa: E402  (test helper: truth as filter states)

from blends.data import scenarios  # noqa: E402
from blends.navigation.alignment import AlignmentError  # noqa: E402
from blends.navigation.state import boxminus, boxplus  # noqa: E402
from blends.pipeline import run_classical  # noqa: E402
from blends.quality import assemble_quality  # noqa: E402


def _rms_error(flight, t, x, mask=None) -> float:
    e = np.linalg.norm(boxminus(truth_states(flight, t, with_biases=False), x)[:, :3], axis=1)
    e = e if mask is None else e[mask]
    return float(np.sqrt(np.mean(e**2)))


def run(name: str, seed: int, adaptive: bool = False) -> dict:
    sc = scenarios.SCENARIOS[name](seed)
    f = sc.flight
    config = dataclasses.replace(sc.config, adaptive_gnss_noise=adaptive)
    try:
        result = run_classical(f, config, sc.outages, methods=("ekf", "tfs"))
    except AlignmentError as exc:
        return {"refused": str(exc)[:60]}
    fwd = result.forward
    rec = fwd.records
    ekf = _rms_error(f, rec.t, boxplus(rec.x_post, rec.dx_post), rec.t > fwd.alignment.t_aligned)
    sm = result.trajectories["tfs"]
    q = fwd.quality()
    verdict = assemble_quality(result, [], config.gating_probability)["verdict"]
    after_reset = None
    if fwd.resets:
        last = rec.t >= fwd.resets[-1]["t"]
        after_reset = _rms_error(f, rec.t, boxplus(rec.x_post, rec.dx_post), last) / sc.fix_rms_m
    return {"ekf": ekf / sc.fix_rms_m, "tfs": _rms_error(f, sm.t, sm.x) / sc.fix_rms_m,
            "ekf_after_reset": after_reset,
            "fix_rms": sc.fix_rms_m, "resets": len(q["resets"]),
            "rejected_after": q["fixes"]["rejected_after_alignment"],
            "method": q["alignment"]["method"], "unresolved": q["divergence_unresolved"],
            "verdict": "ok" if verdict == "ok" else verdict[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--scenarios", default=",".join(scenarios.SCENARIOS))
    parser.add_argument("--adaptive-gnss-noise", action="store_true",
                        help="filter.adaptive_gnss_noise on")
    args = parser.parse_args()
    print("| scenario | seed | alignment | EKF / fixes RMS | EKF after last reset "
          "| TFS / fixes RMS | fixes RMS [m] | resets | rejected after alignment | refused "
          "| verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenarios.split(","):
        for seed in range(args.seeds):
            r = run(name, 100 + seed, args.adaptive_gnss_noise)
            if "refused" in r:
                print(f"| {name} | {100 + seed} | | | | | | | | {r['refused']} | |")
                continue
            after = "-" if r["ekf_after_reset"] is None else f"{r['ekf_after_reset']:.2f}"
            print(f"| {name} | {100 + seed} | {r['method']} | {r['ekf']:.2f} | {after} "
                  f"| {r['tfs']:.2f} "
                  f"| {r['fix_rms']:.2f} | {r['resets']} | {r['rejected_after']} "
                  f"| no{' (divergence unresolved)' if r['unresolved'] else ''} "
                  f"| {r['verdict'][:70]} |", flush=True)


if __name__ == "__main__":
    main()
