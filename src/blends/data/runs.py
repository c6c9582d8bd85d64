"""One entry point for every run format: an INSANE run folder or a PX4 ULog file.

:func:`load_run` dispatches on the path (a ``.ulg`` file is a ULog flight, anything else
an INSANE run folder) and returns a :class:`~blends.data.flight.Flight`; every format's
errors are :class:`~blends.data.validation.InputFormatError`. Campaign manifests may list
either: an entry's name is a run folder or a ``.ulg`` file beside ``campaign.json``.

Log parameters: a ULog flight carries PX4's ``EKF2_GPS_POS_X/Y/Z`` and ``EKF2_GPS_DELAY``
in ``flight.meta["log_parameters"]``. :func:`flight_filter_config` lets them replace the
configured ``filter.lever_arm_m`` and ``filter.gnss_latency_s`` for that flight, unless
the configuration sets ``filter.use_log_gnss_parameters: false`` (then the configured
values always win). INSANE runs carry no such parameters.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from blends.data.flight import Flight
from blends.data.validation import InputFormatError

__all__ = ["load_run", "is_ulog", "flight_filter_config", "InputFormatError"]


def is_ulog(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() == ".ulg"


def load_run(path: str | os.PathLike, timestamp_policy: str = "error", *,
             max_gap_s: float = 0.05, max_fix_gap_s: float = 1.0,
             reference_deg: tuple[float, float, float] | None = None,
             report: dict | None = None) -> Flight:
    """Load an INSANE run folder or a ``.ulg`` log. ``reference_deg`` (ULog only) fixes
    the local frame's origin instead of the first valid fix; the other arguments are those
    of :func:`blends.data.insane.load_insane`."""
    path = Path(path)
    if not is_ulog(path):
        if reference_deg is not None:
            raise ValueError("reference_deg: an INSANE run takes its reference from its "
                             "README.txt")
        from blends.data.insane import load_insane

        return load_insane(path, timestamp_policy, max_gap_s=max_gap_s,
                           max_fix_gap_s=max_fix_gap_s, report=report)
    from blends.data.insane import CAMPAIGN, load_campaign
    from blends.data.ulog import load_ulog

    flight = load_ulog(path, timestamp_policy, max_gap_s=max_gap_s,
                       max_fix_gap_s=max_fix_gap_s, reference_deg=reference_deg,
                       report=report)
    manifest = path.parent / CAMPAIGN
    if manifest.is_file():
        flight.meta["load_report"]["campaign"] = str(manifest.resolve())
        for entry in load_campaign(path.parent, check_runs=False):
            if entry.name == path.name:
                flight.meta["split"] = entry.split
                return dataclasses.replace(flight, zone=entry.zone)
    return flight


def flight_filter_config(flight: Flight, config):
    """``config`` (a FilterConfig) with the flight's own GNSS lever arm and latency where
    its log has them and the configuration lets them in (see the module docstring)."""
    params = flight.meta.get("log_parameters") or {}
    if not params or not getattr(config, "use_log_gnss_parameters", True):
        return config
    return dataclasses.replace(config, **params)
