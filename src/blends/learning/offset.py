"""The constant-offset corrector ``tfs+offset``: the simplest learned correction, and the
bar BLENDS has to clear.

Learned from the same RTK labels as BLENDS: per training flight, the mean of
(label - TFS) position over the epochs with a GNSS fix (what the TFS inherits from the
GNSS: datum of the RTK base, zone-dependent errors). The correction of a flight is the
mean of its zone's flights when that zone was trained on, otherwise the mean of all
training flights. Added to the TFS position, with the offset's own uncertainty added to
the position covariance so that its NEES stays honest:

* trained zone (n flights): the between-flight variance s^2 pooled over the trained
  zones (the zones' flights about their own zone mean, nu = N - Z degrees of freedom),
  times (1 + 1/n) (a new flight's deviation plus the zone mean's error);
* unseen zone: a new zone's mean lies about the campaign's with the between-zone
  variance tau^2, and its flight about that with s^2 (one-way random effects). tau^2 is
  estimated without bias from the zones' mean square (the zone means about the mean of
  all N flights, Z - 1 degrees of freedom) less its share of s^2, and the predictive
  variance of the new flight about that mean is tau^2 (1 + sum n_z^2 / N^2) +
  s^2 (1 + 1/N), each of the two mean squares' terms times its own Student factor below
  (nu = Z - 1 and N - Z). Treating the N flights as exchangeable instead (their variance
  about their mean) sees only (Z - 1) / Z of tau^2 and credits it with N - 1 dof: with
  two trained zones whose means lie apart as far as a flight from its zone's, the mean
  NEES of an unseen zone was 5.2, and 9.8 at twice that
  (``benchmarks/bench_nees_by_chance.py``). Flights without a zone count as zones of one
  flight; with one zone only, or no zone of two flights, the flights are taken as
  exchangeable (nothing tells zone from flight);
* both times nu / (nu - 2), the variance of the Student-t predictive: s^2 from a few
  flights is as often too small as too large, and 1 / s^2 is then too large on average
  (with nu = 3, three times on average), so the NEES is too high. With nu <= 2 no such
  factor exists: in a trained zone ``SINGLE_FLIGHT_SIGMA_M`` is then the floor of the
  spread; the between-zone part of an unseen zone (two or three trained zones) is taken
  as estimated. A spread of zones known from two or three is as uncertain as a variance
  can be: no factor makes that NEES right on average, and a large one would make it
  far too small on the campaigns whose unseen zone lies near the others;
* plus, in both cases, the mean within-flight variance of the residual about its flight's
  mean (the slowly varying part of the GNSS error that no constant removes).

Everything is NED metres about the flight's reference, like the error states.

With the GNSS error states (``filter.gnss_error_state: gauss_markov``, 18 error states)
the TFS already splits the fixes into position p and slowly varying fix error b, and its
position is uncertain mainly through b (unobservable apart from p by the fixes alone). The
offset is then learned as what it is, an estimate of b: per flight the mean of
GNSS minus RTK, (p + b)_TFS - p_label (p + b is what the fixes determine, whatever the
TFS's split), with the same predictive variance S_o. It enters the fusion as the prior
of b in place of the receiver's generic steady state N(0, S) that the TFS counted once
(:func:`gnss_error_terms`): both are distributions of the same b, the learned one
conditioned on the campaign's flights (drawn from the generic one), so keeping both would
count the generic prior as independent evidence. The position follows through the
fusion's p-b coupling, with a covariance that holds b's learned uncertainty once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from blends.learning.dataset import BlendsSample
from blends.navigation.state import DP, GNSS_ERROR, GNSS_ERROR_NOMINAL, NE, NE_GNSS_ERROR

# What a corrector's flight offsets are: "position": label minus TFS position, added to the
# 15-state TFS; "gnss_error": GNSS minus RTK, the fix error b of the 18-state TFS.
QUANTITIES = ("position", "gnss_error")

# Used only when no two flights exist to estimate a spread: an offset learned from one
# flight is known to about the size of a conventional receiver's slowly varying error.
SINGLE_FLIGHT_SIGMA_M = (1.0, 1.0, 1.5)


def flight_offset(samples: Sequence[BlendsSample], tfs_dx: Sequence[np.ndarray]) -> np.ndarray:
    """Mean label-minus-TFS position (3,) over the GNSS epochs of one flight's samples."""
    return flight_residuals(samples, tfs_dx).mean(axis=0)


def flight_residuals(samples: Sequence[BlendsSample], tfs_dx: Sequence[np.ndarray]
                     ) -> np.ndarray:
    """Per GNSS epoch of one flight's samples (N, 3): label minus TFS position on the
    15-state base; GNSS minus RTK, (p + b)_TFS - p_label, with the GNSS error states."""
    parts = []
    for s, dx in zip(samples, tfs_dx, strict=True):
        if s.d_label is None:
            raise ValueError(f"{s.name}: the offset needs labelled samples")
        use = s.gnss_available if np.any(s.gnss_available) else np.ones(len(s), bool)
        r = s.d_label[use][:, DP] - dx[use][:, DP]
        if s.n_error == NE_GNSS_ERROR:
            r = s.x_ref[use][:, GNSS_ERROR_NOMINAL] + dx[use][:, GNSS_ERROR] - r
        parts.append(r)
    return np.concatenate(parts)


def residual_quantity(sample: BlendsSample) -> str:
    """The :data:`QUANTITIES` entry a sample's base learns its offset as."""
    return "gnss_error" if sample.n_error == NE_GNSS_ERROR else "position"


def gnss_error_terms(sample: BlendsSample, correction: tuple[np.ndarray, np.ndarray] | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(diagonal information (18,), information vector (K, 18)) that the two-filter fusion
    of an 18-state sample adds to I_f + I_b and to I_f dx_f + I_b dx_b.

    Without ``correction`` (the TFS): the steady-state prior of b that both filters carry,
    counted once (-I_0, and I_0 times b's nominal: the prior mean 0 is -x_ref's b about
    x_ref). With ``correction = (m, S_o)`` (tfs+offset): the generic prior taken out
    altogether and the learned N(m, S_o) of b put in its place (see the module docstring),
    i.e. a pseudo-measurement of b with H = [0 I], value m and noise S_o on the TFS's
    likelihood.
    """
    i0 = np.asarray(sample.prior_information, dtype=float)
    b_ref = sample.x_ref[:, GNSS_ERROR_NOMINAL]
    info = -i0
    vec = np.zeros((len(sample), NE_GNSS_ERROR))
    vec[:, GNSS_ERROR] = i0[GNSS_ERROR] * b_ref
    if correction is not None:
        m, var = (np.asarray(a, dtype=float) for a in correction)
        if np.any(var <= 0.0):
            raise ValueError("offset variance must be positive on the GNSS error base")
        info = info.copy()
        info[GNSS_ERROR] += 1.0 / var - i0[GNSS_ERROR]
        vec[:, GNSS_ERROR] += i0[GNSS_ERROR] * b_ref + (m - b_ref) / var
    return info, vec


def _student_factor(dof: float) -> float:
    """nu / (nu - 2): the mean of 1 / s^2 over sample variances of nu dof, times sigma^2;
    1 where it does not exist (nu <= 2)."""
    return dof / (dof - 2.0) if dof > 2 else 1.0


@dataclasses.dataclass
class OffsetCorrector:
    """Per-zone and overall mean offsets [m] (label minus TFS, NED) and their spreads."""

    flight_offsets: dict[str, list[float]]  # flight name -> (3,)
    flight_zones: dict[str, int | None]
    flight_within_var: dict[str, list[float]] | None = None  # name -> (3,) m^2
    quantity: str = "position"  # one of QUANTITIES

    def __post_init__(self):
        if self.quantity not in QUANTITIES:
            raise ValueError(f"offset corrector: quantity {self.quantity!r}, expected one of "
                             f"{QUANTITIES}")
        if not self.flight_offsets:
            raise ValueError("offset corrector: no training flights")
        self.flight_offsets = {k: [float(x) for x in v] for k, v in self.flight_offsets.items()}
        self.flight_zones = {k: (None if z is None else int(z))
                             for k, z in self.flight_zones.items()}
        missing = set(self.flight_offsets) - set(self.flight_zones)
        if missing:
            raise ValueError(f"offset corrector: no zone for {sorted(missing)[:3]}")
        within = self.flight_within_var or {}
        self.flight_within_var = {k: [float(x) for x in within.get(k, (0.0, 0.0, 0.0))]
                                  for k in self.flight_offsets}

    @classmethod
    def fit(cls, per_flight: Mapping[str, tuple], quantity: str = "position"
            ) -> OffsetCorrector:
        """From ``{flight: (zone, offset (3,))}`` or ``{flight: (zone, residuals (N, 3))}``
        (then the offset is their mean and their variance the within-flight part)."""
        offsets, zones, within = {}, {}, {}
        for n, (z, r) in per_flight.items():
            r = np.asarray(r, float)
            zones[n] = z
            offsets[n] = list(r.reshape(-1, 3).mean(0))
            within[n] = list(r.var(0)) if r.ndim == 2 else [0.0, 0.0, 0.0]
        return cls(offsets, zones, within, quantity)

    def _arr(self, names) -> np.ndarray:
        return np.array([self.flight_offsets[n] for n in names], dtype=float).reshape(-1, 3)

    @property
    def zones(self) -> list[int]:
        return sorted({z for z in self.flight_zones.values() if z is not None})

    def _pooled_within_var(self, names) -> tuple[np.ndarray, int]:
        """Between-flight variance pooled over the zones' own means, and its dof."""
        dev, dof = [], 0
        for z in self.zones:
            a = self._arr([n for n in names if self.flight_zones[n] == z])
            if len(a) > 1:
                dev.append(((a - a.mean(0)) ** 2).sum(0))
                dof += len(a) - 1
        return (np.sum(dev, axis=0) / dof if dof else np.zeros(3)), dof

    def _unseen_zone_var(self, names) -> np.ndarray:
        """Predictive variance (3,) of a flight of an unseen zone about the mean of the
        ``names`` flights, before the within-flight part (module docstring)."""
        groups: dict = {}
        for n in names:
            z = self.flight_zones[n]
            groups.setdefault(n if z is None else z, []).append(n)
        zones = [self._arr(g) for g in groups.values()]
        sizes = np.array([len(g) for g in zones], dtype=float)
        n_all, n_zones = sizes.sum(), len(zones)
        within_dof = n_all - n_zones
        a = np.concatenate(zones)
        if n_zones < 2 or within_dof < 1:  # zone and flight spread not separable
            var = a.var(0, ddof=1) if len(a) > 1 else np.zeros(3)
            return self._predictive(var, len(a) - 1) * (1.0 + 1.0 / n_all)
        mean = a.mean(0)
        ms_within = sum(((g - g.mean(0)) ** 2).sum(0) for g in zones) / within_dof
        ms_between = sum(len(g) * (g.mean(0) - mean) ** 2 for g in zones) / (n_zones - 1)
        share = np.sum(sizes ** 2) / n_all ** 2  # the mean's variance, in units of tau^2
        n0 = (n_all - np.sum(sizes ** 2) / n_all) / (n_zones - 1)  # E[MSB] = s^2 + n0 tau^2
        # V = tau^2 (1 + share) + s^2 (1 + 1/N) with tau^2 = (MSB - MSW) / n0 when positive.
        w_b = np.where(ms_between > ms_within, (1.0 + share) / n0, 0.0)
        w_w = 1.0 + 1.0 / n_all - w_b
        return (w_b * ms_between * _student_factor(n_zones - 1)
                + w_w * ms_within * _student_factor(within_dof))

    @staticmethod
    def _predictive(var: np.ndarray, dof: int) -> np.ndarray:
        """Student-t predictive variance of a sample variance with ``dof``."""
        if dof > 2:
            return var * _student_factor(dof)
        return np.maximum(var, np.square(SINGLE_FLIGHT_SIGMA_M))

    def correction(self, zone: int | None = None, exclude: str | None = None
                   ) -> tuple[np.ndarray, np.ndarray, bool]:
        """(offset (3,), variance (3,), zone_trained) for a flight of ``zone``.

        ``exclude`` leaves one training flight out (its own offset is not a prediction
        of itself: used for the residual labels of BLENDS).
        """
        names = [n for n in self.flight_offsets if n != exclude] or list(self.flight_offsets)
        in_zone = [n for n in names if zone is not None and self.flight_zones[n] == zone]
        used = in_zone or names
        within = np.mean([self.flight_within_var[n] for n in used], axis=0)
        a = self._arr(used)
        if in_zone:
            var = self._predictive(*self._pooled_within_var(names)) * (1.0 + 1.0 / len(a))
        else:
            var = self._unseen_zone_var(names)
        return a.mean(0), var + within, bool(in_zone)

    def state_correction(self, zone: int | None = None, exclude: str | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(dx (15,), variance (15,)) on the position block, zeros elsewhere."""
        if self.quantity != "position":
            raise ValueError("a GNSS-error offset is fused as a measurement of b, not added")
        c, var, _ = self.correction(zone, exclude)
        dx, v = np.zeros(NE), np.zeros(NE)
        dx[DP], v[DP] = c, var
        return dx, v

    def apply(self, dx_s: np.ndarray, P_s: np.ndarray, zone: int | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Offset-corrected (dx_s, P_s) of a TFS result (K, 15), (K, 15, 15)."""
        c, v = self.state_correction(zone)
        P = np.array(P_s, dtype=float, copy=True)
        idx = np.arange(NE)
        P[:, idx, idx] += v
        return np.asarray(dx_s, float) + c, P

    def to_dict(self) -> dict:
        def entry(zone):
            c, var, _ = self.correction(zone)
            return {"offset_ned_m": c.tolist(), "variance_m2": var.tolist()}

        return {"quantity": self.quantity, "flight_offsets_ned_m": self.flight_offsets,
                "flight_zones": self.flight_zones,
                "flight_within_variance_m2": self.flight_within_var,
                "zones": {str(z): entry(z) for z in self.zones}, "overall": entry(None)}

    @classmethod
    def from_dict(cls, doc: Mapping) -> OffsetCorrector:
        return cls(dict(doc["flight_offsets_ned_m"]), dict(doc["flight_zones"]),
                   doc.get("flight_within_variance_m2"), doc.get("quantity", "position"))
