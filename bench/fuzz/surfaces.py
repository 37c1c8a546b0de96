"""Every surface by name, and one surface's seeded run."""

from __future__ import annotations

import logging
import random
import time
import warnings
from collections.abc import Callable

import numpy as np

from bench.fuzz.core import SurfaceReport
from bench.fuzz.decoders import (
    fuzz_wire_clock,
    fuzz_wire_delivery,
    fuzz_wire_estimate,
    fuzz_wire_peek,
    fuzz_wire_report,
)
from bench.fuzz.mavlink import fuzz_bridge, fuzz_vehicle, fuzz_vehicle_param_set
from bench.fuzz.sim_surfaces import fuzz_admin, fuzz_recorder, fuzz_scenario, fuzz_status_board

# ------------------------------------------------------------------------------------------------ main

SURFACES: dict[str, Callable[[random.Random, int, SurfaceReport], None]] = {
    "wire.estimate": fuzz_wire_estimate, "wire.delivery": fuzz_wire_delivery, "wire.clock": fuzz_wire_clock,
    "wire.report": fuzz_wire_report, "wire.peek_kind": fuzz_wire_peek, "status_board": fuzz_status_board,
    "recorder": fuzz_recorder, "admin": fuzz_admin, "scenario": fuzz_scenario, "vehicle": fuzz_vehicle,
    "vehicle.param_set": fuzz_vehicle_param_set, "bridge": fuzz_bridge,
}


def run_surface(name: str, n: int, seed: int) -> SurfaceReport:
    """Fuzz one surface with ``n`` inputs from ``seed``; the report of what happened."""
    report = SurfaceReport(name)
    started = time.perf_counter()
    quiet = [logging.getLogger(name) for name in ("sim", "bridge", "agents", "fuzz")]
    propagate = [log.propagate for log in quiet]
    silent = logging.NullHandler()
    try:
        for log in quiet:  # the surfaces log what they refuse; thousands of lines would bury the report
            log.propagate = False
            log.addHandler(silent)
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            SURFACES[name](random.Random(f"{seed}:{name}"), n, report)
    finally:
        for log, value in zip(quiet, propagate, strict=True):
            log.propagate = value
            log.removeHandler(silent)
    report.seconds = time.perf_counter() - started
    return report
