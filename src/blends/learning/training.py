"""Training over prepared samples, prediction, and evaluation of a BLENDS model.

Samples come from upstream with their outages already applied and the filters already
run (several outage realizations per flight); nothing is inserted or re-run here.
The normalization is fitted on the training samples only. Each optimizer step takes
``batch_size`` whole flights (their windows batched together, padded with key-padding
masks); the loss is the mean over all their epochs. AdamW, linear warm-up then cosine
decay, gradient-norm clipping. The validation loss is evaluated before training (the
initial network is exactly the TFS) and after every epoch, and the best state is kept,
so the returned model is never worse on the validation set than the TFS it starts from.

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
from blends.learning.loss import bcl_loss, nees
from blends.learning.network import BlendsModel, Prepared
from blends.navigation.state import DP


@contextlib.contextmanager
def torch_settings(num_threads: int, deterministic: bool = False):
    """Temporarily limit torch's threads (and optionally force determinism)."""
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(1, min(2, int(num_threads))))
    if deterministic:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.use_deterministic_algorithms(old_det)


@dataclass
class TrainResult:
    model: BlendsModel
    history: list[dict]  # one entry per epoch, epoch 0 = the initial (TFS) network
    best_epoch: int
    best_val_loss: float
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


def _evaluate_prepared(model: BlendsModel, prepared: list[Prepared]) -> dict:
    """Loss (mean over all epochs) and its terms, and the position RMSE, in eval mode."""
    model.net.eval()
    tot, terms, sq_pos, n = 0.0, {}, 0.0, 0
    with torch.no_grad():
        for p in prepared:
            dx_s, P_s = model.fuse([p])
            loss, parts = bcl_loss(p.d_label, dx_s, P_s, model.config)
            tot += float(loss) * p.k
            for key, v in parts.items():
                terms[key] = terms.get(key, 0.0) + v * p.k
            sq_pos += float(((p.d_label[:, DP] - dx_s[:, DP]) ** 2).sum())
            n += p.k
    if n == 0:
        return {"loss": float("nan"), "pos_rmse_m": float("nan")}
    out = {"loss": tot / n, "pos_rmse_m": math.sqrt(sq_pos / n)}
    out.update({key: v / n for key, v in terms.items()})
    return out


def train(
    train_samples: Sequence[BlendsSample],
    val_samples: Sequence[BlendsSample],
    config: BlendsConfig | Config,
    out_dir: str | Path | None = None,
    progress: Callable[[int, float, float], None] | None = None,
    seed: int | None = None,
) -> TrainResult:
    """Train a BLENDS model; see the module docstring.

    ``seed`` defaults to ``config.seed``. ``progress(epoch, train_loss, val_loss)`` is
    called after each training epoch (1-based). Without validation samples, the final
    weights are kept and val_loss is NaN. With ``out_dir`` the best model is saved there
    as a checkpoint (:mod:`blends.learning.checkpoint`).
    """
    cfg = _blends_config(config)
    seed = cfg.seed if seed is None else int(seed)
    train_samples, val_samples = list(train_samples), list(val_samples)
    if not train_samples:
        raise ValueError("train: no training samples")
    _check_labelled(train_samples, "train_samples")
    _check_labelled(val_samples, "val_samples")
    names = feature_names(cfg.feature_set)

    with torch_settings(cfg.num_threads, deterministic=True), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        feats = [compute_features(s, cfg) for s in train_samples]
        normalizer = FeatureNormalizer.fit(feats, cfg.feature_clip)
        model = BlendsModel(cfg, names, normalizer)
        train_prep = [model.prepare(s, f) for s, f in zip(train_samples, feats, strict=True)]
        del feats
        val_prep = [model.prepare(s) for s in val_samples]

        optimizer = torch.optim.AdamW(
            model.net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay
        )
        steps_per_epoch = math.ceil(len(train_prep) / cfg.batch_size)
        total_steps = cfg.epochs * steps_per_epoch
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: _lr_factor(step, total_steps, cfg)
        )

        val0 = _evaluate_prepared(model, val_prep) if val_prep else {"loss": float("nan")}
        history = [{"epoch": 0, "train_loss": float("nan"), "val": val0, "lr": 0.0}]
        best_state = copy.deepcopy(model.net.state_dict())
        best_epoch, best_val = 0, val0["loss"]
        steps, t_train = 0, 0.0

        for epoch in range(1, cfg.epochs + 1):
            model.net.train()
            order = rng.permutation(len(train_prep))
            t0 = time.perf_counter()
            loss_sum, epochs_sum = 0.0, 0
            for b in range(steps_per_epoch):
                batch = [train_prep[i] for i in order[b * cfg.batch_size:(b + 1) * cfg.batch_size]]
                dx_s, P_s = model.fuse(batch)
                label = torch.cat([p.d_label for p in batch])
                loss, _ = bcl_loss(label, dx_s, P_s, cfg)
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
            val = _evaluate_prepared(model, val_prep) if val_prep else {"loss": float("nan")}
            history.append({"epoch": epoch, "train_loss": train_loss, "val": val,
                            "lr": optimizer.param_groups[0]["lr"]})
            if progress is not None:
                progress(epoch, train_loss, val["loss"])
            if not val_prep or val["loss"] < best_val:
                best_state = copy.deepcopy(model.net.state_dict())
                best_epoch, best_val = epoch, val["loss"]
            elif cfg.patience_epochs and epoch - best_epoch >= cfg.patience_epochs:
                break

        model.net.load_state_dict(best_state)
        model.net.eval()

    summary = {
        "seed": seed,
        "best_epoch": best_epoch,
        "best_val_loss": best_val,
        "epochs_run": len(history) - 1,
        "steps": steps,
        "train_seconds": t_train,
        "n_train_samples": len(train_samples),
        "n_val_samples": len(val_samples),
        "train_epochs_total": int(sum(len(s) for s in train_samples)),
        "history": [{"epoch": h["epoch"], "train_loss": h["train_loss"],
                     "val_loss": h["val"]["loss"]} for h in history],
    }
    ckpt = None
    if out_dir is not None:
        save_checkpoint(model, out_dir, extra={"training": summary})
        ckpt = Path(out_dir)
    return TrainResult(model, history, best_epoch, best_val, ckpt, steps, t_train, summary)


def predict(model: BlendsModel, sample: BlendsSample) -> tuple[np.ndarray, np.ndarray]:
    """BLENDS (dx_s (K, 15), P_s (K, 15, 15)) relative to sample.x_ref, numpy float64."""
    with torch_settings(model.config.num_threads), torch.no_grad():
        model.net.eval()
        dx_s, P_s = model.fuse([model.prepare(sample)])
    return dx_s.numpy(), P_s.numpy()


def smooth_sample(model: BlendsModel, sample: BlendsSample) -> tuple[np.ndarray, np.ndarray]:
    """BLENDS smoothed nominal states x_s (K, 16) = boxplus(x_ref, dx_s), and P_s."""
    dx_s, P_s = predict(model, sample)
    return to_state(sample.x_ref, dx_s), P_s


def tfs_fusion(sample: BlendsSample) -> tuple[np.ndarray, np.ndarray]:
    """The classical TFS (dx_s, P_s) of a sample through the same fusion code (D = I, c = 0)."""
    dx_f, dx_b = torch.as_tensor(sample.dx_f), torch.as_tensor(sample.dx_b)
    zeros = torch.zeros_like(dx_f)
    with torch.no_grad():
        dx_s, P_s = blends_fusion(
            dx_f,
            information_from_covariance(sample.P_f),
            dx_b,
            information_from_covariance(sample.P_b),
            zeros,
            zeros,
            zeros,
        )
    return dx_s.numpy(), P_s.numpy()


def evaluate(model: BlendsModel, samples: Sequence[BlendsSample]) -> dict:
    """Loss terms, position RMSE and NEES of BLENDS and of the TFS on labelled samples.

    Returns ``{"blends": {...}, "tfs": {...}, "n_epochs": int}`` with, per method, the
    loss and its terms (means over all epochs), pos_rmse_m, and the mean position and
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
                                       torch.as_tensor(P_s), model.config)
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
