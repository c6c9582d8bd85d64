"""Random error processes of the simulated sensors.

Every function takes a :class:`numpy.random.Generator` and draws from it in a fixed
order, so the same generator state gives the same numbers. Times are float64 seconds,
possibly irregular; all processes are discretized exactly for the intervals they get.

White noise of a continuous density ``q`` (units/sqrt(Hz)) sampled as instantaneous
readings: sample k gets sigma ``q / sqrt(dt_k)`` with ``dt_k`` the half-sum of its two
neighbouring intervals, so that the trapezoidal integral over a span T has variance
``q**2 T`` exactly as the filter's ``Qd = q**2 dt`` assumes, for any sample spacing.

First-order Gauss-Markov ``dx/dt = -x/tau + w`` with stationary sigma ``s``: exact
discretization ``x_{k+1} = phi x_k + sqrt(1 - phi**2) s n_k``, ``phi = exp(-dt/tau)``,
started from the stationary distribution, so the sigma holds at any sample rate.
"""

from __future__ import annotations

import numpy as np

from blends.kernels import kernel


def _as_axes(value, n_axes: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n_axes,)).copy()
    if np.any(arr < 0.0) or not np.all(np.isfinite(arr)):
        raise ValueError(f"expected finite non-negative values, got {value!r}")
    return arr


def sample_intervals(t: np.ndarray) -> np.ndarray:
    """Effective interval of each sample: half the span to its two neighbours."""
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        raise ValueError("at least two sample times are needed")
    dt = np.diff(t)
    eff = np.empty(t.size)
    eff[0] = dt[0]
    eff[-1] = dt[-1]
    eff[1:-1] = 0.5 * (dt[:-1] + dt[1:])
    return eff


def white_from_density(t: np.ndarray, density, rng: np.random.Generator,
                       n_axes: int = 3) -> np.ndarray:
    """(N, n_axes) white noise of continuous density ``density`` [u/sqrt(Hz)] at times t."""
    q = _as_axes(density, n_axes)
    sigma = q[None, :] / np.sqrt(sample_intervals(t))[:, None]
    return sigma * rng.standard_normal((np.size(t), n_axes))


def white(n: int, sigma, rng: np.random.Generator, n_axes: int = 3) -> np.ndarray:
    """(n, n_axes) discrete white noise of per-sample sigma."""
    s = _as_axes(sigma, n_axes)
    return s[None, :] * rng.standard_normal((n, n_axes))


@kernel(signatures=("f8:1, f8:1, f8:1, f8:1, f8:2 -> f8:2",))
def _gm_recursion(dt, tau, sigma, x0, innov):
    n = innov.shape[0]
    m = innov.shape[1]
    out = np.empty((n, m))
    for j in range(m):
        out[0, j] = x0[j]
    for k in range(1, n):
        for j in range(m):
            phi = np.exp(-dt[k - 1] / tau[j])
            out[k, j] = phi * out[k - 1, j] + np.sqrt(1.0 - phi * phi) * sigma[j] * innov[k, j]
    return out


def gauss_markov(t: np.ndarray, sigma, tau, rng: np.random.Generator,
                 n_axes: int = 3) -> np.ndarray:
    """(N, n_axes) stationary first-order Gauss-Markov process at times ``t``.

    ``sigma`` is the stationary standard deviation, ``tau`` the correlation time [s]
    (autocorrelation exp(-|lag|/tau)); both scalars or per axis. Exact for any spacing.
    """
    t = np.asarray(t, dtype=float)
    s = _as_axes(sigma, n_axes)
    tau_a = np.broadcast_to(np.asarray(tau, dtype=float), (n_axes,)).copy()
    if np.any(tau_a <= 0.0) or not np.all(np.isfinite(tau_a)):
        raise ValueError(f"tau: expected positive finite correlation times, got {tau!r}")
    if t.size > 1 and np.any(np.diff(t) < 0.0):
        raise ValueError("times must not decrease")
    x0 = s * rng.standard_normal(n_axes)
    innov = rng.standard_normal((t.size, n_axes))
    if t.size == 0:
        return np.empty((0, n_axes))
    return _gm_recursion(np.diff(t), tau_a, s, x0, innov)


def random_constant(sigma, rng: np.random.Generator, n_axes: int = 3) -> np.ndarray:
    """A turn-on constant per axis, N(0, sigma**2)."""
    return _as_axes(sigma, n_axes) * rng.standard_normal(n_axes)


def smootherstep(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with three vanishing derivatives at both ends (7th-degree polynomial)."""
    x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3)


def rotor_vibration(t: np.ndarray, envelope: np.ndarray, freq_hz: np.ndarray,
                    amplitude_rms: np.ndarray, second_ratio: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Rotor harmonics sampled at ``t``: (N, 3).

    ``freq_hz`` (N,) is the instantaneous rotor frequency; the phase is its integral, so
    a drifting frequency gives a chirp, sampled (and aliased) at the IMU instants as a real
    IMU samples it. ``amplitude_rms`` (3,) is the RMS of the fundamental per axis, the
    second harmonic (blade passing of two-blade props) has ``second_ratio`` of it. Each
    axis and harmonic gets a uniformly random phase. ``envelope`` (N,) in [0, 1] scales
    everything (0 with the motors off).
    """
    t = np.asarray(t, dtype=float)
    amp = np.asarray(amplitude_rms, dtype=float) * np.sqrt(2.0)  # RMS -> peak
    phase = np.concatenate([[0.0], np.cumsum(0.5 * (freq_hz[1:] + freq_hz[:-1]) * np.diff(t))])
    phase *= 2.0 * np.pi
    phi0 = rng.uniform(0.0, 2.0 * np.pi, (2, 3))
    out = (np.sin(phase[:, None] + phi0[0][None, :]) * amp[None, :]
           + second_ratio * np.sin(2.0 * phase[:, None] + phi0[1][None, :]) * amp[None, :])
    return out * np.asarray(envelope, dtype=float)[:, None]


def markov_status(t: np.ndarray, mean_good_s: float, mean_bad_s: float,
                  rng: np.random.Generator, good: int = 1, bad: int = 0) -> np.ndarray:
    """Two-state status sequence (e.g. RTK fixed / float) with exponential dwell times.

    Starts in the good state; switching probabilities per interval are exact for the
    continuous-time chain with the given mean dwell times.
    """
    t = np.asarray(t, dtype=float)
    u = rng.uniform(size=t.size)
    out = np.empty(t.size, dtype=np.int64)
    state = good
    dt = np.diff(t, prepend=t[0] if t.size else 0.0)
    for k in range(t.size):
        if k > 0:
            mean = mean_good_s if state == good else mean_bad_s
            if u[k] < 1.0 - np.exp(-dt[k] / mean):
                state = bad if state == good else good
        out[k] = state
    return out
