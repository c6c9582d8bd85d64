"""BLENDS inference in numpy, without torch: the network forward, its windows and the fusion.

Smoothing a flight with a model imports no torch (importing it costs seconds of a
command's start-up). :class:`InferenceModel` is the trained artefact as prediction uses it
(configuration, feature normalization, the network's weights as float32 arrays under the
names of :class:`blends.learning.network.BlendsNet`'s state dict) and what checkpoints
load into; training's :class:`blends.learning.network.BlendsModel` (torch) gives one with
``inference()``.

:class:`NetForward` is ``BlendsNet.forward`` in eval mode (no dropout), in float32 as torch
runs it, the time encoding in float64 as there:

    h = embed(u) + [sin(t_rel w), cos(t_rel w)]
    per layer (pre-norm): h += SelfAttention(LN1(h))
                          h += W2 relu(W1 LN2(h) + b1) + b2
    h = LN(h);  raw = [head_sf(h), head_sb(h), head_c(h)]   (B, T, 45)

The pure numpy pieces both implementations use live here too: the window plan and blend
weights (:func:`window_plan`, :func:`window_weights`), the time
encoding's frequencies, the prepared sample (:class:`Prepared`) and the tfs+offset terms.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from blends.config import BlendsConfig
from blends.learning.dataset import BlendsSample
from blends.learning.features import FeatureNormalizer, compute_features
from blends.learning.fusion import ensemble_fusion, information_from_covariance
from blends.learning.offset import gnss_error_terms
from blends.navigation.state import NE, NE_GNSS_ERROR

# One window per forward: its attention scores (heads x T^2) stay in cache (measured 0.8 s
# per hour of flight and member, against 1.4 s with 16 windows at a time), and no padding.
# Queries per softmax block: its scores (heads x T x block) stay in the core's cache.
QUERY_BLOCK = 64
# Largest row shift (log2 units) of the bounded softmax (NetForward.attention): the row's
# largest term 2^(z - c) >= 2^-2c stays a normal float32 (>= 2^-126) with room to spare.
SHIFT_MAX_LOG2 = 60.0
LAYER_NORM_EPS = 1e-5  # torch's default, in nn.TransformerEncoderLayer and nn.LayerNorm
HEADS = ("head_sf", "head_sb", "head_c")


def time_frequencies(d_model: int, min_period_s: float, max_period_s: float) -> np.ndarray:
    """Angular frequencies (rad/s, float64) of the sinusoidal time encoding: d_model / 2
    geometric periods in [min, max]."""
    n = d_model // 2
    periods = min_period_s * (max_period_s / min_period_s) ** (np.arange(n) / max(n - 1, 1))
    return 2.0 * math.pi / periods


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
    """One sample with everything that does not depend on the weights (numpy)."""

    name: str
    u: np.ndarray  # (K, F) float32, normalized features
    t: np.ndarray  # (K,) float64
    dx_f: np.ndarray  # (K, 15) float64 (18 with the GNSS error states)
    dx_b: np.ndarray
    I_f: np.ndarray  # (K, 15, 15) float64
    I_b: np.ndarray
    d_label: np.ndarray | None
    windows: list[tuple[int, int]]
    weights: list[np.ndarray]
    zone: int | None = None
    # tfs+offset base: added to dx_s (15,) and to the diagonal of P_s (15,); None = TFS base
    offset_dx: np.ndarray | None = None
    offset_var: np.ndarray | None = None
    # With the GNSS error states: diagonal information (18,) and information vector
    # (K, 18) the fusion adds (the shared prior of b once, or the learned offset in its
    # place: blends.learning.offset.gnss_error_terms); None on the 15-state base.
    base_info: np.ndarray | None = None
    base_vec: np.ndarray | None = None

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
        out.update(base_info=info, base_vec=vec)
    elif correction is not None:
        dx, var = np.zeros(NE), np.zeros(NE)
        dx[:3], var[:3] = correction
        out.update(offset_dx=dx, offset_var=var)
    return out


def prepare_sample(sample: BlendsSample, config: BlendsConfig, normalizer: FeatureNormalizer,
                   features: np.ndarray | None = None,
                   offset: tuple[np.ndarray, np.ndarray] | None = None) -> Prepared:
    """Features, normalization, information matrices and windows of a sample.

    ``offset`` (offset (3,), variance (3,)): the ``tfs+offset`` correction the network
    works on top of (see :func:`offset_terms`)."""
    if features is None:
        features = compute_features(sample, config)
    windows = window_plan(len(sample), config.window_len, config.window_overlap)
    return Prepared(
        name=sample.name,
        u=normalizer.apply(features).astype(np.float32),
        t=np.asarray(sample.t, dtype=np.float64),
        dx_f=np.asarray(sample.dx_f, dtype=np.float64),
        dx_b=np.asarray(sample.dx_b, dtype=np.float64),
        I_f=information_from_covariance(sample.P_f),
        I_b=information_from_covariance(sample.P_b),
        d_label=None if sample.d_label is None else np.asarray(sample.d_label, dtype=np.float64),
        windows=windows,
        weights=window_weights(windows, len(sample), config.window_overlap),
        zone=sample.zone,
        **offset_terms(sample, offset),
    )


# ------------------------------------------------------------------------ the network


def tensor_shapes(n_features: int, config: BlendsConfig) -> dict[str, tuple[int, ...]]:
    """Names and shapes of :class:`blends.learning.network.BlendsNet`'s state dict."""
    d, ff = config.d_model, config.dim_feedforward
    shapes = {"embed.weight": (d, n_features), "embed.bias": (d,)}
    for i in range(config.num_layers):
        p = f"encoder.layers.{i}."
        shapes.update({
            p + "self_attn.in_proj_weight": (3 * d, d), p + "self_attn.in_proj_bias": (3 * d,),
            p + "self_attn.out_proj.weight": (d, d), p + "self_attn.out_proj.bias": (d,),
            p + "linear1.weight": (ff, d), p + "linear1.bias": (ff,),
            p + "linear2.weight": (d, ff), p + "linear2.bias": (d,),
            p + "norm1.weight": (d,), p + "norm1.bias": (d,),
            p + "norm2.weight": (d,), p + "norm2.bias": (d,),
        })
    shapes.update({"encoder.norm.weight": (d,), "encoder.norm.bias": (d,)})
    for head in HEADS:
        shapes.update({f"{head}.weight": (NE, d), f"{head}.bias": (NE,)})
    return shapes


def tensor_mismatch(expected: dict[str, tuple], found: dict[str, tuple]) -> str | None:
    """Why tensors of shapes ``found`` do not fit a network expecting ``expected``."""
    if expected == found:
        return None
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
    return (f"tensors do not fit the configured network (missing {missing[:3]}, "
            f"unexpected {unexpected[:3]}, wrong shape {wrong[:3]})")


def _linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """x (..., in) @ weight.T (out, in) + bias, as one 2-D product (a BLAS call)."""
    y = x.reshape(-1, x.shape[-1]) @ weight.T
    y += bias
    return y.reshape(x.shape[:-1] + (weight.shape[0],))


def _standardize(x: np.ndarray) -> np.ndarray:
    """Layer norm without its affine part (folded into the next linear, see NetForward):
    (x - mean) / sqrt(var + eps) over the last axis, the means as products with a vector
    of 1/d (one BLAS call each, not numpy's reductions)."""
    mean_weights = np.full(x.shape[-1], 1.0 / x.shape[-1], dtype=np.float32)
    xc = x - (x @ mean_weights)[..., None]
    var = np.square(xc) @ mean_weights
    var += np.float32(LAYER_NORM_EPS)
    xc *= (1.0 / np.sqrt(var))[..., None]
    return xc


def _fold_norm(norm_weight, norm_bias, weight, bias) -> tuple[np.ndarray, np.ndarray]:
    """W (g * x + b_n) + b as W' x + b': W' = W diag(g), b' = W b_n + b (float64, then
    float32 as the weights)."""
    w = np.asarray(weight, dtype=np.float64)
    return ((w * np.asarray(norm_weight, dtype=np.float64)).astype(np.float32),
            (w @ np.asarray(norm_bias, dtype=np.float64) + bias).astype(np.float32))


class NetForward:
    """``BlendsNet.forward`` in eval mode without padding, numpy: u (B, T, F) float32,
    t_rel (B, T) [s] float64 -> (B, T, 45) float32.

    Each layer norm's affine part is folded into the linear after it (the attention's input
    projection, the first feed-forward layer, the heads): the same function, two passes
    over the activations fewer."""

    def __init__(self, weights: dict[str, np.ndarray], config: BlendsConfig):
        self.w = dict(weights)
        self.num_layers = config.num_layers
        self.num_heads = config.num_heads
        self.omega = time_frequencies(config.d_model, config.pe_min_period_s,
                                      config.pe_max_period_s)
        for i in range(self.num_layers):
            p = f"encoder.layers.{i}."
            for norm, linear in (("norm1", "self_attn.in_proj_"), ("norm2", "linear1.")):
                self.w[p + linear + "weight"], self.w[p + linear + "bias"] = _fold_norm(
                    weights[p + norm + ".weight"], weights[p + norm + ".bias"],
                    weights[p + linear + "weight"], weights[p + linear + "bias"])
        # q, k, v projections apart, q's scaled by log2 e / sqrt(head dim) (see attention).
        q_scale = math.log2(math.e) / math.sqrt(config.d_model // config.num_heads)
        self.attention_weights = {}
        d = config.d_model
        for i in range(self.num_layers):
            p = f"encoder.layers.{i}.self_attn."
            w, bias = self.w[p + "in_proj_weight"], self.w[p + "in_proj_bias"]
            self.attention_weights[p] = (
                w[:d] * np.float32(q_scale), bias[:d] * np.float32(q_scale),
                np.ascontiguousarray(w[d:2 * d]), bias[d:2 * d],
                np.ascontiguousarray(w[2 * d:]), bias[2 * d:])
        # The three heads as one product: each output is the same dot product.
        self.head_weight, self.head_bias = _fold_norm(
            weights["encoder.norm.weight"], weights["encoder.norm.bias"],
            np.concatenate([weights[f"{h}.weight"] for h in HEADS]),
            np.concatenate([weights[f"{h}.bias"] for h in HEADS]))

    def time_encoding(self, t_rel: np.ndarray) -> np.ndarray:
        # float64: t * omega reaches 1e4 rad on long flights.
        ang = np.asarray(t_rel, dtype=np.float64)[..., None] * self.omega
        return np.concatenate([np.sin(ang), np.cos(ang)], axis=-1).astype(np.float32)

    def attention(self, x: np.ndarray, prefix: str) -> np.ndarray:
        """Multi-head self-attention of x (B, T, d), keys along rows: the scores of a block
        of queries are k (T, hd + 1) @ q^T (hd + 1, block), weighted as v^T @ scores. In
        this layout q^T and v^T per head come straight out of their projections, and the
        weighting has a wide output (a product of 17 columns took twice as long)."""
        b, t, d = x.shape
        heads = self.num_heads
        hd = d // heads
        wq, bq, wk, bk, wv, bv = self.attention_weights[prefix]
        x_t = np.swapaxes(x, -1, -2)  # (B, d, T)
        # softmax(z) with exp(z) = 2^(z log2 e): numpy's exp2 is twice as fast as its exp,
        # and log2 e is in q's weights. Any shift c_i of query i gives the same weights;
        # c_i = |q_i| max_j |k_j| bounds its scores (Cauchy-Schwarz), so 2^(z - c) never
        # overflows, and as q's last row against a column of ones in k it costs no pass
        # over the scores (the maxima torch subtracts cost two). A bound above
        # SHIFT_MAX_LOG2 could underflow all of a query's weights: then the maxima, as torch.
        q_t = np.empty((b, heads, hd + 1, t), dtype=np.float32)  # (B, H, hd + 1, T)
        q_t[:, :, :hd] = (wq @ x_t + bq[:, None]).reshape(b, heads, hd, t)
        k = np.ones((b, heads, t, hd + 1), dtype=np.float32)  # (B, H, T, hd + 1)
        k[..., :hd] = (x @ wk.T + bk).reshape(b, t, heads, hd).transpose(0, 2, 1, 3)
        k_norm_max = np.sqrt(np.max(np.einsum("bhtd,bhtd->bht", k[..., :hd], k[..., :hd]),
                                    axis=-1))
        shift = np.sqrt(np.einsum("bhdt,bhdt->bht", q_t[:, :, :hd], q_t[:, :, :hd]))
        shift *= k_norm_max[..., None]
        bounded = bool(shift.max() <= SHIFT_MAX_LOG2)
        q_t[:, :, hd] = -shift if bounded else 0.0
        # v^T with a row of ones: the product with the weights also gives their sums.
        v_t = np.ones((b, heads, hd + 1, t), dtype=np.float32)
        v_t[:, :, :hd] = (wv @ x_t + bv[:, None]).reshape(b, heads, hd, t)
        weighted = np.empty((b, heads, hd + 1, t), dtype=np.float32)
        for i in range(0, t, QUERY_BLOCK):
            scores = k @ q_t[..., i:i + QUERY_BLOCK]  # (B, H, T, block), in cache
            if not bounded:
                np.subtract(scores, scores.max(axis=-2, keepdims=True), out=scores)
            np.exp2(scores, out=scores)
            np.matmul(v_t, scores, out=weighted[..., i:i + QUERY_BLOCK])
        out = weighted[:, :, :hd] / weighted[:, :, hd:]  # (B, H, hd, T)
        out = np.swapaxes(out.reshape(b, d, t), -1, -2)  # (B, T, d), a view
        y = out @ self.w[prefix + "out_proj.weight"].T
        y += self.w[prefix + "out_proj.bias"]
        return y

    def __call__(self, u: np.ndarray, t_rel: np.ndarray) -> np.ndarray:
        return self.forward(u, self.time_encoding(t_rel))

    def forward(self, u: np.ndarray, time_code: np.ndarray) -> np.ndarray:
        """The network on u (B, T, F) with the time encoding ``time_code`` (B, T, d_model)
        float32 (:meth:`time_encoding`), which members of an ensemble share."""
        w = self.w
        h = _linear(np.asarray(u, dtype=np.float32), w["embed.weight"], w["embed.bias"])
        h += time_code
        for i in range(self.num_layers):
            p = f"encoder.layers.{i}."
            h += self.attention(_standardize(h), p + "self_attn.")
            x = _linear(_standardize(h), w[p + "linear1.weight"], w[p + "linear1.bias"])
            np.maximum(x, 0.0, out=x)  # ReLU, nn.TransformerEncoderLayer's activation
            h += _linear(x, w[p + "linear2.weight"], w[p + "linear2.bias"])
        return _linear(_standardize(h), self.head_weight, self.head_bias)


def raw_outputs(models: Sequence[InferenceModel], batch: list[Prepared]) -> list[np.ndarray]:
    """Every model's blended raw head outputs (sum K, 45) float64 for samples concatenated
    in order (see :meth:`InferenceModel.raw_outputs`); models of the same time encoding
    (an ensemble's members) share its sines, computed once per window."""
    offsets = np.cumsum([0] + [p.k for p in batch])
    acc = [np.zeros((int(offsets[-1]), 3 * NE)) for _ in models]
    wsum = np.zeros(int(offsets[-1]))
    # BLAS threads as torch's (blends.num_threads): two threads on a busy 2-core
    # machine made the attention products several times slower.
    threads = max(1, min(2, max(m.config.num_threads for m in models)))
    with threadpool_limits(threads, user_api="blas"):
        for p, off in zip(batch, offsets[:-1], strict=True):
            for (s, e), w in zip(p.windows, p.weights, strict=True):
                t_rel = (p.t[s:e] - p.t[s])[None]
                codes = {}
                for m, a in zip(models, acc, strict=True):
                    key = m.net.omega.tobytes()
                    if key not in codes:
                        codes[key] = m.net.time_encoding(t_rel)
                    out = m.net.forward(p.u[None, s:e], codes[key])[0]
                    a[off + s:off + e] += out * w[:, None]
                wsum[off + s:off + e] += w
    for a in acc:
        a /= wsum[:, None]
    return acc


def _cat(arrays: list[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


class InferenceModel:
    """The trained artefact as prediction uses it: configuration, feature normalization and
    the network's weights (float32 arrays named as BlendsNet's state dict)."""

    def __init__(self, config: BlendsConfig, feature_names: list[str],
                 normalizer: FeatureNormalizer, weights: dict[str, np.ndarray]):
        if normalizer.size != len(feature_names):
            raise ValueError("normalizer size does not match the feature names")
        problem = tensor_mismatch(tensor_shapes(len(feature_names), config),
                                  {k: tuple(np.shape(v)) for k, v in weights.items()})
        if problem is not None:
            raise ValueError(problem)
        self.config = config
        self.feature_names = list(feature_names)
        self.normalizer = normalizer
        # float32 as the torch parameters a state dict is loaded into.
        self.weights = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in weights.items()}
        self.net = NetForward(self.weights, config)
        self.correction_scale = np.asarray(config.correction_scale_si, dtype=np.float64)

    @property
    def feature_set(self) -> str:
        return self.config.feature_set

    def inference(self) -> InferenceModel:
        return self

    def prepare(self, sample: BlendsSample, features: np.ndarray | None = None,
                offset: tuple[np.ndarray, np.ndarray] | None = None) -> Prepared:
        return prepare_sample(sample, self.config, self.normalizer, features, offset)

    def raw_outputs(self, batch: list[Prepared]) -> np.ndarray:
        """Blended raw head outputs (sum K, 45) float64 for samples concatenated in order."""
        return raw_outputs([self], batch)[0]

    def heads(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s_f, s_b, c) in float64 from the raw outputs (..., 45)."""
        m = self.config.log_scale_max
        s_f = m * np.tanh(raw[..., :NE] / m)
        s_b = m * np.tanh(raw[..., NE:2 * NE] / m)
        c = raw[..., 2 * NE:] * self.correction_scale
        return s_f, s_b, c

    def fuse(self, batch: list[Prepared]) -> tuple[np.ndarray, np.ndarray]:
        """BLENDS (dx_s, P~_s) on the 15 navigation states for the concatenated epochs of
        the batch.

        Samples prepared with an offset get it added: dx_s + offset, P~_s + diag(variance)
        (the network then learns the residual of ``tfs+offset``, and starts equal to it);
        with the GNSS error states the offset is inside the fusion (:func:`offset_terms`).
        """
        return self.add_offset(batch, *self._fuse(batch, *self.heads(self.raw_outputs(batch))))

    def base(self, batch: list[Prepared]) -> tuple[np.ndarray, np.ndarray]:
        """The base the network starts from (TFS or tfs+offset, as prepared): :meth:`fuse`
        with s = 0 and c = 0, without running the network."""
        zeros = np.zeros((sum(p.k for p in batch), NE))
        return self.add_offset(batch, *self._fuse(batch, zeros, zeros, zeros))

    @staticmethod
    def add_offset(batch: list[Prepared], dx_s: np.ndarray, P_s: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """dx_s + offset, P_s + diag(variance) for samples prepared with a 15-state offset
        (:func:`offset_terms`); unchanged otherwise."""
        if all(p.offset_dx is None for p in batch):
            return dx_s, P_s
        zero = np.zeros(NE)
        add = _cat([np.broadcast_to(zero if p.offset_dx is None else p.offset_dx, (p.k, NE))
                    for p in batch])
        var = _cat([np.broadcast_to(zero if p.offset_var is None else p.offset_var, (p.k, NE))
                    for p in batch])
        P = P_s.copy()
        diag = np.arange(NE)
        P[:, diag, diag] += var
        return dx_s + add, P

    @staticmethod
    def _fuse(batch: list[Prepared], s_f, s_b, c) -> tuple[np.ndarray, np.ndarray]:
        dx_s, P_s = InferenceModel.fuse_members(batch, s_f[None], s_b[None], c[None])
        return dx_s[0], P_s

    @staticmethod
    def fuse_members(batch: list[Prepared], s_f, s_b, c) -> tuple[np.ndarray, np.ndarray]:
        """The fusion of M members' heads s_f, s_b, c (M, sum K, 15) on the batch's base,
        without the 15-state offset (:meth:`add_offset`): (dx_s (M, sum K, 15), the
        members' mean P~_s (sum K, 15, 15))."""
        sizes = {p.dx_f.shape[-1] for p in batch}
        if len(sizes) != 1:
            raise ValueError("a batch mixes samples with and without the GNSS error states")
        extra = {}
        if sizes == {NE_GNSS_ERROR}:
            extra = dict(info_add=_cat([np.broadcast_to(p.base_info, (p.k, NE_GNSS_ERROR))
                                        for p in batch]),
                         vec_add=_cat([p.base_vec for p in batch]))
        dx_s, P_s = ensemble_fusion(
            _cat([p.dx_f for p in batch]), _cat([p.I_f for p in batch]),
            _cat([p.dx_b for p in batch]), _cat([p.I_b for p in batch]),
            s_f, s_b, c, **extra)
        # The learned quantities and the labels are navigation states: b is marginalized.
        return dx_s[..., :NE], P_s[..., :NE, :NE]
