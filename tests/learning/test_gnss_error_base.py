"""BLENDS and tfs+offset on the Gauss-Markov GNSS error base (filter.gnss_error_state).

* Linear model with a constant fix bias b, filters with the receiver's generic prior
  N(0, S): the BLENDS fusion's TFS equals the RTSS, and tfs+offset (the learned N(m, S_o)
  of b in place of the generic prior) equals the RTSS of the model whose prior is the
  learned one: the exact conditional Gaussian. Keeping the generic prior as well (a plain
  Kalman update of the TFS by m) is measurably different, and a seeded Monte Carlo shows
  it overconfident while the replacement is consistent.
* INS flight whose fixes carry a known constant offset: the offset is learned as GNSS minus
  RTK (label minus TFS on the 15 states), removes it, and the wrong sign doubles it.
* The untrained network is the TFS (and tfs+offset) of the 18-state base; a model refuses
  samples and runs of the other base (`blends smooth` exits 2).
"""

import dataclasses
import functools
import json

import numpy as np
import pytest

from blends.chisquare import chi2_ppf
from blends.config import BlendsConfig, FilterConfig
from blends.data.simulator import consistent_flight
from blends.learning.dataset import BlendsSample, context_from_fixes
from blends.learning.ensemble import BlendsEnsemble
from blends.learning.features import FeatureNormalizer, compute_features, feature_names
from blends.learning.network import BlendsModel
from blends.learning.offset import OffsetCorrector, flight_residuals
from blends.learning.samples import blends_trajectory, build_sample, label_states
from blends.learning.training import predict, tfs_fusion
from blends.navigation import earth, linear
from blends.navigation.sensors import PositionFixes
from blends.navigation.smoothers import rtss
from blends.navigation.state import boxminus, make_state
from blends.pipeline import run_classical

SIG_B = 1.3  # the filters' generic steady-state sigma of b [m]
LIN = [0, 3, 15]  # the linear model's p, v, b inside the 18 error states


def _learned_prior(S, m=0.0):
    """(x0, P0) of (p, v, b) as the filters build it: b ~ N(m, S), the first position
    from a fix (p0 + b known to 2 m)."""
    return (np.array([-m, 0.0, m]),
            np.array([[4.0 + S, 0.0, -S], [0.0, 1.0, 0.0], [-S, 0.0, S]]))


def _linear_model(n_epochs=60, dt=0.5):
    """1-D position/velocity (random walk) with a constant fix bias: z = p + b + v."""
    t = np.arange(n_epochs) * dt
    a = np.zeros((n_epochs - 1, 3, 3))
    a[:, 0, 1] = 1.0
    qc = np.zeros((n_epochs - 1, 3, 3))
    qc[:, 1, 1] = 0.05**2
    f, q = linear.discretize(a, qc, np.full(n_epochs - 1, dt))
    model = linear.LinearModel(t, f, q, np.tile([[1.0, 0.0, 1.0]], (n_epochs, 1, 1)),
                               np.full((n_epochs, 1, 1), 0.3**2))
    mask = np.ones(n_epochs, bool)
    mask[25:40] = False
    return model, mask


def _backward(model, z, mask, diffuse=1e8):
    """Backward covariance filter: p, v diffuse, b at the generic prior (constant)."""
    n_ep = len(model)
    phi = np.linalg.inv(model.F)
    rec = linear._empty_records(n_ep, 3, 1, -1)
    rec["t"] = model.t.copy()
    rec["Phi"][:-1] = phi
    rec["Qd"][:-1] = phi @ model.Q @ np.swapaxes(phi, -1, -2)
    rec["has_fix"] = mask.copy()
    x, P = np.zeros(3), np.diag([diffuse, diffuse, SIG_B**2])
    zz = np.where(mask[:, None], z, 0.0)
    for k in range(n_ep - 1, -1, -1):
        if k < n_ep - 1:
            x = phi[k] @ x
            P = phi[k] @ P @ phi[k].T + rec["Qd"][k]
        x, P = linear._record_and_update(rec, k, x, P, zz, mask, model)
    return rec


def _embedded_sample(fwd, bwd, mask) -> BlendsSample:
    """The linear filters' estimates as an 18-state BLENDS sample about the forward
    posterior; the other states independent (b_e, b_d carry only the generic prior)."""
    n_ep = len(fwd.t)
    S = SIG_B**2
    x_ref = np.tile(np.r_[make_state(0.6, 0.2, 300.0, [0.0, 0.0, 0.0], [1, 0, 0, 0]),
                          np.zeros(3)], (n_ep, 1))
    x_ref[:, 16] = fwd.x_post[:, 2]
    P_f = np.tile(np.eye(18), (n_ep, 1, 1))
    P_b = P_f.copy()
    P_f[:, 16, 16] = P_f[:, 17, 17] = P_b[:, 16, 16] = P_b[:, 17, 17] = S
    idx = np.ix_(range(n_ep), LIN, LIN)
    P_f[idx], P_b[idx] = fwd.P_post, bwd["P_prior"]
    dx_b = np.zeros((n_ep, 18))
    dx_b[:, LIN] = bwd["x_prior"] - fwd.x_post
    avail, since, sigma = context_from_fixes(fwd.t, mask, np.full((n_ep, 3), 0.3))
    info = np.zeros(18)
    info[15:] = 1.0 / S
    return BlendsSample(t=fwd.t, x_ref=x_ref, dx_f=np.zeros((n_ep, 18)), P_f=P_f, dx_b=dx_b,
                        P_b=P_b, gnss_available=avail, time_since_fix=since,
                        gnss_sigma=sigma, prior_information=info)


def _linear_estimate(sample, fwd, dx, P):
    """(x (K, 3), P (K, 3, 3)) of the linear (p, v, b) from a fusion result."""
    x = fwd.x_post + dx[:, LIN]
    return x, P[np.ix_(range(len(x)), LIN, LIN)]


def _keep_generic_prior(dx, P, m, S_o):
    """The alternative: a Kalman update of the TFS by m with noise S_o on b_n, the
    generic prior kept."""
    h = np.zeros(18)
    h[15] = 1.0
    gain = P @ h / (P[:, 15, 15] + S_o)[:, None]
    dx = dx + gain * (m - dx[:, 15])[:, None]
    return dx, P - gain[:, :, None] * (h @ P)[:, None, :]


def _simulate(model, rng, x0, P0):
    """(x (K, 3), z (K, 1)) drawn from the model (its noise acts on p and v only)."""
    x = np.empty((len(model), 3))
    x[0] = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(3)
    chol = np.linalg.cholesky(model.Q[:, :2, :2])
    w = np.einsum("kij,kj->ki", chol, rng.standard_normal((len(model) - 1, 2)))
    for k in range(len(model) - 1):
        x[k + 1] = model.F[k] @ x[k]
        x[k + 1, :2] += w[k]
    z = x[:, [0]] + x[:, [2]] + 0.3 * rng.standard_normal((len(model), 1))
    return x, z


@functools.cache
def _cached_model():
    return _linear_model()


def _problem(rng, m, S_o):
    model, mask = _cached_model()
    x_true, z = _simulate(model, rng, *_learned_prior(S_o, m))
    fwd = linear.kalman_forward(model, z, mask, *_learned_prior(SIG_B**2))
    return model, mask, x_true, z, fwd, _embedded_sample(fwd, _backward(model, z, mask), mask)


def test_offset_as_b_prior_is_the_exact_conditional_gaussian():
    rng = np.random.default_rng(11)
    m, S_o = 2.0, 0.8**2
    model, mask, _, z, fwd, sample = _problem(rng, m, S_o)
    # The TFS through the BLENDS fusion: the generic prior counted once, = the RTSS.
    x, P = _linear_estimate(sample, fwd, *tfs_fusion(sample))
    ref = rtss(fwd, np.add, np.subtract)
    sig = np.sqrt(np.einsum("kii->ki", ref.P))
    assert np.abs((x - ref.x) / sig).max() < 1e-5
    np.testing.assert_allclose(P, ref.P, rtol=1e-5, atol=1e-9)
    # tfs+offset (b_n's offset m, variance S_o) = the RTSS under the learned prior.
    corr = (np.array([m, 0.0, 0.0]), np.full(3, S_o))
    dx_o, P_o = tfs_fusion(sample, corr)
    x, P = _linear_estimate(sample, fwd, dx_o, P_o)
    exact = rtss(linear.kalman_forward(model, z, mask, *_learned_prior(S_o, m)),
                 np.add, np.subtract)
    sig = np.sqrt(np.einsum("kii->ki", exact.P))
    assert np.abs((x - exact.x) / sig).max() < 1e-5
    np.testing.assert_allclose(P, exact.P, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(P_o[:, 16, 16], S_o, rtol=1e-9)  # b_e: the learned prior alone
    # Keeping the generic prior as well is measurably different.
    dx_k, P_k = _keep_generic_prior(*tfs_fusion(sample), m, S_o)
    x_k, P_k = _linear_estimate(sample, fwd, dx_k, P_k)
    assert np.abs(P_k[:, 2, 2] / exact.P[:, 2, 2] - 1.0).min() > 0.2
    assert np.abs((x_k[:, 2] - exact.x[:, 2]) / sig[:, 2]).min() > 0.3


def test_offset_as_b_prior_gives_consistent_nees_by_monte_carlo():
    """Flights whose b follows the learned N(m, S_o): the position NEES (1 dof, one epoch
    per flight, before, inside and after the outage in turn) within its 99.9 % band with
    the replacement; above it when the generic prior is kept too."""
    rng = np.random.default_rng(5)
    m, S_o = 3.0, SIG_B**2
    corr = (np.array([m, 0.0, 0.0]), np.full(3, S_o))
    nees = {"replace": [], "keep": []}
    n = 40
    for i in range(n):
        _, _, x_true, _, fwd, sample = _problem(rng, m, S_o)
        k = (10, 32, 50)[i % 3]
        for name, (dx, P) in (("replace", tfs_fusion(sample, corr)),
                              ("keep", _keep_generic_prior(*tfs_fusion(sample), m, S_o))):
            x, P = _linear_estimate(sample, fwd, dx, P)
            nees[name].append((x_true[k, 0] - x[k, 0]) ** 2 / P[k, 0, 0])
    lo, hi = chi2_ppf(0.0005, n) / n, chi2_ppf(0.9995, n) / n
    assert lo < np.mean(nees["replace"]) < hi, np.mean(nees["replace"])
    assert np.mean(nees["keep"]) > hi, np.mean(nees["keep"])


# ---------------------------------------------------------------------------------------------
# INS flights

GM_CONFIG = FilterConfig(gnss_latency_s=0.0, gnss_error_state="gauss_markov")
SHIFT = np.array([2.5, -1.5, 3.0])  # NED m added to every fix


@pytest.fixture(scope="module")
def shifted_flight():
    flight = consistent_flight(70.0, GM_CONFIG, 5, motion="mixed", imu_rate_hz=100.0)
    g = flight.gnss
    p = earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref) + SHIFT
    lat, lon, h = earth.ned_to_geodetic(p, flight.ref)
    return dataclasses.replace(flight, gnss=PositionFixes(g.t, lat, lon, h, g.var_ned))


def _labelled_sample(flight, config):
    result = run_classical(flight, config, [(flight.t0 + 40.0, flight.t0 + 50.0)])
    x_label, valid = label_states(flight, result.forward.records.t, "truth", config)
    return result, build_sample(result, x_label, valid)


@pytest.fixture(scope="module")
def gm_sample(shifted_flight):
    return _labelled_sample(shifted_flight, GM_CONFIG)


def _rms(sample, dx):
    return np.sqrt(np.mean(np.sum((sample.d_label[:, :3] - dx[:, :3]) ** 2, -1)))


def test_the_offset_is_gnss_minus_rtk_and_removes_a_known_shift(gm_sample, shifted_flight):
    _, s = gm_sample
    assert s.n_error == 18 and s.x_ref.shape[1] == 19
    dx_t, _ = tfs_fusion(s)
    fitted = flight_residuals([s], [dx_t]).mean(0)
    np.testing.assert_allclose(fitted, SHIFT, atol=0.5)  # GNSS minus RTK: +SHIFT
    var = np.full(3, 0.2**2)
    right = tfs_fusion(s, (fitted, var))[0]
    wrong = tfs_fusion(s, (-fitted, var))[0]
    size = np.linalg.norm(SHIFT)
    assert _rms(s, dx_t) > 0.8 * size  # the TFS keeps the shift (b unobservable)
    assert _rms(s, right) < 0.15 * size
    assert _rms(s, wrong) > 1.7 * size
    # The 15-state base learns the same shift as a position correction, opposite sign.
    _, s15 = _labelled_sample(shifted_flight, dataclasses.replace(GM_CONFIG,
                                                                  gnss_error_state="off"))
    dx15, _ = tfs_fusion(s15)
    np.testing.assert_allclose(flight_residuals([s15], [dx15]).mean(0), -SHIFT, atol=0.5)


def _untrained(sample, offset=None, base="gauss_markov"):
    cfg = BlendsConfig()
    norm = FeatureNormalizer.fit([compute_features(sample, cfg)], cfg.feature_clip)
    return BlendsEnsemble([BlendsModel(cfg, feature_names(cfg.feature_set), norm)], offset,
                          gnss_error_state=base)


def test_untrained_blends_is_the_gm_tfs_and_tfs_plus_offset(gm_sample):
    result, s = gm_sample
    ens = _untrained(s)
    blends = blends_trajectory(s, *predict(ens.members[0], s))
    tfs = result.trajectories["tfs"]
    keep = np.isin(tfs.t, s.t)
    d = boxminus(blends.x, tfs.x[keep])
    sigma = np.sqrt(np.einsum("kii->ki", tfs.P[keep]))
    assert np.abs(d / sigma).max() < 1e-7
    scale = sigma[:, :, None] * sigma[:, None, :]
    assert np.abs((blends.P - tfs.P[keep]) / scale).max() < 1e-7
    # With an offset corrector of the GNSS error, its zone's offset is inside the base.
    oc = OffsetCorrector.fit({"a": (s.zone, SHIFT), "b": (s.zone, SHIFT + 0.4)}, "gnss_error")
    pred = _untrained(s, oc).predict(s)
    want = tfs_fusion(s, oc.correction(s.zone)[:2])
    np.testing.assert_allclose(pred.offset[0], want[0][:, :15], atol=1e-9)
    np.testing.assert_allclose(pred.offset[1], want[1][:, :15, :15], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pred.blends[0], pred.offset[0], atol=1e-9)


def test_a_model_refuses_the_other_base(gm_sample, insane_run, tmp_path):
    from click.testing import CliRunner

    from blends.cli import cli

    _, s = gm_sample
    with pytest.raises(ValueError, match="gnss_error_state 'off'"):
        _untrained(s, base="off").predict(s)
    with pytest.raises(ValueError, match="quantity"):
        _untrained(s, OffsetCorrector.fit({"a": (1, SHIFT)}), base="gauss_markov")
    for base, config_text, extra in (("gauss_markov", "", []),
                                     ("off", "filter:\n  gnss_error_state: gauss_markov\n",
                                      ["--any-filter-config"])):
        model_dir = tmp_path / f"model_{base}"
        _untrained(s, base=base).save(model_dir)
        (model_dir / "training.json").write_text(json.dumps({"filter": {}}))
        cfg = tmp_path / f"{base}.yaml"
        cfg.write_text(config_text or "{}\n")
        res = CliRunner().invoke(cli, ["smooth", str(insane_run), "--model", str(model_dir),
                                       "--out", str(tmp_path / f"out_{base}"), "--config",
                                       str(cfg), *extra])
        assert res.exit_code == 2, res.output
        assert f"trained with filter.gnss_error_state '{base}'" in " ".join(res.output.split())
        assert not (tmp_path / f"out_{base}").exists()
