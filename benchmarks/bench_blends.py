#!/usr/bin/env python
"""BLENDS training time on the default campaign and inference time on a one-hour flight.

    python benchmarks/bench_blends.py                    # simulate, train, infer
    python benchmarks/bench_blends.py --data DIR         # reuse a simulated campaign
    python benchmarks/bench_blends.py --model DIR        # skip training, infer only
    python benchmarks/bench_blends.py --quick            # short campaign, few epochs

Training is the project's own orchestration, ``blends.experiment.train_campaign`` (what
``blends train`` runs): the classical chain on every outage realization of every
training and validation flight, the RTK-TFS labels, then the network epochs with
validation-based checkpointing, for every ensemble member (``blends.ensemble_members``).
It reports the two parts separately. Torch (training) and BLAS (the numpy inference) use
``blends.num_threads`` of the default configuration; numba kernels one core.

Inference: a one-hour ``consistent_flight`` (200 Hz IMU, 5 Hz GNSS, 18000 record epochs)
with one 10 s outage; the classical chain (forward, backward) builds the BLENDS sample
once, then the ensemble's ``predict`` (features, normalization, every member's windowed
transformer and fusion, the TFS and tfs+offset, shrinkage) is timed over ``--repeats``
runs (median), with the trained model (or untrained members of the same architecture
under ``--model none``, which cost the same).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _median_time(fn, repeats: int) -> tuple[float, list[float], float]:
    """(median wall s, every wall s, median CPU s of this process): on a shared machine the
    CPU time is the steadier figure."""
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return float(np.median(times)), times, float(np.median(cpu))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, help="an existing simulated campaign folder")
    p.add_argument("--model", help="an existing checkpoint folder ('none': untrained model)")
    p.add_argument("--quick", action="store_true", help="short campaign and 8 epochs")
    p.add_argument("--seed", type=int, default=None, help="campaign seed (default: config)")
    p.add_argument("--hours", type=float, default=1.0, help="inference flight length [h]")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()

    import torch

    from blends.config import Config
    from blends.data.simulator import consistent_flight, simulate_campaign
    from blends.experiment import load_model, quick_config, train_campaign
    from blends.learning.ensemble import BlendsEnsemble
    from blends.learning.features import feature_names
    from blends.learning.network import BlendsModel
    from blends.learning.samples import build_sample
    from blends.pipeline import run_classical

    config = Config()
    if args.quick:
        config = quick_config(config)
    lines = [f"BLENDS benchmark (training: torch {torch.__version__}; inference: numpy "
             f"{np.__version__}; {config.blends.num_threads} thread(s), d_model "
             f"{config.blends.d_model}, {config.blends.num_layers} layers, "
             f"window {config.blends.window_len} epochs)"]

    with tempfile.TemporaryDirectory(prefix="bench_blends_") as tmp:
        tmp = Path(tmp)
        model = None
        if args.model is None:
            data = args.data
            if data is None:
                data = tmp / "campaign"
                start = time.perf_counter()
                manifest = simulate_campaign(data, config, seed=args.seed, quick=args.quick)
                total = sum(f["duration_s"] for f in manifest["flights"])
                lines.append(f"campaign: simulated {len(manifest['flights'])} flights, "
                             f"{total / 60:.1f} min, in {time.perf_counter() - start:.1f} s")
            epochs_done = []
            start = time.perf_counter()
            result, info = train_campaign(
                data, tmp / "model", config,
                epoch_progress=lambda m, e, tr, va: e and epochs_done.append(e))
            wall = time.perf_counter() - start
            t = info["timings_s"]
            lines.append(
                f"training ({len(info['train_runs'])} training + {len(info['val_runs'])} "
                f"validation flights, {info['n_train_samples']} training samples of "
                f"{info['train_epochs_total']} epochs): total {wall:.1f} s = classical chain "
                f"and labels {t['samples_s']:.1f} s + network {t['training_s']:.1f} s "
                f"({len(info['members'])} members, {len(epochs_done)} epochs in all, "
                f"{t['training_s'] / max(1, len(epochs_done)):.2f} s each; epochs kept "
                f"{[m['best_epoch'] for m in info['members']]})")
            lines.append(f"target: training under 5 min: {wall / 60:.1f} min "
                         f"{'met' if wall < 300 else 'NOT met'}")
            model = result.ensemble
        elif args.model != "none":
            model = load_model(args.model)

        duration = 3600.0 * args.hours
        start = time.perf_counter()
        flight = consistent_flight(duration, config.filter, seed=11, motion="mixed")
        sim_s = time.perf_counter() - start
        outage = [(flight.t0 + duration / 2, flight.t0 + duration / 2 + 10.0)]
        start = time.perf_counter()
        classical = run_classical(flight, config.filter, outage, ("ekf", "tfs"))
        sample = build_sample(classical)
        chain_s = time.perf_counter() - start
        if model is None:
            from blends.learning.features import FeatureNormalizer, compute_features

            feats = compute_features(sample, config.blends)
            norm = FeatureNormalizer.fit([feats], config.blends.feature_clip)
            names = feature_names(config.blends.feature_set, config.blends.context_groups)
            model = BlendsEnsemble([BlendsModel(config.blends, names, norm)
                                    for _ in range(config.blends.ensemble_members)])
        model.predict(sample)  # first call: allocator warm
        med, times, med_cpu = _median_time(lambda: model.predict(sample), args.repeats)
        k = len(sample)
        lines.append(f"inference flight: consistent_flight 'mixed' {duration:.0f} s "
                     f"({flight.imu.t.size} IMU samples, simulated in {sim_s:.1f} s), {k} "
                     f"record epochs; classical chain + sample {chain_s:.2f} s")
        lines.append(f"BLENDS inference ({len(model.members)} members: features, windowed "
                     f"transformers, fusion, TFS, shrinkage): "
                     f"median {med:.2f} s [min {min(times):.2f}] of {args.repeats} "
                     f"(CPU median {med_cpu:.2f} s), "
                     f"{med / k * 1e6:.0f} us/epoch, {duration / med:.0f}x real time"
                     + ("" if args.model is None or args.model != "none"
                        else " (untrained model, same cost)"))
        lines.append(f"target: inference on one hour under 5 s: {med * 1.0 / args.hours:.2f} s "
                     f"per hour {'met' if med / args.hours < 5 else 'NOT met'}")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
