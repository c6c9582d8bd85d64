"""BLENDS as used: an ensemble of networks on top of ``tfs+offset``, shrunk where it has
not learned.

* K members (same data and normalization, different seeds) each give (dx_i, P_i). The
  ensemble estimate is their mean, with covariance mean(P_i) + cov(dx_i): the members'
  disagreement enters P_s as added uncertainty.
* Shrinkage, per epoch, with a weight w in [0, 1] smoothed over a few seconds:
  w = w_features * w_spread. w_features falls from 1 to 0 as the mean squared z-score of
  the normalized input features (each capped at 16) goes from its training quantile q to
  2q (inputs unlike any seen in training); w_spread falls likewise as the members'
  position spread goes from its validation quantile to twice it. The estimate is
  base + w (ensemble - base), covariance w P_e + (1-w) P_base + w (1-w) d d^T (the
  mixture's), d = ensemble - base.
* The base is ``tfs+offset``, itself faded to the TFS as the feature score goes from 2q
  to 4q: learned parts are used only where they were learned.

Saved as a folder: ``ensemble.json`` (offset, calibration, training summary, each
member's description hash, and its own SHA-256) and one checkpoint per member in
``member_<i>/`` (safetensors + JSON, :mod:`blends.learning.checkpoint`). A folder that
holds a single checkpoint loads as a one-member ensemble without offset or shrinkage.

Prediction is numpy (:mod:`blends.learning.inference`) and imports no torch; the training
functions at the end of this module import it (through :mod:`blends.learning.training`)
when called.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from blends.config import BlendsConfig, Config
from blends.learning.checkpoint import (
    META_FILE,
    CheckpointError,
    _jsonable,
    load_checkpoint,
    metadata_digest,
    read_description,
    read_metadata,
    save_checkpoint,
)
from blends.learning.dataset import BlendsSample
from blends.learning.features import compute_features, window_mean
from blends.learning.inference import InferenceModel, offset_terms, raw_outputs
from blends.learning.offset import OffsetCorrector, flight_residuals, residual_quantity
from blends.navigation.state import DP, NE_GNSS_ERROR

FORMAT = "blends-ensemble"
FORMAT_VERSION = 1
ENSEMBLE_FILE = "ensemble.json"
# The offset's quantity on each filter base (filter.gnss_error_state).
BASE_QUANTITY = {"off": "position", "gauss_markov": "gnss_error"}


def base_mismatch_message(trained: str, now: str) -> str:
    return (f"the model was trained with filter.gnss_error_state {trained!r} and this run "
            f"uses {now!r}: its networks and its offset belong to the base they were learned "
            f"on (the offset is a position correction on the 15-state base, a measurement of "
            f"the GNSS error b with the Gauss-Markov states); set filter.gnss_error_state: "
            f"{trained} or train a model on this base")


def _ramp(x: np.ndarray, q: float) -> np.ndarray:
    """1 up to q, linearly to 0 at 2q."""
    return np.clip(2.0 - x / q, 0.0, 1.0) if q > 0 else np.ones_like(x)


SCORE_Z_CAP = 4.0
SPREAD_FLOOR_M = 0.01


def feature_score(u: np.ndarray) -> np.ndarray:
    """Mean squared z-score of normalized features per epoch, each capped at 4^2 so that a
    few features nearly constant in training cannot alone mark an epoch as unknown
    (about 1 in training; many features far out raise it)."""
    sq = np.square(u)
    np.minimum(sq, SCORE_Z_CAP**2, out=sq)
    return np.mean(sq, axis=-1)


def _mixture(dx_a, P_a, dx_b, P_b, w):
    """w a + (1 - w) b for estimates and the mixture's covariance (w per epoch)."""
    d = dx_a - dx_b
    wc = w[:, None]
    dx = dx_b + wc * d
    # w P_a + (1 - w) P_b + w (1 - w) d d^T, in two (K, n, n) arrays, not five.
    P = np.multiply(P_a, wc[..., None])
    term = np.multiply(P_b, 1.0 - wc[..., None])
    P += term
    np.multiply((w * (1.0 - w))[:, None, None] * d[:, :, None], d[:, None, :], out=term)
    P += term
    return dx, P


@dataclasses.dataclass
class EnsemblePrediction:
    blends: tuple[np.ndarray, np.ndarray]  # (dx_s (K, 15), P_s (K, 15, 15))
    offset: tuple[np.ndarray, np.ndarray] | None  # tfs+offset, same shapes
    weight: np.ndarray  # (K,) share of the networks' correction kept
    offset_weight: np.ndarray  # (K,) share of the offset kept in the base
    spread_m: np.ndarray  # (K,) members' position spread (RMS over axes x sqrt 3)
    feature_score: np.ndarray  # (K,)


class BlendsEnsemble:
    """K BLENDS networks sharing one normalization, with the offset and calibration."""

    def __init__(self, members: Sequence, offset: OffsetCorrector | None = None,
                 calibration: dict | None = None, training: dict | None = None,
                 gnss_error_state: str = "off"):
        if not members:
            raise ValueError("an ensemble needs at least one member")
        if offset is not None and offset.quantity != BASE_QUANTITY.get(gnss_error_state):
            raise ValueError(f"offset of quantity {offset.quantity!r} on the "
                             f"filter.gnss_error_state {gnss_error_state!r} base")
        # The filter base it was trained on (filter.gnss_error_state): "off" = 15 states.
        self.gnss_error_state = gnss_error_state
        # InferenceModels; a trained BlendsModel (torch) contributes a copy of its weights.
        self.members: list[InferenceModel] = [m.inference() for m in members]
        self.offset = offset
        self.calibration = dict(calibration or {})
        self.training = dict(training or {})

    @property
    def config(self) -> BlendsConfig:
        return self.members[0].config

    @property
    def feature_set(self) -> str:
        return self.members[0].feature_set

    def _correction(self, sample: BlendsSample):
        """(offset (3,), variance (3,)) of the sample's zone, None without a corrector."""
        if self.offset is None:
            return None
        return self.offset.correction(sample.zone)[:2]

    def check_base(self, sample: BlendsSample) -> None:
        """Refuse a sample of the other base (15 states vs the GNSS error states): the
        networks and the offset were learned on one."""
        got = "gauss_markov" if sample.n_error == NE_GNSS_ERROR else "off"
        if got != self.gnss_error_state:
            raise ValueError(base_mismatch_message(self.gnss_error_state, got))

    def member_outputs(self, sample: BlendsSample
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple, tuple | None]:
        """(dx (M, K, 15) of every member, the members' mean P (K, 15, 15), normalized
        features (K, F), the TFS (dx, P), tfs+offset (dx, P) or None); TFS and tfs+offset
        come from the same information matrices. The members share the features and the
        time encoding (:func:`blends.learning.inference.raw_outputs`)."""
        self.check_base(sample)
        feats = compute_features(sample, self.config)
        corr = self._correction(sample)
        model = self.members[0]
        prep = model.prepare(sample, feats, corr if self.config.offset_base else None)
        heads = [m.heads(raw) for m, raw in
                 zip(self.members, raw_outputs(self.members, [prep]), strict=True)]
        dxs, P_mean = model.fuse_members([prep], *(np.stack(h) for h in zip(*heads, strict=True)))
        # The offset is the same for every member: added once, to the mean.
        dxs, P_mean = model.add_offset([prep], dxs, P_mean)
        tfs = model.base([dataclasses.replace(prep, **offset_terms(sample, None))])
        with_offset = (None if corr is None else
                       [dataclasses.replace(prep, **offset_terms(sample, corr))])
        if with_offset is None:
            offset = None
        elif sample.n_error == NE_GNSS_ERROR:  # the offset is b's prior in the fusion
            offset = model.base(with_offset)
        else:  # the TFS shifted: the same fusion, not a second inverse
            offset = model.add_offset(with_offset, *tfs)
        return dxs, P_mean, prep.u.astype(np.float64), tfs, offset

    def predict(self, sample: BlendsSample) -> EnsemblePrediction:
        dx_m, P_e, u, (dx_t, P_t), offset = self.member_outputs(sample)
        dx_e = dx_m.mean(0)
        dev = dx_m - dx_e
        n = dx_m.shape[0]
        if n > 1:
            P_e += np.einsum("mki,mkj->kij", dev, dev) / (n - 1)
        spread = np.sqrt(np.sum(np.var(dx_m[..., DP], axis=0, ddof=1 if n > 1 else 0), -1))
        score = feature_score(u)
        cal = self.calibration
        w_feat = _ramp(score, cal.get("feature_score_q", np.inf))
        w_off = _ramp(score, 2.0 * cal.get("feature_score_q", np.inf))
        w_spread = _ramp(spread, cal.get("spread_q_m", np.inf)) if n > 1 else np.ones_like(score)
        half = self.config.shrink_smoothing_s
        every = np.ones(len(sample), dtype=bool)
        w = window_mean(sample.t, (w_feat * w_spread)[:, None], every, half)[:, 0]
        w_off = window_mean(sample.t, w_off[:, None], every, half)[:, 0]
        if offset is not None:
            base = _mixture(*offset, dx_t, P_t, w_off)
        else:
            base = (dx_t, P_t)
            w_off = np.zeros_like(w_off)
        if not cal:  # a bare checkpoint: no calibration, the network as trained
            w = np.ones_like(w)
        dx, P = _mixture(dx_e, P_e, *base, w)
        P_sym = P + np.swapaxes(P, 1, 2)
        P_sym *= 0.5
        return EnsemblePrediction((dx, P_sym), offset, w, w_off,
                                  spread, score)

    # ------------------------------------------------------------------ persistence

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        names, digests = [], []
        member_training = list(self.training.get("members", []))
        for i, m in enumerate(self.members):
            sub = f"member_{i}"
            extra = {"training": member_training[i]} if i < len(member_training) else {}
            save_checkpoint(m, directory / sub, extra=extra)
            names.append(sub)
            digests.append(read_metadata(directory / sub)["metadata_sha256"])
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "members": names,
               "member_metadata_sha256": digests,
               "offset": None if self.offset is None else self.offset.to_dict(),
               "calibration": self.calibration, "training": self.training,
               "gnss_error_state": self.gnss_error_state}
        # NaN (the criterion of a run without validation flights) is stored as null.
        doc = _jsonable(json.loads(json.dumps(doc, default=float)))
        doc["metadata_sha256"] = metadata_digest(doc)
        path = directory / ENSEMBLE_FILE
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, directory: str | Path) -> BlendsEnsemble:
        directory = Path(directory)
        path = directory / ENSEMBLE_FILE
        if not path.is_file():
            if (directory / META_FILE).is_file():
                return cls([load_checkpoint(directory)])
            raise CheckpointError(f"{directory}: neither {ENSEMBLE_FILE} nor {META_FILE} found")
        doc = read_description(path, FORMAT, FORMAT_VERSION)
        members = []
        for sub, digest in zip(doc["members"], doc["member_metadata_sha256"], strict=True):
            if read_metadata(directory / sub)["metadata_sha256"] != digest:
                raise CheckpointError(f"{directory / sub}: member does not belong to {path}")
            members.append(load_checkpoint(directory / sub))
        first = dataclasses.asdict(members[0].config)
        for m in members[1:]:
            if dataclasses.asdict(m.config) != first or m.feature_names != members[0].feature_names:
                raise CheckpointError(f"{directory}: members differ in configuration")
            if not (np.array_equal(m.normalizer.mean, members[0].normalizer.mean)
                    and np.array_equal(m.normalizer.std, members[0].normalizer.std)):
                raise CheckpointError(f"{directory}: members differ in normalization")
        try:
            offset = None if doc.get("offset") is None else OffsetCorrector.from_dict(doc["offset"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: bad offset corrector: {exc}") from exc
        # Models without the key predate BLENDS on the GNSS error states: 15-state base.
        base = doc.get("gnss_error_state", "off")
        if base not in BASE_QUANTITY:
            raise CheckpointError(f"{path}: gnss_error_state {base!r}, expected one of "
                                  f"{sorted(BASE_QUANTITY)}")
        try:
            return cls(members, offset, doc.get("calibration") or {}, doc.get("training") or {},
                       base)
        except ValueError as exc:
            raise CheckpointError(f"{path}: {exc}") from exc


# ---------------------------------------------------------------------- training


@dataclasses.dataclass
class EnsembleResult:
    ensemble: BlendsEnsemble
    members: list[dict]  # per-member training summary (history, best epoch, stopped early)
    train_seconds: float


def fit_offset(samples_by_flight: dict[str, tuple[int | None, list[BlendsSample]]]
               ) -> OffsetCorrector:
    """The tfs+offset corrector from labelled samples grouped by flight (the quantity its
    offsets are, from the samples' base: :func:`residual_quantity`)."""
    from blends.learning.training import tfs_fusion

    quantities = {residual_quantity(s) for _, samples in samples_by_flight.values()
                  for s in samples}
    if len(quantities) != 1:
        raise ValueError("offset: samples with and without the GNSS error states")
    return OffsetCorrector.fit({
        name: (zone, flight_residuals(samples, [tfs_fusion(s)[0] for s in samples]))
        for name, (zone, samples) in samples_by_flight.items()}, quantities.pop())


def train_ensemble(train_samples: Sequence[BlendsSample], val_samples: Sequence[BlendsSample],
                   config: BlendsConfig | Config, offset: OffsetCorrector | None = None,
                   out_dir: str | Path | None = None,
                   progress: Callable[[int, int, float, float], None] | None = None,
                   members: int | None = None) -> EnsembleResult:
    """Train ``members`` (default config) networks with seeds seed, seed+1, ...; calibrate
    the shrinkage; save to ``out_dir``. ``progress(member, epoch, train, val)``."""
    from blends.learning.training import (
        _blends_config,
        history_summary,
        prepare_training,
        train_member,
    )

    cfg = _blends_config(config)
    n = cfg.ensemble_members if members is None else int(members)
    data = prepare_training(train_samples, val_samples, cfg,
                            offset if cfg.offset_base else None)
    models, summaries, seconds = [], [], 0.0
    for i in range(n):
        seed = cfg.seed + i
        cb = None if progress is None else (lambda e, a, b, i=i: progress(i, e, a, b))
        model, history, best_epoch, best_val, steps, t_train, stopped = train_member(
            data, cfg, seed, cb)
        models.append(model)
        seconds += t_train
        summaries.append({"member": i, "seed": seed, "best_epoch": best_epoch,
                          "best_val_criterion": best_val, "epochs_run": len(history) - 1,
                          "stopped_early": stopped, "steps": steps, "train_seconds": t_train,
                          "history": history_summary(history)})
    bases = {"gauss_markov" if s.n_error == NE_GNSS_ERROR else "off"
             for s in list(train_samples) + list(val_samples)}
    if len(bases) != 1:
        raise ValueError("train: samples with and without the GNSS error states")
    ens = BlendsEnsemble(models, offset, gnss_error_state=bases.pop())
    # Calibration: feature score over training epochs, members' spread on validation.
    train_scores = np.concatenate([feature_score(p.u.astype(np.float64))
                                   for p in data.train_prep])
    spreads = [ens.predict(s).spread_m for s in (val_samples or train_samples)]
    ens.calibration = {
        "feature_score_q": float(np.quantile(train_scores, cfg.shrink_feature_quantile)),
        # Floored: members that all kept the start (identical) must not make noise decisive.
        "spread_q_m": max(float(np.quantile(np.concatenate(spreads),
                                            cfg.shrink_spread_quantile)), SPREAD_FLOOR_M)
        if n > 1 else None,
    }
    if ens.calibration["spread_q_m"] is None:
        del ens.calibration["spread_q_m"]
    ens.training = {"members": summaries, "loss_scales": data.scales.to_dict(),
                    "n_train_samples": len(data.train_prep), "n_val_samples": len(data.val_prep),
                    "train_epochs_total": data.n_train_epochs, "train_seconds": seconds}
    if out_dir is not None:
        ens.save(out_dir)
    return EnsembleResult(ens, summaries, seconds)


__all__ = ["BlendsEnsemble", "EnsemblePrediction", "EnsembleResult", "fit_offset",
           "train_ensemble"]
