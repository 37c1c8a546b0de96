"""The scenario's frozen dataclasses: followers, leader, graph, faults, timing and options.

A scenario carries everything a run needs: the followers (model of eq. 1, initial state, input bounds of
eq. 3, displacement Delta_i, gains c_xi_i, lambda_i, c_i, Q_i, R_i), the virtual leader (S_0, xi_0 of eq. 2), the
graph (edges (j, i) with nominal weights a_ij; pinning edges (0, i) with b_i), the link faults (eq. 4's
time-varying weights and network faults), timing (observer step h, MPC period delta, horizon T, duration),
the seed, runtime and vehicles. ``agents.scenario.parse`` builds them from TOML and checks every rule.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agents.kinds import Autopilot, Mode
from agents.models import FollowerModel, build_model

LEADER_ID = 0
VEHICLE_KINDS = ("sim", "plant", "external")
VEHICLE_PLACEMENTS = ("local", "initial_state")
"""``[vehicles] kind`` and `swarm up --vehicles`."""
VEHICLE_PROFILES = ("ideal", Autopilot.PX4, Autopilot.ARDUPILOT)
"""``[vehicles] profile``: the simulated vehicles' response (the vehicle's own ``--profile``)."""


@dataclass(frozen=True, eq=False)
class AgentSpec:
    """One follower i."""

    id: int
    """i, 1..M."""
    model_name: str
    """Prediction/truth model name (``ex1_follower1..3`` or ``uav``)."""
    model_params: Mapping[str, float]
    """Model parameters (UAV: mass_kg, gravity_mps2)."""
    initial_state: np.ndarray
    """x_i(0), (r*n,)."""
    input_lower: np.ndarray
    """Lower input bound (m,), the bound itself (eq. 3 writes it as -u_lower)."""
    input_upper: np.ndarray
    """Upper input bound (m,)."""
    displacement: np.ndarray
    """Delta_i (r*n,), the desired offset of x_i from xi_0."""
    leader_state_gain: float
    """c_xi_i of eq. (9)."""
    sliding_lambdas: np.ndarray
    """lambda_{i,0..r-2} of the sliding variable s_i (eq. 16b)."""
    control_gain: float
    """c_i of the Lyapunov constraint (16g)."""
    state_weight: np.ndarray
    """Q_i (n, n)."""
    input_weight: np.ndarray
    """R_i (m, m)."""
    initial_dynamics_gain: float
    """c_S_i(0) >= 1 (eq. 11)."""
    initial_displacement_gain: float
    """c_Delta_i(0) >= 1 (eq. 13)."""
    vehicle_url: str | None
    """MAVLink URL of a real/external vehicle, or None for the launcher's default vehicle."""

    def model(self) -> FollowerModel:
        """The prediction model of this follower."""
        return build_model(self.model_name, self.input_lower, self.input_upper, dict(self.model_params))


@dataclass(frozen=True)
class Edge:
    """A directed link j -> i with nominal weight a_ij (j = 0: the pinning edge (0, i) with b_i)."""

    source: int
    target: int
    weight: float

    @property
    def name(self) -> str:
        """'J-I', the spelling used by scenarios and ``swarm fault``."""
        return f"{self.source}-{self.target}"


def reached_from(edges: tuple[Edge, ...] | list[Edge], start: int) -> frozenset[int]:
    """The nodes a directed path of one or more ``edges`` leads to from ``start`` (``start`` only on a cycle)."""
    reached: set[int] = set()
    frontier = [start]
    while frontier:
        node = frontier.pop()
        for edge in edges:
            if edge.source == node and edge.target not in reached:
                reached.add(edge.target)
                frontier.append(edge.target)
    return frozenset(reached)


@dataclass(frozen=True)
class WeightFault:
    """A change of an edge's weight (eq. 4: a_ij^f = a_ij + theta_ij(t)), kept inside Assumption 2.

    kinds:
      ``sin_rand``: a^f = a + amplitude * sin(t) * rand(t), rand a seeded sample-and-hold signal in [0, 1]
      with hold time ``hold_s`` (the paper's examples);
      ``fading``: a^f = a * scale, scale in (0, 1];
      ``bias``: a^f = a + bias (bounded channel manipulation).
    """

    edge: str
    kind: str
    amplitude: float = 0.0
    hold_s: float = 0.1
    scale: float = 1.0
    bias: float = 0.0
    start_s: float = 0.0
    stop_s: float = math.inf

    def weight_range(self, nominal: float) -> tuple[float, float]:
        """(lowest, highest) weight this fault can produce on an edge of the given nominal weight."""
        if self.kind == "sin_rand":
            return nominal - abs(self.amplitude), nominal + abs(self.amplitude)
        if self.kind == "fading":
            return nominal * self.scale, nominal
        return min(nominal, nominal + self.bias), max(nominal, nominal + self.bias)


@dataclass(frozen=True)
class NetworkFault:
    """Radio-like faults on one edge or on all edges, active on [start_s, stop_s)."""

    edge: str
    """'J-I' or 'all'."""
    start_s: float = 0.0
    stop_s: float = math.inf
    drop: float = 0.0
    """Probability a message is lost."""
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    cut: bool = False
    """Outage: nothing passes while active."""


@dataclass(frozen=True)
class Timing:
    """Time steps (seconds)."""

    observer_step_s: float
    """h: the observer's integration step and the lockstep tick."""
    mpc_period_s: float
    """delta: the sampling period of the MPC (eq. 18: the input is held for delta)."""
    horizon_s: float
    """T: the prediction horizon of problem (16)."""
    duration_s: float
    """Length of a run."""

    @property
    def ticks_per_mpc(self) -> int:
        return round(self.mpc_period_s / self.observer_step_s)

    @property
    def moves(self) -> int:
        """Number of piecewise-constant input moves over the horizon, each lasting delta."""
        return round(self.horizon_s / self.mpc_period_s)


@dataclass(frozen=True)
class ObserverOptions:
    """How the observers of eqs. (9)-(15) are integrated and fed."""

    substeps: int = 1
    """Integration substeps per observer step h."""
    delay_compensation: bool = True
    """Propagate each neighbour's leader-state estimate over the message's age with exp(S_hat_i age), and
    with S_hat_i over the step, instead of holding it constant (beyond the paper; docs/architecture.md)."""
    adaptive_gains: bool = True
    """The paper's adaptive c_S, c_Delta (eqs. 12, 14); False keeps them at c_S0, c_Delta0 (fixed-gain observer)."""


@dataclass(frozen=True)
class InsiderOptions:
    """Insider detection and containment (beyond the paper, which assumes honest neighbours: docs/resilience.md,
    "Insiders"). Tolerances are in the units of the estimates they bound (state units, per entry)."""

    detect: bool = False
    """Check every in-neighbour's estimates against the scenario (``agents.insider``) and stop trusting a liar."""
    trimmed_neighbours: int = 0
    """F of the W-MSR trimming: per entry, up to F neighbour values above and F below the follower's own are left
    out of the local errors (8), (10), (13a). 0: none (the paper's sums); F > 0 needs 2F+1 in-neighbours each."""
    leader_state_tolerance: float = 1.0
    """Once settled, a neighbour's xi_hat_j may be this far (max entry) from the leader's trajectory."""
    dynamics_tolerance: float = 0.002
    """Once settled, a neighbour's S_hat_j may be this far (max entry) from S_0."""
    displacement_tolerance: float = 0.5
    """Once settled, a neighbour's Delta_hat_j may be this far (max entry) from its Delta_j."""
    settle_s: float = 30.0
    """By this run time (and this long after a neighbour restarts) every neighbour's estimates must be within their
    tolerances; until they settle (within half of it, or at this time) only the scenario's envelopes bound them."""


@dataclass(frozen=True)
class MpcOptions:
    """Solver and fallback settings of problem (16) and Lemma 1."""

    solver: str = "sqp"
    """'sqp' (CasADi sqpmethod + qpOASES, warm-started) or 'ipopt' (the reference)."""
    time_budget_s: float = 0.05
    """A solve slower than this is not applied; the fallback is."""
    max_iterations: int = 30
    fallback_switching_gain: float = 0.05
    """k_s of eq. (17d)."""
    fallback_saturation_lower: float = 0.5
    """The diagonal of chi_lower in eq. (17d) (eq. 17f: 0 < chi_lower <= chi <= I)."""
    substeps_per_move: int = 2
    """RK4 steps per move in the prediction model (16c); the cost integral uses Simpson's rule on them."""
    lyapunov: str = "hard"
    """(16g) 'hard' (the paper: Lemma 1's control where it is infeasible) or 'soft' (a slack with an exact L1
    penalty: the MPC still solves where (16g) cannot hold)."""
    # Tracking real autopilots, beyond the paper (agents/tracking.py; off for the paper's examples).
    bias_estimation: bool = False
    """Estimate a constant disturbance on the highest derivative from the follower's own measurements and give it
    to the MPC's prediction model and Lemma 1's control as known (offset-free control)."""
    bias_time_constant_s: float = 1.0
    """Low-pass time constant of that estimate [s]."""
    bias_limit_mps2: float = 1.0
    """Bound of each component of the estimate; a sample beyond it is not taken (m/s^2 for the UAV)."""
    attitude_delay_s: float = 0.0
    """Pure delay of the vehicle's setpoints, compensated: the MPC decides for t_k + delay [s]."""
    attitude_lag_s: float = 0.0
    """Time constant of the vehicle's attitude response, modelled where the state at t_k + delay is predicted [s]."""
    thrust_delay_s: float | None = None
    """Pure delay of the inputs that act directly (the UAV's thrust) where it differs from the attitude's
    (ArduCopter: its thrust acts at once) [s]; None: ``attitude_delay_s``, the whole setpoint acts at once."""
    input_reference: bool = False
    """Beyond the paper: the input cost of (16a) about the input that holds the reference trajectory,
    |u - u_ref|_R^2, instead of |u|_R^2 (``agents.mpc``). The paper's cost pulls every input toward zero, so a
    follower that needs a steady tilt to follow (against a drag, or the leader's acceleration) lags behind by
    what that pull is worth against Q: a steady offset that grows with the drag."""
    min_altitude_m: float | None = None
    """UAVs, beyond the paper: an altitude floor in the paper's frame (z up; e.g. the take-off height 0) that every
    decision keeps, MPC or fallback (``agents.control.altitude_guard``); None: off (the paper's examples)."""


ROUTINGS = ("proxy", "direct")
"""``[runtime] routing``: how the estimates travel (``Runtime.routing``)."""


@dataclass(frozen=True)
class Runtime:
    """How the distributed swarm runs."""

    mode: Mode = Mode.LOCKSTEP
    routing: str = "proxy"
    """How the estimates travel: 'proxy' (through the fault-injecting proxy) or 'direct' (followers subscribe to
    tx/<j>). Was ``links`` (read with a deprecation warning)."""
    listen: str = "tcp/127.0.0.1:7447"
    """Endpoint the embedded router (the proxy) listens on."""
    key_prefix: str = "swarm"


@dataclass(frozen=True)
class Vehicles:
    """Vehicles the followers fly (Example 2); Example 1's followers use in-process plants."""

    kind: str = "sim"
    """What `swarm up` flies UAV followers on: 'sim' (a `swarm vehicle` MAVLink process per follower), 'plant'
    (in-process truth models) or 'external' (vehicles at each agent's ``vehicle_url``: SITL or real)."""
    autopilot: Autopilot = Autopilot.PX4
    hover_thrust: float = 0.5
    """The autopilot's hover-thrust parameter the bridge expects (PX4 MPC_THR_HOVER, ArduPilot MOT_THST_HOVER):
    used if the vehicle does not answer the parameter read, and given to simulated vehicles as their parameter."""
    profile: str = "ideal"
    """Simulated vehicles' response (`swarm vehicle --profile`): 'ideal' (attitude at once, true hover thrust =
    the parameter: what the paper's examples assume), 'px4' or 'ardupilot' (the delays, lags and hover-thrust
    error identified from real SITL flights; docs/vehicle.md)."""
    attitude_lag_s: float | None = None
    """Overrides the profile's attitude time constant (None: the profile's)."""
    max_altitude_m: float | None = None
    """The bridge's safety envelope: the highest a vehicle may fly above where it armed before the link hands it
    to the autopilot's own hold (None: the link's default, 30 m)."""
    max_distance_m: float | None = None
    """... the farthest from where it armed, horizontally (None: the link's default, 100 m)."""
    max_tilt_deg: float | None = None
    """... the largest tilt (None: the link's default, 60 deg)."""
    origin: tuple[float, float, float] | None = None
    """External vehicles: the common frame's origin (latitude, longitude [deg], altitude AMSL [m]). Each follower's
    link reads its vehicle's EKF origin (GPS_GLOBAL_ORIGIN) and moves its positions into this frame, so vehicles
    with different local origins share one frame; None: every vehicle's local frame is taken as the common one
    (SITL instances with one home), or placed by ``placement``."""
    placement: str = "local"
    """Where each vehicle's local origin (where its estimator started: its power-on point) lies in the scenario
    frame, without ``origin``: 'local' (at the scenario's origin: every vehicle's local frame is the scenario's)
    or 'initial_state' (at its agent's initial position, horizontally: vehicles switched on where the scenario
    starts them, e.g. SITL instances that all boot at one home). The altitude is always the vehicle's own."""

    def local_origin_nwu_m(self, initial_state: np.ndarray) -> np.ndarray | None:
        """Where a vehicle whose agent starts at ``initial_state`` has its local origin in the scenario frame
        (NWU, m, (3,)), by ``placement``; None where it is not placed so (the scenario's origin, or ``origin``'s
        GPS frame)."""
        if self.placement != "initial_state":
            return None
        return np.array([float(initial_state[0]), float(initial_state[1]), 0.0])


@dataclass(frozen=True, eq=False)
class Scenario:
    """A whole run's specification."""

    name: str
    description: str
    seed: int
    timing: Timing
    leader_dynamics_matrix: np.ndarray
    """S_0 (r*n, r*n) of eq. (2)."""
    leader_initial_state: np.ndarray
    """xi_0(0) (r*n,)."""
    agents: tuple[AgentSpec, ...]
    edges: tuple[Edge, ...]
    """Directed edges between followers and pinning edges from the leader (source 0)."""
    weight_faults: tuple[WeightFault, ...] = ()
    network_faults: tuple[NetworkFault, ...] = ()
    observer: ObserverOptions = field(default_factory=ObserverOptions)
    insider: InsiderOptions = field(default_factory=InsiderOptions)
    mpc: MpcOptions = field(default_factory=MpcOptions)
    runtime: Runtime = field(default_factory=Runtime)
    vehicles: Vehicles = field(default_factory=Vehicles)
    source_path: str = ""

    @property
    def num_followers(self) -> int:
        return len(self.agents)

    def agent(self, agent_id: int) -> AgentSpec:
        return self.agents[agent_id - 1]

    def in_edges(self, agent_id: int) -> tuple[Edge, ...]:
        """Edges delivering to follower i, the pinning edge (if any) first, then by source id."""
        return tuple(sorted((e for e in self.edges if e.target == agent_id), key=lambda e: e.source))

    def edge(self, name: str) -> Edge:
        for e in self.edges:
            if e.name == name:
                return e
        raise KeyError(name)

