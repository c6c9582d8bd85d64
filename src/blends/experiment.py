"""The experiment: training BLENDS on a campaign, smoothing flights, and evaluating them.

Training follows DESIGN section 8: random GNSS outages are inserted into every training
flight before the filters run, the filter outputs of each outage realization are
computed once and kept (cached) for all training epochs, and a validation flight picks
the checkpoint. Evaluation follows section 10: the seed paper's protocol (one 10 s outage
at a random place in each test flight) and beyond it Monte Carlo placements, several
outage lengths, NEES, PCI, the oracle bound and the wall time of every stage.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from blends.config import Config, FilterConfig, to_dict
from blends.data.flight import Flight
from blends.data.insane import find_runs, load_campaign
from blends.data.plausibility import require_plausible
from blends.data.runs import load_run
from blends.evaluation.metrics import (
    compute_series,
    evaluate_methods,
    outage_error_by_length,
    run_values,
    summarize_outage_lengths,
    summarize_runs,
    to_jsonable,
)
from blends.evaluation.separation import forward_backward_separation, separation_summary
from blends.evaluation.trajectory_io import (
    atomic_open,
    trajectory_columns,
    write_trajectory_csvs,
)
from blends.learning.dataset import BlendsSample
from blends.learning.ensemble import BlendsEnsemble, EnsembleResult, fit_offset, train_ensemble
from blends.learning.inference import InferenceModel
from blends.learning.samples import (
    blends_trajectory,
    build_sample,
    label_states,
    random_outages,
    rtk_label_trajectory,
)
from blends.navigation.records import Trajectory
from blends.outputs import output_set
from blends.pipeline import ClassicalResult, run_classical, warm_up_with
from blends.quality import assemble_quality

Progress = Callable[[str], None]


def _quiet(_msg: str) -> None:
    pass


# ----------------------------------------------------------------------------- campaigns


@dataclasses.dataclass
class CampaignRuns:
    """Run folders of a data directory by split (from campaign.json where present)."""

    root: Path
    splits: dict[str, list[str]]
    zones: dict[str, int | None]

    def paths(self, names: Sequence[str]) -> list[Path]:
        return [self.root / n for n in names]


def campaign_runs(data_dir: str | Path) -> CampaignRuns:
    root = Path(data_dir)
    if (root / "campaign.json").exists():
        entries = load_campaign(root)
        splits = {s: [e.name for e in entries if e.split == s] for s in ("train", "val", "test")}
        return CampaignRuns(root, splits, {e.name: e.zone for e in entries})
    names = [p.name for p in find_runs(root)]
    if not names:
        raise FileNotFoundError(f"{root}: no INSANE run folders, no .ulg logs and no "
                                "campaign.json")
    return CampaignRuns(root, {"train": [], "val": [], "test": names},
                        {n: None for n in names})


def load_flights(runs: CampaignRuns, names: Sequence[str]) -> list[Flight]:
    flights = []
    for name in names:
        flight = load_run(runs.root / name)
        if flight.zone is None and runs.zones.get(name) is not None:
            flight = dataclasses.replace(flight, zone=runs.zones[name])
        flights.append(flight)
    return flights


# ----------------------------------------------------------------------------- training


def flight_samples(flight: Flight, config: Config, outage_sets: Sequence[Sequence[tuple]],
                   labelled: bool = True) -> list[BlendsSample]:
    """One sample per outage realization; labels computed once per flight."""
    exp = config.experiment
    rtk_labels = None
    if labelled and exp.label_source == "rtk_tfs":
        rtk_labels = rtk_label_trajectory(flight, config.filter, exp.rtk_lever_arm_m)
    samples = []
    for outages in outage_sets:
        result = run_classical(flight, config.filter, outages, ("ekf", "tfs"))
        if not labelled:
            samples.append(build_sample(result))
            continue
        x_label, valid = label_states(flight, result.forward.records.t, exp.label_source,
                                      config.filter, exp.rtk_lever_arm_m, rtk_labels)
        samples.append(build_sample(result, x_label, valid))
    return samples


def training_outages(flight: Flight, config: Config, rng: np.random.Generator) -> list[list]:
    """Outage realizations of a training flight: one outage of a random configured length."""
    exp = config.experiment
    sets = []
    for _ in range(exp.train_realizations):
        lengths = [L for L in exp.train_outage_lengths_s
                   if flight.duration_s >= L + 2 * exp.outage_margin_s]
        if not lengths:
            sets.append([])
            continue
        length = float(rng.choice(lengths))
        sets.append(random_outages(flight, 1, length, rng, exp.outage_margin_s))
    return sets


def validation_outages(flight: Flight, config: Config, rng: np.random.Generator) -> list[list]:
    """One realization per configured outage length, so the checkpoint is picked on all."""
    exp = config.experiment
    return [random_outages(flight, 1, float(L), rng, exp.outage_margin_s)
            for L in exp.train_outage_lengths_s
            if flight.duration_s >= L + 2 * exp.outage_margin_s] or [[]]


def campaign_samples(train_flights: Sequence[Flight], val_flights: Sequence[Flight],
                     config: Config, rng: np.random.Generator, progress: Progress = _quiet,
                     *, jobs: int | None = None, scheduler=None
                     ) -> tuple[list[list[BlendsSample]], list[list[BlendsSample]]]:
    """Training and validation samples of each flight, one task per flight with ``jobs``
    or ``scheduler`` (see :mod:`blends.batch`), else in this process; the same samples
    either way."""
    # Outages drawn here, in flight order, so the samples do not depend on the workers.
    work = ([(f, config, training_outages(f, config, rng)) for f in train_flights]
            + [(f, config, validation_outages(f, config, rng)) for f in val_flights])
    if jobs is None and scheduler is None:
        per_flight = []
        for args in work:
            progress(f"filters on flight {args[0].name}")
            per_flight.append(flight_samples(*args))
    else:
        from blends.batch import map_ordered

        progress(f"filters on {len(work)} flights in parallel")
        per_flight = map_ordered(flight_samples, work, jobs=jobs, scheduler=scheduler)
    n_train = len(train_flights)
    return per_flight[:n_train], per_flight[n_train:]


def train_campaign(data_dir: str | Path, out_dir: str | Path, config: Config,
                   train_runs: Sequence[str] | None = None, val_runs: Sequence[str] | None = None,
                   progress: Progress = _quiet,
                   epoch_progress: Callable[[int, int, float, float], None] | None = None,
                   jobs: int | None = None, scheduler=None) -> tuple[EnsembleResult, dict]:
    """Fit ``tfs+offset`` and train the BLENDS ensemble on a campaign's training flights;
    the model folder (and training.json) goes to out_dir as one set, replacing what was
    there: the caller decides whether that is allowed. ``epoch_progress(member, epoch,
    train, val)``.

    With ``jobs`` (worker processes) or ``scheduler`` (a Dask address) the samples of the
    flights are built in parallel, one task per flight; they equal the serial ones.
    """
    runs = campaign_runs(data_dir)
    train_names = list(train_runs or runs.splits["train"])
    val_names = list(val_runs or runs.splits["val"])
    if not train_names:
        raise ValueError(f"{data_dir}: no training runs (give --train or a campaign.json)")
    rng = np.random.default_rng(config.experiment.seed)
    with output_set(out_dir) as stage:
        result, info = _train_into(stage, runs, train_names, val_names, config, rng, progress,
                                   epoch_progress, jobs, scheduler)
    return result, info


def _train_into(out_dir, runs, train_names, val_names, config, rng, progress, epoch_progress,
                jobs, scheduler):
    timings: dict[str, float] = {}
    start = time.perf_counter()
    train_flights, val_flights = load_flights(runs, train_names), load_flights(runs, val_names)
    train_per_flight, val_per_flight = campaign_samples(
        train_flights, val_flights, config, rng, progress, jobs=jobs, scheduler=scheduler)
    train_samples = [s for samples in train_per_flight for s in samples]
    val_samples = [s for samples in val_per_flight for s in samples]
    by_flight = {f.name: (f.zone, samples)
                 for f, samples in zip(train_flights, train_per_flight, strict=True)}
    train_zones = {f.zone for f in train_flights}
    val_zones = {f.zone for f in val_flights}
    timings["samples_s"] = time.perf_counter() - start
    offset = fit_offset(by_flight)
    missing = sorted(z for z in train_zones - val_zones if z is not None)
    if val_names and missing:
        progress(f"warning: no validation flight from training zone(s) {missing}")
    progress(f"training {config.blends.ensemble_members} member(s) on {len(train_samples)} "
             f"samples ({len(val_samples)} validation)")
    result = train_ensemble(train_samples, val_samples, config, offset, out_dir=out_dir,
                            progress=epoch_progress)
    timings["training_s"] = result.train_seconds
    info = {"train_runs": train_names, "val_runs": val_names,
            "train_zones": sorted(z for z in train_zones if z is not None),
            "val_zones": sorted(z for z in val_zones if z is not None),
            "val_zones_missing": missing,
            "n_train_samples": len(train_samples), "n_val_samples": len(val_samples),
            "train_epochs_total": int(sum(len(s) for s in train_samples)),
            "members": result.members,
            "loss_scales": result.ensemble.training.get("loss_scales"),
            "offset": offset.to_dict(), "calibration": result.ensemble.calibration,
            "label_source": config.experiment.label_source,
            "experiment": to_dict(config.experiment), "filter": to_dict(config.filter),
            "timings_s": timings}
    with atomic_open(Path(out_dir) / "training.json", "w") as fh:
        json.dump(to_jsonable(info), fh, indent=2)
    return result, info


def training_lines(info: dict) -> list[str]:
    """What the console says about a training run: per member the epoch kept and why."""
    lines = []
    for m in info["members"]:
        hist = m["history"]
        best = hist[m["best_epoch"]]
        base = hist[0]
        how = (f"stopped early at epoch {m['epochs_run']} (no better validation score for "
               f"{m['epochs_run'] - m['best_epoch']} epochs)" if m["stopped_early"]
               else f"ran all {m['epochs_run']} epochs")
        lines.append(f"member {m['member']} (seed {m['seed']}): {how}; kept epoch "
                     f"{m['best_epoch']}, validation score {best['val_criterion']:.4f} "
                     f"(start {base['val_criterion']:.4f}; position RMSE "
                     f"{best.get('val_pos_rmse_m') or math.nan:.3f} m, start "
                     f"{base.get('val_pos_rmse_m') or math.nan:.3f})")
    lines.append("The validation score is the checkpoint criterion: per zone ln(position "
                 "MSE / tfs+offset's) plus a penalty on overconfidence beyond tfs+offset's, "
                 "averaged over zones; 0 is tfs+offset, below 0 better. "
                 "Losses are in units of each label's mean square (1 per term = the forward "
                 "filter's own error) plus the Gaussian NLL, whose log-determinant has no "
                 "fixed zero. Training and validation differ in flights and outage lengths "
                 "(validation has every length), and the training loss is a running mean in "
                 "training mode (dropout on, weights changing): compare each with its own "
                 "epoch 0 (tfs+offset), as the epoch lines do.")
    return lines


# ----------------------------------------------------------------------------- smoothing


@dataclasses.dataclass
class SmoothedFlight:
    flight: Flight
    outages: list[tuple[float, float]]
    trajectories: dict[str, Trajectory]
    timings: dict[str, float]
    sample: BlendsSample | None  # with a model
    classical: ClassicalResult


def smooth_flight(flight: Flight, model: BlendsEnsemble | InferenceModel | None, config: Config,
                  outages: Sequence[tuple[float, float]],
                  progress: Progress = _quiet) -> SmoothedFlight:
    """EKF, TFS, RTSS and, with a model, tfs+offset (when the model has one) and BLENDS on
    one flight with the outages applied."""
    result = run_classical(flight, config.filter, outages, progress=progress)
    sample = None
    trajectories = dict(result.trajectories)
    timings = dict(result.timings)
    if model is not None:
        sample = build_sample(result)
        progress("BLENDS")
        if not isinstance(model, BlendsEnsemble):  # one network (or training's BlendsModel)
            model = BlendsEnsemble([model])
        start = time.perf_counter()
        pred = model.predict(sample)
        if pred.offset is not None:
            trajectories["tfs+offset"] = blends_trajectory(sample, *pred.offset, "tfs+offset")
        trajectories["blends"] = blends_trajectory(sample, *pred.blends)
        trajectories["blends"].meta["shrink_weight_mean"] = float(np.mean(pred.weight))
        timings["blends"] = time.perf_counter() - start
    return SmoothedFlight(flight, list(outages), trajectories, timings, sample, result)


# ----------------------------------------------------------------------------- evaluation


def _oracle_tfs(oracle_flight: Flight | None, config: Config, outages) -> Trajectory | None:
    if oracle_flight is None:
        return None
    result = run_classical(oracle_flight, config.filter, outages, ("ekf", "tfs"))
    tr = result.trajectories["tfs"]
    return dataclasses.replace(tr, method="tfs_oracle")


def paper_outage_rng(seed: int, flight: Flight) -> np.random.Generator:
    """The generator of a flight's single evaluation outage: its own stream, from the seed
    and the flight's name, so the headline table does not change with the Monte Carlo
    count or with the other flights evaluated beside it."""
    return np.random.default_rng([seed, zlib.crc32(flight.name.encode())])


def warm_up(model: BlendsEnsemble | InferenceModel | None, config: Config) -> float:
    """:func:`blends.pipeline.warm_up_with` the whole chain, BLENDS included (its network
    runs in numpy: only the kernels have a first-call cost)."""
    return warm_up_with(lambda flight: smooth_flight(flight, model, config, ()))


def evaluate_flights(flights: Sequence[Flight], model: BlendsEnsemble | InferenceModel | None,
                     config: Config,
                     report_dir: str | Path, *, oracle_flights: dict[str, Flight] | None = None,
                     monte_carlo: int | None = None,
                     outage_lengths: Sequence[float] | None = None, seed: int | None = None,
                     extra_timings: dict | None = None, notes: Sequence[str] = (),
                     progress: Progress = _quiet) -> dict:
    """The paper's protocol, Monte Carlo placements and outage lengths; writes the report."""
    # The report's plotting, map and table modules (matplotlib, folium) are imported
    # here: smoothing a flight needs none of them, and they cost seconds of its start-up.
    from blends.evaluation import plots
    from blends.evaluation.learning_report import (
        accuracy_honesty_table,
        plot_training_curves,
        zone_kind,
        zone_kind_summary,
        zone_kind_table,
    )
    from blends.evaluation.map_page import FlightTracks, truth_columns, write_map_page
    from blends.evaluation.report import write_report

    exp = config.experiment
    n_mc = exp.monte_carlo if monte_carlo is None else monte_carlo
    lengths = tuple(exp.outage_lengths_s if outage_lengths is None else outage_lengths)
    seed = exp.seed if seed is None else seed
    rng = np.random.default_rng(seed)  # the Monte Carlo placements
    start_all = time.perf_counter()
    report_dir = Path(report_dir)
    fig_dir = report_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    oracle_flights = oracle_flights or {}
    metrics_flights, figures, timings = {}, {}, dict(extra_timings or {})
    mc_runs: dict[str, list] = {}
    quality: dict[str, dict] = {}
    runs_by_length: dict[float, list] = {float(L): [] for L in lengths}
    map_tracks = []
    if flights:
        progress("warming up (compiled kernels)")
        timings["warm_up_s"] = warm_up(model, config)
    trained_zones = (model.offset.zones if isinstance(model, BlendsEnsemble)
                     and model.offset is not None else None)
    runs_by_kind: dict[str, list] = {}
    for flight in flights:
        # The seed paper's protocol: one outage at a random place.
        progress(f"{flight.name}: paper protocol")
        outages = random_outages(flight, 1, exp.test_outage_s,
                                 paper_outage_rng(seed, flight), exp.outage_margin_s)
        smoothed = smooth_flight(flight, model, config, outages)
        quality[flight.name] = assemble_quality(smoothed.classical, require_plausible(flight),
                                                config.filter.gating_probability)
        trajectories = {**smoothed.trajectories, **flight.peers}  # px4: its own GNSS
        oracle = _oracle_tfs(oracle_flights.get(flight.name), config, outages)
        if oracle is not None:
            trajectories["tfs_oracle"] = oracle
        flight_dir = report_dir / flight.name
        flight_dir.mkdir(parents=True, exist_ok=True)
        write_trajectory_csvs(flight_dir, smoothed.trajectories, flight.ref)
        series = compute_series(flight, trajectories)
        metrics_flights[flight.name] = evaluate_methods(flight, trajectories, outages,
                                                        timings=smoothed.timings, series=series)
        kind = zone_kind(flight.zone, trained_zones)
        metrics_flights[flight.name]["zone_kind"] = kind
        runs_by_kind.setdefault(kind, []).append(metrics_flights[flight.name])
        timings[flight.name] = smoothed.timings
        t0 = flight.t0
        base = fig_dir / flight.name
        map_tracks.append(FlightTracks(
            flight.name, t0, {m: trajectory_columns(tr, flight.ref)
                              for m, tr in trajectories.items()},
            truth_columns(flight), outages))
        figures[f"{flight.name}: trajectories"] = plots.plot_trajectory(
            flight, trajectories, outages, f"{base}_trajectory.png")
        figures[f"{flight.name}: PRMSE improvement over the EKF"] = \
            plots.plot_prmse_improvement(metrics_flights[flight.name],
                                         f"{base}_prmse_improvement.png")
        figures[f"{flight.name}: PCI"] = plots.plot_pci(
            series, f"{base}_pci.png", t0=t0, outages=outages, flight_name=flight.name,
            reference="ekf")
        figures[f"{flight.name}: position error with 3-sigma bounds"] = \
            plots.plot_position_errors(series, f"{base}_errors.png", t0=t0, outages=outages,
                                       flight_name=flight.name,
                                       methods=[m for m in trajectories if m != "tfs_oracle"])
        figures[f"{flight.name}: NEES"] = plots.plot_nees(
            series, f"{base}_nees.png", t0=t0, outages=outages, flight_name=flight.name)
        if smoothed.classical.backward is not None:
            separation = forward_backward_separation(
                smoothed.classical.forward.records, smoothed.classical.backward, flight.ref)
            metrics_flights[flight.name]["separation"] = separation_summary(separation)
            figures[f"{flight.name}: forward/backward separation"] = plots.plot_separation(
                separation, f"{base}_separation.png", t0=t0, outages=outages,
                flight_name=flight.name)

        # Beyond the paper: Monte Carlo placements for each outage length.
        for length in lengths:
            for i in range(n_mc):
                progress(f"{flight.name}: {length:g} s outages, placement {i + 1}/{n_mc}")
                try:
                    outs = random_outages(flight, 1, length, rng, exp.outage_margin_s)
                except ValueError:
                    break
                sm = smooth_flight(flight, model, config, outs)
                trs = dict(sm.trajectories)
                orc = _oracle_tfs(oracle_flights.get(flight.name), config, outs)
                if orc is not None:
                    trs["tfs_oracle"] = orc
                run = evaluate_methods(flight, trs, outs, timings=sm.timings)
                runs_by_length[float(length)].append(run)
                if float(length) == float(exp.test_outage_s):
                    mc_runs.setdefault(flight.name, []).append(run)
                    runs_by_kind[kind].append(run)
    monte_carlo_summary = {name: summarize_runs(r) for name, r in mc_runs.items() if r}
    length_summary = summarize_outage_lengths({L: r for L, r in runs_by_length.items() if r})
    if any(runs_by_length.values()):
        figures["Maximum horizontal error inside the outage against its length"] = \
            plots.plot_outage_error_vs_length(
                outage_error_by_length({L: r for L, r in runs_by_length.items() if r}),
                fig_dir / "outage_error_vs_length.png",
                title="Maximum horizontal error inside the outage (Monte Carlo)")
    for name, r in mc_runs.items():
        figures[f"{name}: Monte Carlo 3D PRMSE"] = plots.plot_monte_carlo(
            run_values(r, "prmse_3d"), fig_dir / f"{name}_monte_carlo.png",
            ylabel="3D PRMSE [m]", title=f"{len(r)} placements of a "
                                          f"{exp.test_outage_s:g} s outage", flight_name=name)
    kinds = zone_kind_summary(runs_by_kind)
    metrics = {"flights": metrics_flights, "zone_kinds": kinds}
    sections = [("Per zone kind (mean ± std over flights and placements)",
                 zone_kind_table(kinds)),
                ("Accuracy and covariance honesty (position NEES beside PCI)",
                 accuracy_honesty_table(metrics))]
    members = (model.training.get("members") if isinstance(model, BlendsEnsemble) else None)
    if members:
        figures["BLENDS training curves"] = plot_training_curves(
            members, fig_dir / "training_curves.png")
    feature_set = model.config.feature_set if model is not None else None
    progress("writing the report and the map page")
    write_map_page(report_dir / "map.html", map_tracks)
    # Everything above, this call included (the report itself takes well under a second).
    timings["evaluation_s"] = time.perf_counter() - start_all
    write_report(report_dir, metrics, figures, to_dict(config), monte_carlo=monte_carlo_summary,
                 outage_lengths=length_summary, timings=timings, feature_set=feature_set,
                 notes=tuple(notes), sections=sections,
                 links={"Interactive map of the trajectories (map.html)": "map.html"})
    return {"flights": metrics_flights, "zone_kinds": kinds, "monte_carlo": monte_carlo_summary,
            "outage_lengths": length_summary, "timings_s": timings, "quality": quality}


def load_model(model_dir: str | Path) -> BlendsEnsemble:
    """The BLENDS ensemble (with tfs+offset) of a model folder, or a bare checkpoint."""
    return BlendsEnsemble.load(model_dir)


def model_base_mismatch(model_dir: str | Path, config: FilterConfig) -> str | None:
    """Why the model in ``model_dir`` cannot run on ``config``'s filter base (15 states vs
    the GNSS error states, ``filter.gnss_error_state``), None when it can. Reads only the
    ensemble's description (a bare checkpoint, and a model that does not record the key,
    was trained on the 15 states); not waived by ``--any-filter-config``."""
    from blends.learning.ensemble import ENSEMBLE_FILE, base_mismatch_message

    try:
        doc = json.loads((Path(model_dir) / ENSEMBLE_FILE).read_text())
        trained = doc.get("gnss_error_state", "off")
    except (OSError, ValueError, AttributeError):
        trained = "off"  # the model's own loader names a broken description
    if trained == config.gnss_error_state:
        return None
    return f"{model_dir}: {base_mismatch_message(trained, config.gnss_error_state)}"


# Filter settings of numerical precision only: they move the sigmas by less than 1 % (see
# FilterConfig), which a model does not notice, so a model trained under another value
# serves (the default covariance rate was 50 Hz before the fifth session).
PRECISION_ONLY_FILTER_KEYS = frozenset({"covariance_rate_hz"})


def filter_config_mismatch(model_dir: str | Path, config: FilterConfig) -> list[str] | None:
    """``filter.key: trained value, now value`` for every filter setting that differs from
    the one the model in ``model_dir`` was trained with (its training.json), apart from
    :data:`PRECISION_ONLY_FILTER_KEYS`; None when the model has no such record."""
    path = Path(model_dir) / "training.json"
    try:
        trained = json.loads(path.read_text())["filter"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    now = json.loads(json.dumps(to_dict(config)))

    def differences(a, b, prefix):
        # Keys the training did not record came later, with defaults that keep behaviour.
        out = []
        for key in sorted(a):
            va, vb = a[key], b.get(key)
            if isinstance(va, dict) and isinstance(vb, dict):
                out += differences(va, vb, f"{prefix}{key}.")
            elif va != vb and not (prefix == "" and key in PRECISION_ONLY_FILTER_KEYS):
                out.append(f"filter.{prefix}{key}: trained {va!r}, now {vb!r}")
        return out

    return differences(trained, now, "")


# ----------------------------------------------------------------------------- the demo

# The seed paper's figures, to compare against in the demo's closing lines.
PAPER_3D_IMPROVEMENT_PCT = (16.7, 25.6)


def quick_config(config: Config) -> Config:
    """Fewer epochs, members, realizations and placements: the demo in a few minutes."""
    return dataclasses.replace(
        config,
        blends=dataclasses.replace(config.blends, epochs=min(config.blends.epochs, 8),
                                   ensemble_members=min(config.blends.ensemble_members, 2)),
        experiment=dataclasses.replace(config.experiment, train_realizations=2, monte_carlo=2,
                                       outage_lengths_s=(10.0,)))


def _campaign(out: Path, config: Config, seed, quick: bool, oracle: bool) -> Path:
    """Simulate the campaign, or reuse the one already there for the same settings."""
    from blends.data.simulator import simulate_campaign

    manifest = out / "campaign.json"
    if manifest.exists():
        doc = json.loads(manifest.read_text())
        want_seed = config.simulator.seed if seed is None else seed
        if (doc.get("seed") == want_seed and bool(doc.get("quick")) == quick
                and bool(doc.get("oracle")) == oracle
                and doc.get("config") == json.loads(json.dumps(to_dict(config.simulator)))):
            return out
    simulate_campaign(out, config, seed=seed, quick=quick, oracle=oracle, overwrite=True)
    return out


def run_demo(out_dir: str | Path, config: Config, *, seed: int | None = None,
             quick: bool = False, progress: Progress = _quiet,
             epoch_progress: Callable[[int, int, float, float], None] | None = None) -> dict:
    """Simulate (or reuse) the campaign and its oracle twin, train, evaluate, report."""
    from blends.evaluation.learning_report import zone_kind_lines

    out = Path(out_dir)
    if quick:
        config = quick_config(config)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    progress("simulating the campaign")
    data = _campaign(out / "campaign", config, seed, quick, oracle=False)
    progress("simulating its oracle twin (no systematic GNSS errors)")
    oracle_dir = _campaign(out / "campaign_oracle", config, seed, quick, oracle=True)
    timings["simulate_s"] = time.perf_counter() - start

    result, info = train_campaign(data, out / "model", config, progress=progress,
                                  epoch_progress=epoch_progress)
    timings["training_samples_s"] = info["timings_s"]["samples_s"]
    timings["training_s"] = info["timings_s"]["training_s"]

    runs = campaign_runs(data)
    test_names = runs.splits["test"]
    flights = load_flights(runs, test_names)
    oracle = {f.name: f for f in load_flights(campaign_runs(oracle_dir), test_names)}
    kept = ", ".join(str(m["best_epoch"]) for m in info["members"])
    notes = (f"Training: {info['n_train_samples']} samples from {len(info['train_runs'])} "
             f"flights (zones {info['train_zones']}), {len(info['members'])} ensemble "
             f"member(s), epochs kept {kept}, labels: {config.experiment.label_source}.",
             "TFS+offset: the TFS minus the mean GNSS-minus-RTK offset of the training "
             "flights (per zone where the zone was trained on, else over all), its spread "
             "added to the position covariance" + (
                 "; with the Gauss-Markov GNSS error states, fused as the prior of the GNSS "
                 "error in place of the generic one" if config.filter.gnss_error_state != "off"
                 else "") + ". BLENDS learns the residual of it.",
             "tfs_oracle: the TFS on the oracle twin of each test flight (same IMU, GNSS "
             "without campaign/zone offsets, Gauss-Markov error and latency): the accuracy "
             "a perfect GNSS bias model could reach.")
    metrics = evaluate_flights(flights, result.ensemble, config, out / "report",
                               oracle_flights=oracle, extra_timings=timings, notes=notes,
                               progress=progress)
    timings["evaluation_s"] = metrics["timings_s"]["evaluation_s"]
    lines = [f"report: {out / 'report' / 'report.html'} (and report.md, metrics.json)",
             "timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())]
    lines += training_lines(info)
    lines += zone_kind_lines(metrics["zone_kinds"])
    imps = [(fm["methods"].get("blends", {}).get("improvement_pct") or {}).get("3d")
            for fm in metrics["flights"].values()]
    imps = [v for v in imps if v is not None]
    if imps:
        lines.append(f"BLENDS 3D PRMSE improvement over the EKF, paper protocol: "
                     f"{np.mean(imps):+.1f} ± {np.std(imps):.1f} % over {len(imps)} test "
                     f"flights (seed paper: {PAPER_3D_IMPROVEMENT_PCT[0]} % and "
                     f"{PAPER_3D_IMPROVEMENT_PCT[1]} % on its two flights)")
    return {"metrics": metrics, "timings": timings, "training": info, "summary_lines": lines}
