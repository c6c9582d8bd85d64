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

This module is the training implementation (torch, differentiable). Prediction runs the
same network in numpy (:mod:`blends.learning.inference`, tested equal), without torch.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from blends.config import BlendsConfig
from blends.learning.dataset import BlendsSample
from blends.learning.features import FeatureNormalizer
from blends.learning.fusion_torch import blends_fusion
from blends.learning.inference import InferenceModel, Prepared, prepare_sample, time_frequencies
from blends.navigation.state import NE, NE_GNSS_ERROR

INFERENCE_WINDOWS_PER_BATCH = 16


class TimeEncoding(nn.Module):
    """Sinusoidal encoding of epoch times (s), geometric periods in [min, max]."""

    def __init__(self, d_model: int, min_period_s: float, max_period_s: float):
        super().__init__()
        omega = time_frequencies(d_model, min_period_s, max_period_s)
        # Kept as a float64 buffer: t * omega reaches 1e4 rad on long flights.
        self.register_buffer("omega", torch.as_tensor(omega), persistent=False)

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


class BlendsModel:
    """The trainable model: configuration, feature normalization and network (torch).

    Its :meth:`fuse` is differentiable, for the loss; prediction runs its numpy twin,
    :meth:`inference` (:class:`blends.learning.inference.InferenceModel`)."""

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

    def inference(self) -> InferenceModel:
        """The numpy model with a copy of the current weights."""
        weights = {k: v.detach().cpu().numpy().copy() for k, v in self.net.state_dict().items()}
        return InferenceModel(self.config, self.feature_names, self.normalizer, weights)

    def prepare(self, sample: BlendsSample, features: np.ndarray | None = None,
                offset: tuple[np.ndarray, np.ndarray] | None = None) -> Prepared:
        """:func:`blends.learning.inference.prepare_sample` with this model's settings."""
        return prepare_sample(sample, self.config, self.normalizer, features, offset)

    def raw_outputs(self, batch: list[Prepared]) -> torch.Tensor:
        """Blended raw head outputs (sum K, 45) float64 for samples concatenated in order."""
        offsets = np.cumsum([0] + [p.k for p in batch])
        u_all = torch.cat([torch.as_tensor(p.u) for p in batch], dim=0)
        t_all = torch.cat([torch.as_tensor(p.t) for p in batch], dim=0)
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
        """:meth:`InferenceModel.fuse`, differentiable: BLENDS (dx_s, P~_s) on the 15
        navigation states for the concatenated epochs of the batch, the offset added."""
        dx_s, P_s = self._fuse(batch, *self.heads(self.raw_outputs(batch)))
        return self.add_offset(batch, dx_s, P_s)

    @staticmethod
    def add_offset(batch, dx_s, P_s):
        """dx_s + offset, P_s + diag(variance) for samples prepared with a 15-state offset
        (:func:`blends.learning.inference.offset_terms`); unchanged otherwise."""
        if all(p.offset_dx is None for p in batch):
            return dx_s, P_s
        zero = np.zeros(NE)
        add = torch.cat([torch.as_tensor(zero if p.offset_dx is None else p.offset_dx
                                         ).expand(p.k, NE) for p in batch])
        var = torch.cat([torch.as_tensor(zero if p.offset_var is None else p.offset_var
                                         ).expand(p.k, NE) for p in batch])
        return dx_s + add, P_s + torch.diag_embed(var)

    @staticmethod
    def _fuse(batch: list[Prepared], s_f, s_b, c) -> tuple[torch.Tensor, torch.Tensor]:
        sizes = {p.dx_f.shape[-1] for p in batch}
        if len(sizes) != 1:
            raise ValueError("a batch mixes samples with and without the GNSS error states")
        extra = {}
        if sizes == {NE_GNSS_ERROR}:
            extra = dict(
                info_add=torch.cat([torch.as_tensor(p.base_info).expand(p.k, -1)
                                    for p in batch]),
                vec_add=torch.cat([torch.as_tensor(p.base_vec) for p in batch]))

        def cat(field: str) -> torch.Tensor:
            return torch.cat([torch.as_tensor(getattr(p, field)) for p in batch])

        dx_s, P_s = blends_fusion(cat("dx_f"), cat("I_f"), cat("dx_b"), cat("I_b"),
                                  s_f, s_b, c, **extra)
        # The learned quantities and the labels are navigation states: b is marginalized.
        return dx_s[..., :NE], P_s[..., :NE, :NE]
