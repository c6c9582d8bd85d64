"""The BLENDS network: embedding, time encoding, bidirectional transformer, three heads.

Per epoch the network outputs s_f, s_b (D = diag(exp(s))) and c, each of 15 values:

    s = m * tanh(raw_s / m)           m = log_scale_max (D within [e^-m, e^m])
    c = raw_c * correction_scale_si   per block: m, m/s, rad, m/s^2, rad/s

The three heads start with zero weight and zero bias, so at initialization s = 0
(D = I) and c = 0 exactly, and BLENDS is the two-filter smoother.

Long flights are processed in overlapping windows of ``window_len`` epochs sharing
``window_overlap`` epochs with their neighbours. Each window sees times relative to its
first epoch (as a whole flight sees times relative to its start), and the raw head outputs
are blended with cosine (Hann) ramps over the overlaps, normalized to sum to one, so the
outputs are continuous across seams. A flight no longer than one window is one window.
Training uses the same windowing, so the network never sees longer contexts at test time
than it was trained on.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

from blends.config import BlendsConfig
from blends.learning.dataset import BlendsSample
from blends.learning.features import FeatureNormalizer, compute_features
from blends.learning.fusion import blends_fusion, information_from_covariance
from blends.learning.offset import gnss_error_terms
from blends.navigation.state import NE, NE_GNSS_ERROR

INFERENCE_WINDOWS_PER_BATCH = 16


class TimeEncoding(nn.Module):
    """Sinusoidal encoding of epoch times (s), geometric periods in [min, max]."""

    def __init__(self, d_model: int, min_period_s: float, max_period_s: float):
        super().__init__()
        n = d_model // 2
        periods = min_period_s * (max_period_s / min_period_s) ** (
            np.arange(n) / max(n - 1, 1)
        )
        # Kept as a float64 buffer: t * omega reaches 1e4 rad on long flights.
        self.register_buffer("omega", torch.as_tensor(2.0 * math.pi / periods), persistent=False)

    def forward(self, t_rel: torch.Tensor) -> torch.Tensor:
        ang = t_rel.to(torch.float64)[..., None] * self.omega
        return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1).to(torch.float32)


class BlendsNet(nn.Module):
    """u (B, T, F) float32, t_rel (B, T) [s], pad_mask (B, T) True at padding -> (B, T, 45)."""

    def __init__(self, n_features: int, config: BlendsConfig):
        super().__init__()
        d = config.d_model
        self.embed = nn.Linear(n_features, d)
        self.time = TimeEncoding(d, config.pe_min_period_s, config.pe_max_period_s)
        layer = nn.TransformerEncoderLayer(
            d_model=d,
            nhead=config.num_heads,
            dim_feedforward=config.dim_feedforward,
            dropout=config.dropout,
            batch_first=True,
            norm_first=True,
        )
        # Dropout on the residual and feed-forward paths only: dropping attention weights
        # (B x heads x T x T Bernoulli draws) cost a fifth of a training step.
        layer.self_attn.dropout = 0.0
        self.encoder = nn.TransformerEncoder(
            layer, num_layers=config.num_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False
        )
        self.head_sf = nn.Linear(d, NE)
        self.head_sb = nn.Linear(d, NE)
        self.head_c = nn.Linear(d, NE)
        for head in (self.head_sf, self.head_sb, self.head_c):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(
        self, u: torch.Tensor, t_rel: torch.Tensor, pad_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        h = self.embed(u) + self.time(t_rel)
        h = self.encoder(h, src_key_padding_mask=pad_mask)
        return torch.cat([self.head_sf(h), self.head_sb(h), self.head_c(h)], dim=-1)


def window_plan(k: int, window_len: int, overlap: int) -> list[tuple[int, int]]:
    """[(start, end)] windows covering 0..k-1; the last one is aligned to the end."""
    if k <= window_len:
        return [(0, k)]
    stride = window_len - overlap
    starts = list(range(0, k - window_len, stride)) + [k - window_len]
    return [(s, s + window_len) for s in starts]


def window_weights(windows: list[tuple[int, int]], k: int, overlap: int) -> list[np.ndarray]:
    """Blend weights per window: cosine ramps over the overlaps, 1 inside, never 0."""
    ramp = np.sin(0.5 * np.pi * (np.arange(overlap) + 0.5) / max(overlap, 1)) ** 2
    out = []
    for s, e in windows:
        w = np.ones(e - s)
        if overlap > 0 and s > 0:
            w[:overlap] = ramp
        if overlap > 0 and e < k:
            w[-overlap:] = np.minimum(w[-overlap:], ramp[::-1])
        out.append(w)
    return out


@dataclasses.dataclass
class Prepared:
    """One sample as tensors, with everything that does not depend on the weights."""

    name: str
    u: torch.Tensor  # (K, F) float32, normalized features
    t: torch.Tensor  # (K,) float64
    dx_f: torch.Tensor  # (K, 15) float64
    dx_b: torch.Tensor
    I_f: torch.Tensor  # (K, 15, 15) float64
    I_b: torch.Tensor
    d_label: torch.Tensor | None
    windows: list[tuple[int, int]]
    weights: list[np.ndarray]
    zone: int | None = None
    # tfs+offset base: added to dx_s (15,) and to the diagonal of P_s (15,); None = TFS base
    offset_dx: torch.Tensor | None = None
    offset_var: torch.Tensor | None = None
    # With the GNSS error states: diagonal information (18,) and information vector
    # (K, 18) the fusion adds (the shared prior of b once, or the learned offset in its
    # place: blends.learning.offset.gnss_error_terms); None on the 15-state base.
    base_info: torch.Tensor | None = None
    base_vec: torch.Tensor | None = None

    @property
    def k(self) -> int:
        return self.t.shape[0]


def offset_terms(sample: BlendsSample, correction: tuple[np.ndarray, np.ndarray] | None
                 ) -> dict:
    """The :class:`Prepared` fields of the base a sample's fusion works on: the TFS
    (``correction`` None) or tfs+offset with ``correction = (offset (3,), variance (3,))``
    (:meth:`OffsetCorrector.correction`): added to the position on the 15-state base, fused
    as the learned prior of the GNSS error b with the GNSS error states."""
    out = dict(offset_dx=None, offset_var=None, base_info=None, base_vec=None)
    if sample.n_error == NE_GNSS_ERROR:
        info, vec = gnss_error_terms(sample, correction)
        out.update(base_info=torch.as_tensor(info), base_vec=torch.as_tensor(vec))
    elif correction is not None:
        dx, var = np.zeros(NE), np.zeros(NE)
        dx[:3], var[:3] = correction
        out.update(offset_dx=torch.as_tensor(dx), offset_var=torch.as_tensor(var))
    return out


class BlendsModel:
    """The trained artefact: configuration, feature normalization and network."""

    def __init__(
        self,
        config: BlendsConfig,
        feature_names: list[str],
        normalizer: FeatureNormalizer,
        net: BlendsNet | None = None,
    ):
        if normalizer.size != len(feature_names):
            raise ValueError("normalizer size does not match the feature names")
        self.config = config
        self.feature_names = list(feature_names)
        self.normalizer = normalizer
        self.net = net if net is not None else BlendsNet(len(feature_names), config)
        self.correction_scale = torch.as_tensor(config.correction_scale_si, dtype=torch.float64)

    @property
    def feature_set(self) -> str:
        return self.config.feature_set

    def prepare(self, sample: BlendsSample, features: np.ndarray | None = None,
                offset: tuple[np.ndarray, np.ndarray] | None = None) -> Prepared:
        """Features, normalization and information matrices of a sample (no weights).

        ``offset`` (offset (3,), variance (3,)): the ``tfs+offset`` correction the network
        works on top of (see :func:`offset_terms` and :meth:`fuse`)."""
        if features is None:
            features = compute_features(sample, self.config)
        u = self.normalizer.apply(features)
        windows = window_plan(len(sample), self.config.window_len, self.config.window_overlap)
        return Prepared(
            name=sample.name,
            u=torch.as_tensor(u, dtype=torch.float32),
            t=torch.as_tensor(sample.t),
            dx_f=torch.as_tensor(sample.dx_f),
            dx_b=torch.as_tensor(sample.dx_b),
            I_f=information_from_covariance(sample.P_f),
            I_b=information_from_covariance(sample.P_b),
            d_label=None if sample.d_label is None else torch.as_tensor(sample.d_label),
            windows=windows,
            weights=window_weights(windows, len(sample), self.config.window_overlap),
            zone=sample.zone,
            **offset_terms(sample, offset),
        )

    def raw_outputs(self, batch: list[Prepared]) -> torch.Tensor:
        """Blended raw head outputs (sum K, 45) float64 for samples concatenated in order."""
        offsets = np.cumsum([0] + [p.k for p in batch])
        u_all = torch.cat([p.u for p in batch], dim=0)
        t_all = torch.cat([p.t for p in batch], dim=0)
        wins = [
            (off + s, e - s, w)
            for p, off in zip(batch, offsets[:-1], strict=True)
            for (s, e), w in zip(p.windows, p.weights, strict=True)
        ]
        n_win, t_max = len(wins), max(length for _, length, _ in wins)
        idx = np.zeros((n_win, t_max), dtype=np.int64)
        valid = np.zeros((n_win, t_max), dtype=bool)
        weight = np.zeros((n_win, t_max))
        for i, (start, length, w) in enumerate(wins):
            idx[i, :length] = np.arange(start, start + length)
            idx[i, length:] = start  # any valid row; masked out below
            valid[i, :length] = True
            weight[i, :length] = w
        idx_t = torch.as_tensor(idx)
        valid_t = torch.as_tensor(valid)
        t_rel = t_all[idx_t] - t_all[idx_t[:, :1]]
        pad_mask = None if valid.all() else ~valid_t
        # Without gradients, windows go through in chunks: attention memory stays bounded
        # (windows x heads x T^2) however long the flight.
        chunk = n_win if torch.is_grad_enabled() else INFERENCE_WINDOWS_PER_BATCH
        out = torch.cat([
            self.net(u_all[idx_t[i:i + chunk]], t_rel[i:i + chunk],
                     pad_mask=None if pad_mask is None else pad_mask[i:i + chunk])
            for i in range(0, n_win, chunk)
        ])
        flat_idx = idx_t[valid_t]
        w_flat = torch.as_tensor(weight[valid])
        acc = torch.zeros((int(offsets[-1]), out.shape[-1]), dtype=torch.float64)
        acc = acc.index_add(0, flat_idx, out[valid_t].to(torch.float64) * w_flat[:, None])
        wsum = torch.zeros(int(offsets[-1]), dtype=torch.float64).index_add(0, flat_idx, w_flat)
        return acc / wsum[:, None]

    def heads(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(s_f, s_b, c) in float64 from the raw outputs (..., 45)."""
        m = self.config.log_scale_max
        s_f = m * torch.tanh(raw[..., :NE] / m)
        s_b = m * torch.tanh(raw[..., NE:2 * NE] / m)
        c = raw[..., 2 * NE:] * self.correction_scale
        return s_f, s_b, c

    def fuse(self, batch: list[Prepared]) -> tuple[torch.Tensor, torch.Tensor]:
        """BLENDS (dx_s, P~_s) on the 15 navigation states for the concatenated epochs of
        the batch (differentiable).

        Samples prepared with an offset get it added: dx_s + offset, P~_s + diag(variance)
        (the network then learns the residual of ``tfs+offset``, and starts equal to it);
        with the GNSS error states the offset is inside the fusion (:func:`offset_terms`).
        """
        dx_s, P_s = self._fuse(batch, *self.heads(self.raw_outputs(batch)))
        return self.add_offset(batch, dx_s, P_s)

    def base(self, batch: list[Prepared]) -> tuple[torch.Tensor, torch.Tensor]:
        """The base the network starts from (TFS or tfs+offset, as prepared): :meth:`fuse`
        with s = 0 and c = 0, without running the network."""
        zeros = torch.zeros((sum(p.k for p in batch), NE), dtype=torch.float64)
        return self.add_offset(batch, *self._fuse(batch, zeros, zeros, zeros))

    def add_offset(self, batch, dx_s, P_s):
        """dx_s + offset, P_s + diag(variance) for samples prepared with a 15-state offset
        (:func:`offset_terms`); unchanged otherwise."""
        if all(p.offset_dx is None for p in batch):
            return dx_s, P_s
        zero = torch.zeros(NE, dtype=torch.float64)
        add = torch.cat([(zero if p.offset_dx is None else p.offset_dx).expand(p.k, NE)
                         for p in batch])
        var = torch.cat([(zero if p.offset_var is None else p.offset_var).expand(p.k, NE)
                         for p in batch])
        return dx_s + add, P_s + torch.diag_embed(var)

    def _fuse(self, batch: list[Prepared], s_f, s_b, c) -> tuple[torch.Tensor, torch.Tensor]:
        sizes = {p.dx_f.shape[-1] for p in batch}
        if len(sizes) != 1:
            raise ValueError("a batch mixes samples with and without the GNSS error states")
        extra = {}
        if sizes == {NE_GNSS_ERROR}:
            extra = dict(info_add=torch.cat([p.base_info.expand(p.k, -1) for p in batch]),
                         vec_add=torch.cat([p.base_vec for p in batch]))
        dx_s, P_s = blends_fusion(
            torch.cat([p.dx_f for p in batch]),
            torch.cat([p.I_f for p in batch]),
            torch.cat([p.dx_b for p in batch]),
            torch.cat([p.I_b for p in batch]),
            s_f,
            s_b,
            c,
            **extra,
        )
        # The learned quantities and the labels are navigation states: b is marginalized.
        return dx_s[..., :NE], P_s[..., :NE, :NE]
