"""``swarm vehicle`` / ``python -m sim.vehicle``: the command line of one simulated vehicle.

``main(argv)`` parses the options (``build_parser``; all documented in docs/vehicle.md), builds the autopilot
and the node (``build_node``) and serves until SIGINT/SIGTERM (``run``), then writes the stats file.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from sim.vehicle.ardupilot import ARDUPILOT_PARAMS, BOOT_MODE, COPTER_MODES
from sim.vehicle.autopilot import Autopilot
from sim.vehicle.framing import load_signing_key
from sim.vehicle.links import LinkConfig
from sim.vehicle.node import NodeConfig, VehicleNode
from sim.vehicle.params import PX4_PARAMS, ParamStore
from sim.vehicle.physics import PhysicsParams, VehicleState
from sim.vehicle.profiles import PROFILES, Dialect
from sim.vehicle.telemetry import GeoOrigin

logger = logging.getLogger(__name__)


def _triple(text: str) -> tuple[float, float, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}") from exc
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
    return values  # type: ignore[return-value]


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm vehicle`` command line."""
    p = argparse.ArgumentParser(
        prog="swarm vehicle",
        description=(
            "One simulated PX4-like multicopter on MAVLink 2 / UDP, like one PX4 SITL instance. "
            "The vehicle sends "
            "first (heartbeats, telemetry) to the remote ports and answers whoever sends to it. "
            "See docs/vehicle.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ids = p.add_argument_group("identity and ports (PX4 SITL multi-instance convention)")
    ids.add_argument("--instance", type=int, default=0, help="instance number I (sets the default ports)")
    ids.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default: I + 1)")
    ids.add_argument("--bind-host", default="127.0.0.1", help="local address of both links")
    ids.add_argument("--remote-host", default="127.0.0.1", help="address the links send to first")
    ids.add_argument("--api-remote-port", type=_port, default=None, help="API/offboard link remote (default 14540+I)")
    ids.add_argument("--api-local-port", type=_port, default=None, help="API/offboard link local (default 14580+I)")
    ids.add_argument("--gcs-remote-port", type=_port, default=14550, help="GCS link remote port")
    ids.add_argument("--gcs-local-port", type=_port, default=None, help="GCS link local port (default 18570+I)")
    ids.add_argument("--no-gcs", action="store_true", help="do not open the GCS link")

    phy = p.add_argument_group("physics")
    phy.add_argument("--mass-kg", type=float, default=2.618, help="vehicle mass [kg]")
    phy.add_argument("--gravity", type=float, default=9.81, help="gravity [m/s^2]")
    phy.add_argument(
        "--profile",
        choices=tuple(PROFILES),
        default="ideal",
        help="response profile: ideal (instant attitude, true hover = MPC_THR_HOVER), px4 (PX4 SIH: identified "
        "attitude delay and lag, true hover thrust 2 %% below MPC_THR_HOVER, linear drag, fake ground, EKF noise) "
        "or ardupilot (speaks as ArduCopter; its delay and lag, angle boost by the actual tilt, hover-thrust "
        "learning); see docs/vehicle.md",
    )
    phy.add_argument(
        "--hover-thrust",
        type=float,
        default=None,
        help="initial MPC_THR_HOVER (unset: the profile's, 0.5 or ArduCopter's 0.39); F = m g u / u_hover with "
        "u_hover = MPC_THR_HOVER (ideal) or the profile's true hover thrust",
    )
    phy.add_argument("--init-ned", type=_triple, default=(0.0, 0.0, 0.0), help="initial position N,E,D [m]")
    phy.add_argument("--init-vel-ned", type=_triple, default=(0.0, 0.0, 0.0), help="initial velocity N,E,D [m/s]")
    phy.add_argument(
        "--home",
        type=_triple,
        default=(47.397742, 8.545594, 488.0),
        help="LAT,LON,ALT [deg, deg, m AMSL] of the local NED origin (PX4 SITL's default home)",
    )
    phy.add_argument(
        "--attitude-lag-s", type=float, default=None, help="attitude response time constant [s]; unset: the profile's"
    )
    phy.add_argument(
        "--attitude-delay-s", type=float, default=None, help="offboard setpoint delay [s]; unset: the profile's"
    )
    phy.add_argument(
        "--drag-per-s", type=float, default=None,
        help="linear drag per unit mass [1/s] (PX4 SIH: SIH_KDV / SIH_MASS); unset: the profile's (px4 1.0, else 0)",
    )
    phy.add_argument(
        "--estimator-noise-scale", type=float, default=1.0,
        help="multiplies the profile's estimator errors (px4: EKF-like coloured noise); 0 turns them off",
    )
    phy.add_argument(
        "--altitude-offset-m", type=float, default=0.0,
        help="reported altitude above the truth [m] (PX4's EKF read -0.68 to +0.85 m at rest); the truth stays",
    )
    phy.add_argument(
        "--ekf-gps-delay-s", type=float, default=None,
        help="position messages only this long after start [s] (unset: ardupilot 1.0, real ArduCopter SITL ~41; "
        "px4 0)",
    )
    phy.add_argument("--noise-std", type=float, default=0.0, help="position [m] / velocity [m/s] noise std")
    phy.add_argument("--seed", type=int, default=None, help="noise seed (default: random, logged)")
    phy.add_argument("--ground-down-m", type=float, default=0.0, help="NED down coordinate of the ground [m]")
    phy.add_argument("--no-ground", action="store_true", help="no ground (free fall is unbounded)")

    beh = p.add_argument_group("behaviour")
    beh.add_argument(
        "--failsafe",
        choices=("hold", "land"),
        default="hold",
        help="offboard-loss action (sets COM_OBL_RC_ACT: hold=5, land=4)",
    )
    beh.add_argument("--signing-key", type=Path, default=None, help="MAVLink 2 signing key file (32 bytes or 64 hex)")
    beh.add_argument("--lockstep", action="store_true", help="advance physics only by stamped SET_ATTITUDE_TARGETs")
    beh.add_argument(
        "--telemetry-rate-scale",
        type=float,
        default=1.0,
        help="multiply the default telemetry rates (not HEARTBEAT)",
    )
    beh.add_argument("--stats-file", type=Path, default=None, help="write counters and final state as JSON at exit")
    beh.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")
    return p


def build_node(args: argparse.Namespace) -> VehicleNode:
    """Build the autopilot and node from parsed arguments (raises ValueError on inconsistent values)."""
    instance = args.instance
    if not 0 <= instance <= 254:
        raise ValueError(f"--instance must be in 0..254, got {instance}")
    sysid = instance + 1 if args.sysid is None else args.sysid
    if not 1 <= sysid <= 255:
        raise ValueError(f"--sysid must be in 1..255, got {sysid}")
    if not (math.isfinite(args.telemetry_rate_scale) and args.telemetry_rate_scale > 0.0):
        raise ValueError("--telemetry-rate-scale must be > 0")
    if not (math.isfinite(args.noise_std) and args.noise_std >= 0.0):
        raise ValueError("--noise-std must be >= 0")
    if not (math.isfinite(args.altitude_offset_m) and abs(args.altitude_offset_m) <= 1000.0):
        raise ValueError("--altitude-offset-m must be within [-1000, 1000]")
    if not (math.isfinite(args.estimator_noise_scale) and 0.0 <= args.estimator_noise_scale <= 100.0):
        raise ValueError("--estimator-noise-scale must be in [0, 100]")
    if args.ekf_gps_delay_s is not None and not (
        math.isfinite(args.ekf_gps_delay_s) and 0.0 <= args.ekf_gps_delay_s <= 3600.0
    ):
        raise ValueError("--ekf-gps-delay-s must be in [0, 3600]")
    profile = PROFILES[args.profile]
    if args.drag_per_s is not None:
        profile = replace(profile, drag_per_s=args.drag_per_s)
    hover_param = profile.default_hover_thrust if args.hover_thrust is None else args.hover_thrust
    if args.attitude_lag_s is not None:
        profile = replace(profile, attitude_lag_s=args.attitude_lag_s)
    if args.attitude_delay_s is not None:
        profile = replace(profile, attitude_delay_s=args.attitude_delay_s)
    physics = PhysicsParams(
        mass_kg=args.mass_kg,
        gravity_mps2=args.gravity,
        hover_thrust=profile.true_hover_thrust(hover_param),
        attitude_lag_s=profile.attitude_lag_s,
        ground_down_m=None if args.no_ground else args.ground_down_m,
        drag_per_s=profile.drag_per_s,
        fake_ground=profile.fake_ground,
    )
    ardu = profile.dialect == Dialect.ARDUPILOT
    params = ParamStore(
        {
            "MPC_THR_HOVER": hover_param,
            "COM_OBL_RC_ACT": 5 if args.failsafe == "hold" else 4,
            "MAV_SYS_ID": sysid,
        },
        ARDUPILOT_PARAMS if ardu else PX4_PARAMS,
    )
    state = VehicleState.initial(args.init_ned, args.init_vel_ned, 0.0, physics)
    autopilot = Autopilot(physics, params, state, profile=profile)
    if ardu:
        autopilot.change_mode(COPTER_MODES[BOOT_MODE].flies_as, signal_ok=False)  # disarmed: always allowed
        autopilot.mode_number = BOOT_MODE
    noise = profile.estimator_noise
    if noise is not None and args.estimator_noise_scale != 1.0:
        noise = noise.scaled(args.estimator_noise_scale)
    logger.info(
        "response profile %s (speaks %s): setpoint delay %.3f s (thrust %.3f s), attitude lag %.3f s, true hover "
        "thrust %.4f (hover parameter %.4f), drag %.2f 1/s, estimator noise %s",
        profile.name,
        profile.dialect,
        profile.attitude_delay_s,
        profile.setpoint_thrust_delay_s,
        profile.attitude_lag_s,
        physics.hover_thrust,
        hover_param,
        physics.drag_per_s,
        "off" if noise is None or args.estimator_noise_scale == 0.0 else f"x{args.estimator_noise_scale:g}",
    )
    signing_key = load_signing_key(args.signing_key) if args.signing_key is not None else None
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    if args.noise_std > 0.0 or noise is not None:
        logger.info("measurement noise seed %d", seed)
    host, remote = args.bind_host, args.remote_host
    links = [
        LinkConfig(
            "api",
            (host, 14580 + instance if args.api_local_port is None else args.api_local_port),
            (remote, 14540 + instance if args.api_remote_port is None else args.api_remote_port),
            0,
        )
    ]
    if not args.no_gcs:
        links.append(
            LinkConfig(
                "gcs",
                (host, 18570 + instance if args.gcs_local_port is None else args.gcs_local_port),
                (remote, args.gcs_remote_port),
                1,
            )
        )
    lat, lon, alt = args.home
    config = NodeConfig(
        sysid=sysid,
        links=tuple(links),
        origin=GeoOrigin(lat, lon, alt),
        lockstep=args.lockstep,
        signing_key=signing_key,
        noise_std=args.noise_std,
        seed=seed,
        telemetry_rate_scale=args.telemetry_rate_scale,
        stats_file=args.stats_file,
        instance=instance,
        estimator_noise=None if args.estimator_noise_scale == 0.0 else noise,
        altitude_offset_m=args.altitude_offset_m,
        ekf_gps_delay_s=(1.0 if ardu else 0.0) if args.ekf_gps_delay_s is None else args.ekf_gps_delay_s,
    )
    return VehicleNode(config, autopilot)


def write_stats(node: VehicleNode, path: Path) -> None:
    """Write node.stats() as JSON, atomically (a reader never sees half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(node.stats(), indent=2, sort_keys=True))
    os.replace(tmp, path)


def run(node: VehicleNode) -> str:
    """Open the node, serve until SIGINT/SIGTERM, close it; returns why it stopped."""
    with node:
        signal_names = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}

        def on_signal(signum: int, _frame: object) -> None:
            node.request_stop(f"received {signal_names.get(signum, signum)}")

        previous = {sig: signal.signal(sig, on_signal) for sig in signal_names}
        previous_fd = signal.set_wakeup_fd(node.wakeup_fd())
        try:
            return node.run()
        finally:
            signal.set_wakeup_fd(previous_fd)
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``swarm vehicle`` / ``python -m sim.vehicle``; returns the process exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format=f"%(asctime)s vehicle[{args.instance}] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        node = build_node(args)
    except (ValueError, OSError) as exc:
        logger.error("cannot start: %s", exc)
        return 2
    try:
        reason = run(node)
    except OSError as exc:
        logger.error("cannot open the links: %s", exc)
        return 1
    counters = dict(sorted(node.counters.items()))
    logger.info("counters: %s", json.dumps(counters))
    if args.stats_file is not None:
        write_stats(node, args.stats_file)
    logger.info("stopped cleanly (%s)", reason)
    return 0

