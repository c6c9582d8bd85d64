"""Training over prepared samples, prediction, and evaluation of a BLENDS model.

Samples come from upstream with their outages already applied and the filters already
run (several outage realizations per flight); nothing is inserted or re-run here.
The normalization is fitted on the training samples only. Each optimizer step takes
``batch_size`` samples dealt from different flights (:func:`batch_order`; their windows
batched together, padded with key-padding masks); the loss is the mean over all their
epochs, each term in units of its label's mean square (:class:`LossScales`). AdamW,
linear warm-up then cosine decay, gradient-norm clipping. With an offset corrector the
network works on top of ``tfs+offset`` (leave-one-flight-out offsets for the training
labels). The validation flights (from every training zone) are evaluated before training
(the initial network is exactly the TFS, or tfs+offset: the base) and after every epoch,
and the state with the lowest :func:`checkpoint_score` is kept: per zone the position MSE
relative to the base's plus a penalty on overconfidence beyond the base's, averaged over
zones. The loss is not the criterion: its NLL part, in other units, outvoted position gains
(on campaign 2021 the validation position RMSE fell 1.671 -> 1.627 m by epoch 2 while the
validation loss rose, so epoch 0 was kept). The base scores 0, so the returned model is
the base unless a checkpoint beats it on validation position without collapsing P;
``patience_epochs`` without improvement stop the run early.

Reproducibility: the global torch RNG is forked, seeded with ``seed`` and restored
afterwards; deterministic algorithms are switched on for the run; the same seed, data,
configuration and thread count give the same weights on CPU.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from blends.config import BlendsConfig, Config
from blends.learning.checkpoint import save_checkpoint
from blends.learning.dataset import BlendsSample
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.fusion import blends_fusion, information_from_covariance, to_state
from blends.learning.inference import Prepared, offset_terms, prepare_sample
from blends.learning.loss import LossScales, bcl_loss, nees
from blends.learning.network import BlendsModel
from blends.learning.offset import OffsetCorrector
from blends.navigation.state import DP


@contextlib.contextmanager
def torch_settings(num_threads: int, deterministic: bool = False):
    """Temporarily limit torch's threads (and optionally force determinism).

    use_deterministic_algorithms is called only to change the setting: any call imports
    torch._inductor, seconds of start-up that inference does not need."""
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(1, min(2, int(num_threads))))
    switch = deterministic and not old_det
    if switch:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        if switch:
            torch.use_deterministic_algorithms(old_det)


@dataclass
class TrainResult:
    model: BlendsModel
    history: list[dict]  # one entry per epoch, epoch 0 = the initial (TFS) network
    best_epoch: int
    best_val_criterion: float
    checkpoint: Path | None = None
    steps: int = 0
    train_seconds: float = 0.0
    summary: dict = field(default_factory=dict)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.train_seconds if self.train_seconds > 0 else float("nan")


def _blends_config(config: BlendsConfig | Config) -> BlendsConfig:
    return config.blends if isinstance(config, Config) else config


def _check_labelled(samples: Sequence[BlendsSample], what: str) -> None:
    for s in samples:
        if not isinstance(s, BlendsSample):
            raise TypeError(f"{what}: expected BlendsSample, got {type(s).__name__}")
        if s.d_label is None:
            raise ValueError(f"{what}: sample {s.name!r} has no label")


def _lr_factor(step: int, total: int, config: BlendsConfig) -> float:
    warm = max(1, round(config.warmup_fraction * total))
    if step < warm:
        return (step + 1) / warm
    prog = min(1.0, (step - warm) / max(1, total - warm))
    lo = config.min_lr_fraction
    return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * prog))


CONSISTENT_POSITION_NEES = 3.0  # mean position NEES of a consistent estimator (3 dof)
_MSE_FLOOR_M2 = 1e-12  # keeps the ratio finite for a label equal to the estimate


def checkpoint_score(zones: dict, base: dict, overconfidence_weight: float
                     ) -> tuple[float, dict]:
    """The checkpoint criterion: how much better than the base (the untrained network,
    i.e. tfs+offset or the TFS) a candidate is on the validation flights, per zone.

    ``zones`` and ``base`` map each validation zone to its mean squared 3D position error
    ``pos_mse_m2`` and mean position NEES ``nees_position`` (candidate and base on the same
    samples). Per zone, in log units so that both terms compare:

        ln(MSE / MSE_base) + w max(0, ln(NEES / max(NEES_base, 3)))

    The first term is the position gain (negative when better); the second penalizes only
    overconfidence the base did not already have: a covariance that shrinks with the error
    (NEES unchanged) or stays honest (NEES <= 3) costs nothing, one collapsed faster than
    the error grows the penalty. The score is the mean over zones (every training zone
    counts alike); the base scores exactly 0, so a checkpoint replaces it only when it
    wins on position without buying it with confidence. Returns (score, per-zone scores).
    """
    per_zone = {}
    for z, b in base.items():
        c = zones[z]
        gain = math.log(max(c["pos_mse_m2"], _MSE_FLOOR_M2) / max(b["pos_mse_m2"], _MSE_FLOOR_M2))
        ref = max(b["nees_position"], CONSISTENT_POSITION_NEES)
        over = max(0.0, math.log(c["nees_position"] / ref)) if c["nees_position"] > 0 else 0.0
        per_zone[z] = gain + overconfidence_weight * over
    return float(np.mean(list(per_zone.values()))), per_zone


def _evaluate_prepared(model: BlendsModel, prepared: list[Prepared],
                       scales: LossScales | None = None) -> dict:
    """Loss (mean over all epochs) and its terms, the position RMSE, and per zone the mean
    loss (``loss_by_zone``) and the position figures of :func:`checkpoint_score`
    (``zones``), in eval mode."""
    model.net.eval()
    tot, terms, sq_pos, n = 0.0, {}, 0.0, 0
    by_zone: dict = {}
    with torch.no_grad():
        for p in prepared:
            dx_s, P_s = model.fuse([p])
            label = torch.as_tensor(p.d_label)
            loss, parts = bcl_loss(label, dx_s, P_s, model.config, scales)
            sq = float(((label[:, DP] - dx_s[:, DP]) ** 2).sum())
            ne = float(nees(p.d_label, dx_s.numpy(), P_s.numpy())["position"].sum())
            z = by_zone.setdefault(str(p.zone), np.zeros(4))
            z += (float(loss) * p.k, sq, ne, p.k)
            tot += float(loss) * p.k
            for key, v in parts.items():
                terms[key] = terms.get(key, 0.0) + v * p.k
            sq_pos += sq
            n += p.k
    if n == 0:
        return {"loss": float("nan"), "pos_rmse_m": float("nan"), "criterion": float("nan")}
    out = {"loss": tot / n, "pos_rmse_m": math.sqrt(sq_pos / n),
           "loss_by_zone": {z: v[0] / v[3] for z, v in by_zone.items()},
           "zones": {z: {"pos_mse_m2": v[1] / v[3], "nees_position": v[2] / v[3]}
                     for z, v in by_zone.items()}}
    out.update({key: v / n for key, v in terms.items()})
    return out


def _scored(val: dict, base: dict | None, config: BlendsConfig) -> dict:
    """``val`` with its checkpoint ``criterion`` (and per zone) against ``base``'s zones."""
    if base is None or "zones" not in val:
        return val
    score, per_zone = checkpoint_score(val["zones"], base["zones"],
                                       config.checkpoint_overconfidence_weight)
    return dict(val, criterion=score, criterion_by_zone=per_zone)


def sample_offsets(samples: Sequence[BlendsSample], offset: OffsetCorrector | None,
                   leave_one_out: bool) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """The ``tfs+offset`` base of each sample; training flights leave themselves out, so
    the residual the network learns is the one a new flight of that zone shows."""
    if offset is None:
        return [None] * len(samples)
    return [offset.correction(s.zone, exclude=s.name if leave_one_out else None)[:2]
            for s in samples]


def loss_scales(samples: Sequence[BlendsSample]) -> LossScales:
    """Label variances of the training samples (see :class:`LossScales`)."""
    return LossScales.fit(torch.as_tensor(np.concatenate([s.d_label for s in samples])))


@dataclass
class TrainingData:
    """Everything the members of an ensemble share: normalization, prepared samples."""

    normalizer: FeatureNormalizer
    names: list[str]
    train_prep: list[Prepared]
    val_prep: list[Prepared]
    scales: LossScales
    flights: list[str]  # flight name of each training sample
    n_train_epochs: int


def prepare_training(train_samples: Sequence[BlendsSample], val_samples: Sequence[BlendsSample],
                     config: BlendsConfig | Config,
                     offset: OffsetCorrector | None = None) -> TrainingData:
    cfg = _blends_config(config)
    train_samples, val_samples = list(train_samples), list(val_samples)
    if not train_samples:
        raise ValueError("train: no training samples")
    _check_labelled(train_samples, "train_samples")
    _check_labelled(val_samples, "val_samples")
    names = feature_names(cfg.feature_set, cfg.context_groups)
    feats = [compute_features(s, cfg) for s in train_samples]
    normalizer = FeatureNormalizer.fit(feats, cfg.feature_clip)
    off_train = sample_offsets(train_samples, offset, leave_one_out=True)
    off_val = sample_offsets(val_samples, offset, leave_one_out=False)
    train_prep = [prepare_sample(s, cfg, normalizer, f, o)
                  for s, f, o in zip(train_samples, feats, off_train, strict=True)]
    del feats
    val_prep = [prepare_sample(s, cfg, normalizer, offset=o)
                for s, o in zip(val_samples, off_val, strict=True)]
    return TrainingData(normalizer, names, train_prep, val_prep,
                        loss_scales(train_samples), [s.name for s in train_samples],
                        int(sum(len(s) for s in train_samples)))


def batch_order(flights: Sequence[str], rng: np.random.Generator) -> np.ndarray:
    """A permutation in which consecutive samples come from different flights where
    possible: each flight's realizations are shuffled and dealt out round by round, so a
    batch mixes flights (and zones) instead of repeating one flight's outages."""
    flights = list(flights)
    rank = np.zeros(len(flights))
    for name in dict.fromkeys(flights):  # first-seen order: a set's follows PYTHONHASHSEED
        idx = [i for i, f in enumerate(flights) if f == name]
        rank[idx] = rng.permutation(len(idx))
    return np.lexsort((rng.random(len(flights)), rank))


def train_member(data: TrainingData, config: BlendsConfig | Config, seed: int,
                 progress: Callable[[int, float, float], None] | None = None
                 ) -> tuple[BlendsModel, list[dict], int, float, int, float, bool]:
    """One network on prepared data: (model, history, best epoch, best criterion, steps,
    seconds, stopped early). History epoch 0 is the initial network (the base)."""
    cfg = _blends_config(config)
    train_prep, val_prep = data.train_prep, data.val_prep
    with torch_settings(cfg.num_threads, deterministic=True), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        model = BlendsModel(cfg, data.names, data.normalizer)
        optimizer = torch.optim.AdamW(
            model.net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay
        )
        steps_per_epoch = math.ceil(len(train_prep) / cfg.batch_size)
        total_steps = cfg.epochs * steps_per_epoch
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: _lr_factor(step, total_steps, cfg)
        )
        nan = {"loss": float("nan"), "criterion": float("nan")}
        val0 = _evaluate_prepared(model, val_prep, data.scales) if val_prep else nan
        # The untrained network is the base (its heads start at zero): criterion 0.
        base = val0 if val_prep else None
        val0 = _scored(val0, base, cfg)
        train0 = _evaluate_prepared(model, train_prep, data.scales)
        history = [{"epoch": 0, "train_loss": train0["loss"], "val": val0, "lr": 0.0}]
        if progress is not None:
            progress(0, train0["loss"], val0["criterion"])
        best_state = copy.deepcopy(model.net.state_dict())
        best_epoch, best_val = 0, val0["criterion"]
        steps, t_train, stopped = 0, 0.0, False

        for epoch in range(1, cfg.epochs + 1):
            model.net.train()
            order = batch_order(data.flights, rng)
            t0 = time.perf_counter()
            loss_sum, epochs_sum = 0.0, 0
            for b in range(steps_per_epoch):
                batch = [train_prep[i] for i in order[b * cfg.batch_size:(b + 1) * cfg.batch_size]]
                dx_s, P_s = model.fuse(batch)
                label = torch.cat([torch.as_tensor(p.d_label) for p in batch])
                loss, _ = bcl_loss(label, dx_s, P_s, cfg, data.scales)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite training loss at epoch {epoch}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.net.parameters(), cfg.grad_clip_norm)
                optimizer.step()
                scheduler.step()
                steps += 1
                k = label.shape[0]
                loss_sum += loss.item() * k
                epochs_sum += k
            t_train += time.perf_counter() - t0
            train_loss = loss_sum / epochs_sum
            val = _scored(_evaluate_prepared(model, val_prep, data.scales), base, cfg) \
                if val_prep else nan
            history.append({"epoch": epoch, "train_loss": train_loss, "val": val,
                            "lr": optimizer.param_groups[0]["lr"]})
            if progress is not None:
                progress(epoch, train_loss, val["criterion"])
            if not val_prep or val["criterion"] < best_val:
                best_state = copy.deepcopy(model.net.state_dict())
                best_epoch, best_val = epoch, val["criterion"]
            elif cfg.patience_epochs and epoch - best_epoch >= cfg.patience_epochs:
                stopped = epoch < cfg.epochs
                break

        model.net.load_state_dict(best_state)
        model.net.eval()
    return model, history, best_epoch, best_val, steps, t_train, stopped


def history_summary(history: list[dict]) -> list[dict]:
    terms = ("Lp", "Lv", "LR", "Lc", "Lnll")
    return [{"epoch": h["epoch"], "train_loss": h["train_loss"], "val_loss": h["val"]["loss"],
             "val_criterion": h["val"].get("criterion"),
             "val_terms": {k: h["val"][k] for k in terms if k in h["val"]},
             "val_loss_by_zone": h["val"].get("loss_by_zone"),
             "val_criterion_by_zone": h["val"].get("criterion_by_zone"),
             "val_zones": h["val"].get("zones"),
             "val_pos_rmse_m": h["val"].get("pos_rmse_m"), "lr": h["lr"]} for h in history]


def train(
    train_samples: Sequence[BlendsSample],
    val_samples: Sequence[BlendsSample],
    config: BlendsConfig | Config,
    out_dir: str | Path | None = None,
    progress: Callable[[int, float, float], None] | None = None,
    seed: int | None = None,
    offset: OffsetCorrector | None = None,
) -> TrainResult:
    """Train one BLENDS network; see the module docstring.

    ``seed`` defaults to ``config.seed``. ``progress(epoch, train_loss, val_loss)`` is
    called for the initial network (epoch 0, both losses in eval mode) and after each
    training epoch (val_loss is the checkpoint criterion, :func:`checkpoint_score`). Without
    validation samples, the final weights are kept and val_loss
    is NaN. With ``offset`` the network works on top of ``tfs+offset`` (see
    :meth:`BlendsModel.fuse`). With ``out_dir`` the best model is saved there.
    """
    cfg = _blends_config(config)
    seed = cfg.seed if seed is None else int(seed)
    data = prepare_training(train_samples, val_samples, cfg, offset)
    model, history, best_epoch, best_val, steps, t_train, stopped = train_member(
        data, cfg, seed, progress)
    summary = {
        "seed": seed,
        "best_epoch": best_epoch,
        "best_val_criterion": best_val,
        "epochs_run": len(history) - 1,
        "stopped_early": stopped,
        "steps": steps,
        "train_seconds": t_train,
        "n_train_samples": len(data.train_prep),
        "n_val_samples": len(data.val_prep),
        "train_epochs_total": data.n_train_epochs,
        "loss_scales": data.scales.to_dict(),
        "history": history_summary(history),
    }
    ckpt = None
    if out_dir is not None:
        save_checkpoint(model, out_dir, extra={"training": summary})
        ckpt = Path(out_dir)
    return TrainResult(model, history, best_epoch, best_val, ckpt, steps, t_train, summary)


def predict(model, sample: BlendsSample) -> tuple[np.ndarray, np.ndarray]:
    """BLENDS (dx_s (K, 15), P_s (K, 15, 15)) relative to sample.x_ref, numpy float64, by
    the numpy inference path (``model``: a BlendsModel or an InferenceModel)."""
    model = model.inference()
    return model.fuse([model.prepare(sample)])


def smooth_sample(model, sample: BlendsSample) -> tuple[np.ndarray, np.ndarray]:
    """BLENDS smoothed nominal states x_s (K, 16) = boxplus(x_ref, dx_s), and P_s."""
    dx_s, P_s = predict(model, sample)
    return to_state(sample.x_ref, dx_s), P_s


def tfs_fusion(sample: BlendsSample, correction: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """The classical TFS (dx_s, P_s) of a sample through the same fusion code (D = I, c = 0),
    on all its error states (18 with the GNSS error states, whose shared prior is counted
    once); with ``correction`` (:meth:`OffsetCorrector.correction`'s offset and variance)
    tfs+offset instead (:func:`blends.learning.inference.offset_terms`)."""
    terms = offset_terms(sample, correction)
    zeros = np.zeros_like(sample.dx_f)
    dx_s, P_s = blends_fusion(
        sample.dx_f,
        information_from_covariance(sample.P_f),
        sample.dx_b,
        information_from_covariance(sample.P_b),
        zeros,
        zeros,
        zeros,
        terms["base_info"],
        terms["base_vec"],
    )
    if terms["offset_dx"] is not None:
        dx_s = dx_s + terms["offset_dx"]
        P_s = P_s + np.diag(terms["offset_var"])
    return dx_s, P_s


def evaluate(model: BlendsModel, samples: Sequence[BlendsSample],
             scales: LossScales | None = None) -> dict:
    """Loss terms, position RMSE and NEES of BLENDS and of the TFS on labelled samples.

    Returns ``{"blends": {...}, "tfs": {...}, "n_epochs": int}`` with, per method, the
    loss (with ``scales``, in the training's units) and its terms (means over all epochs),
    pos_rmse_m, and the mean position and
    9-state NEES (consistent: about 3 and 9).
    """
    samples = list(samples)
    _check_labelled(samples, "evaluate")
    out = {}
    for method in ("blends", "tfs"):
        acc: dict[str, float] = {}
        n = 0
        for s in samples:
            if method == "blends":
                dx_s, P_s = predict(model, s)
            else:
                dx_s, P_s = tfs_fusion(s)
            with torch.no_grad():
                loss, parts = bcl_loss(torch.as_tensor(s.d_label), torch.as_tensor(dx_s),
                                       torch.as_tensor(P_s), model.config, scales)
            ne = nees(s.d_label, dx_s, P_s)
            vals = dict(parts, loss=float(loss),
                        pos_sq=float(np.mean(np.sum((s.d_label[:, DP] - dx_s[:, DP]) ** 2, -1))),
                        nees_position=float(ne["position"].mean()),
                        nees_nav9=float(ne["nav9"].mean()))
            for key, v in vals.items():
                acc[key] = acc.get(key, 0.0) + v * len(s)
            n += len(s)
        res = {key: v / n for key, v in acc.items()}
        res["pos_rmse_m"] = math.sqrt(res.pop("pos_sq"))
        out[method] = res
    out["n_epochs"] = int(sum(len(s) for s in samples))
    return out
