"""The array interface between the filters/smoothers and the BLENDS learning core.

One :class:`BlendsSample` is one flight with one GNSS-outage realization, sampled at the
record epochs k = 0..K-1 (increasing time). Everything is float64 numpy. Error states
follow the package convention (dp, dv, psi, dba, dbg) and are all expressed relative to
the same reference nominal state ``x_ref`` (the forward posterior), so that
``x = boxplus(x_ref, dx)`` for the forward, backward, smoothed and label estimates alike.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.navigation.state import GNSS_ERROR, NE, NE_GNSS_ERROR, NX, boxminus


class SampleError(ValueError):
    """A BlendsSample whose arrays do not follow the interface."""


def _f64(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise SampleError(f"{name}: shape {arr.shape}, expected {shape}")
    return arr


@dataclasses.dataclass
class BlendsSample:
    """One flight, one outage realization: the filter outputs BLENDS reads.

    t               (K,)        epoch times [s], strictly increasing
    x_ref           (K, 16)     reference nominal state (the forward posterior)
    dx_f            (K, 15)     forward error estimate relative to x_ref (zero in practice)
    P_f             (K, 15, 15) forward posterior covariance (positive definite)
    dx_b            (K, 15)     backward prior estimate, boxminus(x_b, x_ref)
    P_b             (K, 15, 15) backward prior covariance; finite, may be enormous (diffuse,
                                ~1e10..1e12) near the end where it has no information yet
    gnss_available  (K,) bool   a GNSS fix was used at k
    time_since_fix  (K,)        s since the last used fix (inf before the first one)
    gnss_sigma      (K, 3)      reported GNSS NED sigma [m], NaN where no fix was reported
    d_label         (K, 15) | None  boxminus(x_label, x_ref); only dp, dv, psi are used
    name            flight name
    outages         [(start, end)] outage intervals [s, same clock as t]
    zone            flight zone (None if unknown); selects the ``tfs+offset`` correction
    innovation      (K, 3) | None  forward GNSS innovation [m, NED], NaN without a used fix
    innovation_sigma (K, 3) | None sqrt of the innovation covariance's diagonal [m], NaN alike
    prior_information (18,) | None  with ``filter.gnss_error_state`` on: the diagonal
                    information of the GNSS error's steady-state prior that both filters
                    carry (:attr:`FilterRecords.prior_information`), zero on the 15

    With ``filter.gnss_error_state`` on, x_ref is (K, 19) and dx_f, P_f, dx_b, P_b are
    sized 18 (the GNSS error b appended, see :mod:`blends.navigation.state`); d_label stays
    (K, 15): the labels are navigation states.
    """

    t: np.ndarray
    x_ref: np.ndarray
    dx_f: np.ndarray
    P_f: np.ndarray
    dx_b: np.ndarray
    P_b: np.ndarray
    gnss_available: np.ndarray
    time_since_fix: np.ndarray
    gnss_sigma: np.ndarray
    d_label: np.ndarray | None = None
    name: str = ""
    outages: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    zone: int | None = None
    innovation: np.ndarray | None = None
    innovation_sigma: np.ndarray | None = None
    prior_information: np.ndarray | None = None

    def __post_init__(self):
        t = np.asarray(self.t, dtype=np.float64)
        if t.ndim != 1 or t.size < 1:
            raise SampleError(f"t: expected a non-empty 1-D array, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise SampleError("t: non-finite epoch times")
        if t.size > 1 and not np.all(np.diff(t) > 0.0):
            raise SampleError("t: epoch times must be strictly increasing")
        k = t.size
        self.t = t
        n = np.shape(self.P_f)[-1] if np.ndim(self.P_f) == 3 else NE
        if n not in (NE, NE_GNSS_ERROR):
            raise SampleError(f"P_f: {n} error states; expected {NE} or {NE_GNSS_ERROR}")
        self.x_ref = _f64("x_ref", self.x_ref, (k, n + 1))
        self.dx_f = _f64("dx_f", self.dx_f, (k, n))
        self.P_f = _f64("P_f", self.P_f, (k, n, n))
        self.dx_b = _f64("dx_b", self.dx_b, (k, n))
        self.P_b = _f64("P_b", self.P_b, (k, n, n))
        if n == NE_GNSS_ERROR:
            if self.prior_information is None:
                raise SampleError("prior_information: needed with the GNSS error states")
            info = _f64("prior_information", self.prior_information, (n,))
            if np.any(info[:NE] != 0.0) or np.any(info[GNSS_ERROR] <= 0.0):
                raise SampleError("prior_information: expected zeros on the 15 navigation "
                                  "states and positive values on the GNSS error")
            self.prior_information = info
        elif self.prior_information is not None:
            raise SampleError("prior_information: only with the GNSS error states")
        self.time_since_fix = _f64("time_since_fix", self.time_since_fix, (k,))
        self.gnss_sigma = _f64("gnss_sigma", self.gnss_sigma, (k, 3))
        avail = np.asarray(self.gnss_available)
        if avail.shape != (k,):
            raise SampleError(f"gnss_available: shape {avail.shape}, expected {(k,)}")
        self.gnss_available = avail.astype(bool)
        for name in ("x_ref", "dx_f", "P_f", "dx_b", "P_b"):
            if not np.all(np.isfinite(getattr(self, name))):
                # A diffuse backward covariance must be given as a large finite number.
                raise SampleError(f"{name}: non-finite values (use a large finite diffuse P_b)")
        for name in ("P_f", "P_b"):
            p = getattr(self, name)
            if np.any(np.diagonal(p, axis1=1, axis2=2) <= 0.0):
                raise SampleError(f"{name}: non-positive variances on the diagonal")
        if np.any(np.isnan(self.time_since_fix)) or np.any(self.time_since_fix < 0.0):
            raise SampleError("time_since_fix: NaN or negative values")
        if self.d_label is not None:
            self.d_label = _f64("d_label", self.d_label, (k, NE))
            if not np.all(np.isfinite(self.d_label)):
                raise SampleError("d_label: non-finite values")
        self.outages = [(float(a), float(b)) for a, b in self.outages]
        for name in ("innovation", "innovation_sigma"):
            if getattr(self, name) is not None:
                setattr(self, name, _f64(name, getattr(self, name), (k, 3)))

    def __len__(self) -> int:
        return self.t.size

    @property
    def n_error(self) -> int:
        """15, or 18 with the GNSS error states (``filter.gnss_error_state``)."""
        return self.P_f.shape[-1]

    @property
    def has_label(self) -> bool:
        return self.d_label is not None


def label_from_state(x_label: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """Label error state ``boxminus(x_label, x_ref)`` (K, 15)."""
    return boxminus(np.asarray(x_label, dtype=np.float64), np.asarray(x_ref, dtype=np.float64))


def context_from_fixes(
    t: np.ndarray, fix_used: np.ndarray, fix_sigma: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gnss_available, time_since_fix, gnss_sigma) from per-epoch fix usage.

    ``fix_used`` (K,) bool; ``fix_sigma`` (K, 3) reported NED sigma at the epochs with a
    fix (other rows ignored). time_since_fix is inf before the first fix.
    """
    t = np.asarray(t, dtype=np.float64)
    used = np.asarray(fix_used, dtype=bool)
    last = np.where(used, t, -np.inf)
    last = np.maximum.accumulate(last)
    since = t - last  # inf where no fix yet
    sigma = np.full((t.size, 3), np.nan)
    if fix_sigma is not None:
        fs = np.asarray(fix_sigma, dtype=np.float64)
        sigma[used] = fs[used]
    return used, since, sigma


def sample_from_states(
    t: np.ndarray,
    x_f: np.ndarray,
    P_f: np.ndarray,
    x_b: np.ndarray,
    P_b: np.ndarray,
    gnss_available: np.ndarray,
    time_since_fix: np.ndarray,
    gnss_sigma: np.ndarray,
    x_label: np.ndarray | None = None,
    name: str = "",
    outages: list[tuple[float, float]] | None = None,
) -> BlendsSample:
    """Sample from forward posterior and backward prior nominal states (DESIGN §5).

    x_ref = x_f, dx_f = 0, dx_b = boxminus(x_b, x_ref), d_label = boxminus(x_label, x_ref).
    """
    x_f = np.asarray(x_f, dtype=np.float64)
    return BlendsSample(
        t=t,
        x_ref=x_f,
        dx_f=np.zeros(x_f.shape[:-1] + (NE,)),
        P_f=P_f,
        dx_b=boxminus(np.asarray(x_b, dtype=np.float64), x_f),
        P_b=P_b,
        gnss_available=gnss_available,
        time_since_fix=time_since_fix,
        gnss_sigma=gnss_sigma,
        d_label=None if x_label is None else label_from_state(x_label, x_f),
        name=name,
        outages=list(outages or []),
    )


def _correlation(rng: np.random.Generator, n: int, rank: int = 4) -> np.ndarray:
    a = rng.normal(size=(n, rank))
    c = a @ a.T + np.diag(rng.uniform(0.5, 1.5, n))
    d = np.sqrt(np.diag(c))
    return c / np.outer(d, d)


def synthetic_sample(
    rng: np.random.Generator,
    k: int = 600,
    rate_hz: float = 5.0,
    outage: tuple[float, float] | None = (40.0, 10.0),
    diffuse_ratio: float = 1e5,
    t0: float = 0.0,
    name: str = "synthetic",
) -> BlendsSample:
    """Statistically consistent synthetic arrays for tests and timing (not a simulation).

    A smooth trajectory near the INSANE site gives x_ref. P_f and P_b have realistic
    sigmas and a fixed random correlation structure; both grow inside the outage
    (``(start offset s, duration s)``, forward and backward in their own time direction),
    and P_b becomes diffuse at the end of the flight (sigma times ``1 + diffuse_ratio``
    at the last epoch, e-folding over 2 s). The truth error d ~ N(0, P_f) is the label;
    dx_f = 0 and dx_b = d + w, w ~ N(0, P_b) with its sigma capped at 3x its non-diffuse
    value (a backward filter that has no information yet sits at the forward estimate).
    """
    from blends.navigation.rotation import dcm_to_quat, euler_to_dcm

    dt = 1.0 / rate_hz
    t_rel = np.arange(k) * dt
    t = t0 + t_rel
    # Trajectory: smooth velocities, position integrated in NED metres.
    ph = rng.uniform(0, 2 * np.pi, 4)
    v = np.column_stack([2.0 * np.sin(0.05 * t_rel + ph[0]), 2.0 * np.cos(0.04 * t_rel + ph[1]),
                         0.3 * np.sin(0.1 * t_rel + ph[2])])
    p = np.cumsum(v, axis=0) * dt
    lat0, lon0, h0 = np.deg2rad(30.6), np.deg2rad(34.8), 600.0
    x_ref = np.zeros((k, NX))
    x_ref[:, 0] = lat0 + p[:, 0] / 6.36e6
    x_ref[:, 1] = lon0 + p[:, 1] / (6.38e6 * np.cos(lat0))
    x_ref[:, 2] = h0 - p[:, 2]
    x_ref[:, 3:6] = v
    yaw = np.angle(np.exp(1j * (0.02 * t_rel + ph[3])))
    dcm = euler_to_dcm(0.05 * np.sin(0.3 * t_rel), 0.05 * np.cos(0.2 * t_rel), yaw)
    x_ref[:, 6:10] = dcm_to_quat(dcm)
    x_ref[:, 10:13] = rng.normal(0.0, 0.02, 3)
    x_ref[:, 13:16] = rng.normal(0.0, 1e-4, 3)

    base = np.array([1.0, 1.0, 2.0, 0.05, 0.05, 0.08, 0.005, 0.005, 0.03,
                     0.02, 0.02, 0.03, 1e-4, 1e-4, 1.5e-4])
    grow_f = np.zeros(k)
    grow_b = np.zeros(k)
    avail = np.ones(k, dtype=bool)
    outages = []
    if outage is not None:
        a, b = t0 + outage[0], t0 + outage[0] + outage[1]
        inside = (t >= a) & (t < b)
        avail[inside] = False
        grow_f[inside] = t[inside] - a
        grow_b[inside] = b - t[inside]
        outages.append((a, b))
    sig_f = base * _growth(grow_f)
    sig_b = base * _growth(grow_b) * rng.uniform(0.8, 1.25, NE)
    diffuse = 1.0 + diffuse_ratio * np.exp(-(t[-1] - t) / 2.0)
    sig_b_eff = np.minimum(sig_b * diffuse[:, None], 3.0 * sig_b)
    sig_b = sig_b * diffuse[:, None]
    r_f, r_b = _correlation(rng, NE), _correlation(rng, NE)
    P_f = sig_f[:, :, None] * r_f * sig_f[:, None, :]
    P_b = sig_b[:, :, None] * r_b * sig_b[:, None, :]
    l_f = np.linalg.cholesky(r_f)
    l_b = np.linalg.cholesky(r_b)
    d = sig_f * (rng.normal(size=(k, NE)) @ l_f.T)
    w = sig_b_eff * (rng.normal(size=(k, NE)) @ l_b.T)
    reported = np.array([1.2, 1.2, 2.5]) * rng.uniform(0.9, 1.1, (k, 3))
    gnss_sigma = np.where(avail[:, None], reported, np.nan)
    avail_, since, _ = context_from_fixes(t, avail)
    return BlendsSample(
        t=t, x_ref=x_ref, dx_f=np.zeros((k, NE)), P_f=P_f, dx_b=d + w, P_b=P_b,
        gnss_available=avail_, time_since_fix=since, gnss_sigma=gnss_sigma, d_label=d,
        name=name, outages=outages,
    )


def _growth(tau: np.ndarray) -> np.ndarray:
    """Per-state sigma growth factors (K, 15) after tau s without GNSS: position about
    quadratic, velocity linear, attitude slow, biases constant."""
    tau = tau[:, None]
    pos = 1.0 + 0.05 * tau**2
    vel = 1.0 + 0.3 * tau
    att = 1.0 + 0.02 * tau
    bias = np.ones_like(tau)
    return np.concatenate([np.repeat(pos, 3, 1), np.repeat(vel, 3, 1), np.repeat(att, 3, 1),
                           np.repeat(bias, 6, 1)], axis=1)
