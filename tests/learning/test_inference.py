"""The numpy inference path equals torch's (network forward, windows, fusion, a whole smooth)
and `blends smooth` with a model imports no torch.

Tolerances: the network runs in float32 in both; the same products summed in another order
(OpenBLAS against torch's kernels, a fused attention against a plain softmax) differ by a
few float32 ulps per operation, about 1e-6 relative after two layers of 64-wide sums.
Outputs are scaled to order 1 here, so 1e-5 absolute is ~10x above that noise and ~1e5x
below any real mistake (a wrong scale, a missing residual, a transposed weight give O(1)).
The fusion runs in float64 in both: 1e-10 of a sigma.
"""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from blends.config import BlendsConfig, Config, FilterConfig
from blends.data.simulator import consistent_flight
from blends.experiment import smooth_flight
from blends.learning import fusion, fusion_torch, inference
from blends.learning.checkpoint import save_checkpoint
from blends.learning.dataset import synthetic_sample
from blends.learning.ensemble import BlendsEnsemble
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.inference import InferenceModel, NetForward, tensor_shapes
from blends.learning.network import BlendsModel, BlendsNet
from blends.learning.samples import blends_trajectory
from blends.navigation.state import NE, NE_GNSS_ERROR, boxminus

DEFAULT = BlendsConfig()
# Every size differs from the default; 3 heads of 16; windows of 100 sharing 30.
OTHER = BlendsConfig(d_model=48, num_heads=3, num_layers=3, dim_feedforward=80,
                     window_len=100, window_overlap=30)


def randomize_heads(net: BlendsNet, seed: int, scale: float = 0.15) -> None:
    """The heads start at zero (outputs 0 whatever the body computes): make them live."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for head in (net.head_sf, net.head_sb, net.head_c):
            head.weight.copy_(scale * torch.randn(head.weight.shape, generator=gen))
            head.bias.copy_(0.1 * torch.randn(head.bias.shape, generator=gen))


def torch_model(sample, config, seed=0) -> BlendsModel:
    torch.manual_seed(seed)
    norm = FeatureNormalizer.fit([compute_features(sample, config)], config.feature_clip)
    model = BlendsModel(config, feature_names(config.feature_set), norm)
    randomize_heads(model.net, seed)
    model.net.eval()
    return model


@pytest.mark.parametrize("row_maxima", [False, True], ids=["bounded", "row_maxima"])
@pytest.mark.parametrize("config", [DEFAULT, OTHER], ids=["default", "other"])
def test_numpy_forward_equals_torch_forward(config, row_maxima, monkeypatch):
    """Both softmax shifts of the attention: the Cauchy-Schwarz bound (the usual case) and
    the row maxima, as torch (forced here)."""
    if row_maxima:
        monkeypatch.setattr(inference, "SHIFT_MAX_LOG2", 0.0)
    torch.manual_seed(1)
    n_features = 23
    net = BlendsNet(n_features, config).eval()
    randomize_heads(net, 2)
    weights = {k: v.numpy() for k, v in net.state_dict().items()}
    assert {k: tuple(v.shape) for k, v in weights.items()} == tensor_shapes(n_features, config)
    rng = np.random.default_rng(3)
    b, t = 3, config.window_len
    u = rng.normal(size=(b, t, n_features)).astype(np.float32)
    # Irregular epochs over up to 1e4 s: the time encoding's large angles are exercised.
    t_rel = np.cumsum(rng.uniform(0.1, 0.3, size=(b, t)), axis=1) + [[0.0], [3e3], [1e4]]
    with torch.no_grad():
        want = net(torch.as_tensor(u), torch.as_tensor(t_rel)).numpy()
    got = NetForward(weights, config)(u, t_rel)
    assert got.dtype == np.float32 and got.shape == (b, t, 3 * NE)
    assert 0.5 < np.abs(want).max() < 20.0  # order 1, heads live
    assert np.abs(got - want).max() < 1e-5


def test_sharp_attention_falls_back_to_row_maxima():
    """Query and key projections x20: score bounds in the hundreds (log2 units), where the
    bound as shift would underflow whole rows of weights to 0 (NaN outputs)."""
    torch.manual_seed(1)
    net = BlendsNet(23, DEFAULT).eval()
    randomize_heads(net, 2)
    with torch.no_grad():
        for layer in net.encoder.layers:
            layer.self_attn.in_proj_weight[:2 * DEFAULT.d_model] *= 20.0
    rng = np.random.default_rng(3)
    u = rng.normal(size=(1, 128, 23)).astype(np.float32)
    t_rel = np.cumsum(rng.uniform(0.1, 0.3, size=(1, 128)), axis=1)
    with torch.no_grad():
        want = net(torch.as_tensor(u), torch.as_tensor(t_rel)).numpy()
    got = NetForward({k: v.numpy() for k, v in net.state_dict().items()}, DEFAULT)(u, t_rel)
    assert np.isfinite(got).all()
    # Near one-hot weights pass float32 noise of the scores on at full gain: 1e-4, not 1e-5.
    assert np.abs(got - want).max() < 1e-4


@pytest.mark.parametrize("config", [DEFAULT, OTHER], ids=["default", "other"])
def test_numpy_windows_and_fusion_equal_torch(config):
    """Several windows (blended over their overlaps) and, for torch, a padded batch of two
    samples of different lengths; then the whole fusion (s, c from the heads)."""
    rng = np.random.default_rng(5)
    k = 3 * config.window_len + 37  # four or five windows, the last aligned to the end
    samples = [synthetic_sample(rng, k=k, outage=(40.0, 15.0), name="a"),
               synthetic_sample(rng, k=k // 2, name="b")]
    model = torch_model(samples[0], config)
    numpy_model = model.inference()
    prep = [model.prepare(s) for s in samples]
    assert len(prep[0].windows) >= 4
    with torch.no_grad():
        raw_t = model.raw_outputs(prep).numpy()
        dx_t, P_t = (a.numpy() for a in model.fuse(prep))
    raw_n = numpy_model.raw_outputs(prep)
    assert 0.5 < np.abs(raw_t).max() < 20.0
    assert np.abs(raw_n - raw_t).max() < 1e-5
    # The fusion amplifies float32 noise of s by at most exp(2 log_scale_max) per entry:
    # compare in units of the estimate's own sigma.
    dx_n, P_n = numpy_model.fuse(prep)
    sd = np.sqrt(np.diagonal(P_t, axis1=1, axis2=2))
    assert np.abs((dx_n - dx_t) / sd).max() < 1e-4
    assert np.abs((P_n - P_t) / (sd[:, :, None] * sd[:, None, :])).max() < 1e-4
    assert np.abs(dx_t / sd).max() > 0.1  # the corrections are live


def test_numpy_fusion_equals_torch_fusion_with_gnss_error_states():
    """18 states, s and c on the first 15, a diagonal information and vector added."""
    rng = np.random.default_rng(7)
    k, n = 40, NE_GNSS_ERROR

    def spd():
        a = rng.normal(size=(k, n, n))
        scale = np.exp(rng.uniform(-5, 3, size=(k, n)))
        return scale[:, :, None] * (a @ a.transpose(0, 2, 1) + n * np.eye(n)) * scale[:, None, :]

    P_f, P_b = spd(), spd()
    P_b[-5:] *= 1e10  # diffuse backward covariances at the end
    dx_f, dx_b = rng.normal(size=(k, n)), rng.normal(size=(k, n))
    s_f, s_b, c = (rng.normal(scale=0.8, size=(k, NE)) for _ in range(3))
    info_add, vec_add = rng.uniform(0.1, 2.0, size=n), rng.normal(size=(k, n))
    I_f, I_b = fusion.information_from_covariance(P_f), fusion.information_from_covariance(P_b)
    dx_n, P_n = fusion.blends_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add, vec_add)
    dx_t, P_t = (a.numpy() for a in fusion_torch.blends_fusion(
        dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add, vec_add))
    sd = np.sqrt(np.diagonal(P_t, axis1=1, axis2=2))
    assert np.abs((dx_n - dx_t) / sd).max() < 1e-10
    assert np.abs((P_n - P_t) / (sd[:, :, None] * sd[:, None, :])).max() < 1e-10
    assert np.abs(c).max() > 0.5 and np.abs(dx_n - dx_n.mean(0)).max() > 0.1


def test_a_whole_smooth_equals_the_torch_path():
    """smooth_flight (numpy) on a generated flight against the torch network's fusion of the
    same sample, on the trajectory the pipeline writes.

    The float32 noise of the raw outputs (~1e-6) moves D by as much, and the fused state
    by that times dx_f - dx_b (metres in the outage): a tenth of a millimetre here, 1e-3
    of the smallest sigmas (velocity, mm/s). A real mistake moves it by sigmas."""
    cfg_f = FilterConfig(gnss_latency_s=0.0)
    flight = consistent_flight(150.0, cfg_f, 12, motion="mixed")
    outages = [(flight.t0 + 70.0, flight.t0 + 85.0)]
    config = Config(filter=cfg_f, blends=dataclasses.replace(OTHER, window_len=256,
                                                             window_overlap=64))
    norm_sample = synthetic_sample(np.random.default_rng(2), k=300)
    model = torch_model(norm_sample, config.blends, seed=4)
    smoothed = smooth_flight(flight, model.inference(), config, outages)
    got, sample = smoothed.trajectories["blends"], smoothed.sample
    prep = model.prepare(sample)
    assert len(prep.windows) >= 3
    with torch.no_grad():
        want = blends_trajectory(sample, *(a.numpy() for a in model.fuse([prep])))
    np.testing.assert_array_equal(got.t, want.t)
    sd = np.sqrt(np.einsum("kii->ki", want.P))
    d = boxminus(got.x, want.x)
    assert np.abs(d[:, :3]).max() < 1e-3  # m
    assert np.abs(d / sd).max() < 2e-3
    assert np.abs((got.P - want.P) / (sd[:, :, None] * sd[:, None, :])).max() < 2e-3
    tfs = smoothed.trajectories["tfs"]
    assert np.abs(boxminus(want.x, tfs.x) / sd).max() > 0.5  # the network moved it


def test_ensemble_members_are_numpy_and_a_checkpoint_round_trips(tmp_path):
    s = synthetic_sample(np.random.default_rng(9), k=250)
    model = torch_model(s, OTHER, seed=2)
    ens = BlendsEnsemble([model])
    assert isinstance(ens.members[0], InferenceModel)
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = BlendsEnsemble.load(tmp_path / "ckpt").members[0]
    for key, value in model.net.state_dict().items():
        np.testing.assert_array_equal(loaded.weights[key], value.numpy())
    with pytest.raises(ValueError, match="wrong shape"):
        InferenceModel(DEFAULT, model.feature_names, model.normalizer, loaded.weights)


SMOOTH_CODE = """
import sys
from blends.cli import main
sys.argv = ["blends", "smooth", {run!r}, "--model", {model!r}, "--out", {out!r},
            "--any-filter-config", "--force"]
try:
    main()
except SystemExit as exc:
    code = exc.code
print(code, sorted(m for m in ("torch", "torch._inductor") if m in sys.modules))
"""


def test_blends_smooth_with_a_model_imports_no_torch(insane_run, tmp_path):
    """The whole `blends smooth` process with a checkpoint (load, chain, BLENDS, outputs)
    leaves torch out of sys.modules (seconds of a command's start-up)."""
    s = synthetic_sample(np.random.default_rng(1), k=200)
    model_dir = tmp_path / "model"
    save_checkpoint(torch_model(s, DEFAULT, seed=3), model_dir)
    out = tmp_path / "out"
    code = SMOOTH_CODE.format(run=str(insane_run), model=str(model_dir), out=str(out))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "0 []", res.stdout + res.stderr
    assert (out / "blends.csv").is_file()
