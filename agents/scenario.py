"""Scenario files (TOML) loaded into frozen, validated dataclasses.

A scenario carries everything a run needs: the followers (model of eq. 1, initial state, input bounds of
eq. 3, displacement Delta_i, gains c_xi_i, lambda_i, c_i, Q_i, R_i), the virtual leader (S_0, xi_0 of eq. 2), the
graph (edges (j, i) with nominal weights a_ij; pinning edges (0, i) with b_i), the link faults (eq. 4's
time-varying weights and network faults), timing (observer step h, MPC period delta, horizon T, duration),
the seed, runtime and vehicles. Every rule is checked at load; a broken rule raises ``ScenarioError`` naming
the offending key (dotted path, e.g. ``agents[2].input_lower``) and the rule, citing the paper's assumption
where one applies. Unknown keys are errors too: a typo must not silently fall back to a default.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.errors import ScenarioError
from agents.models import MODEL_NAMES, FollowerModel, UavTranslationalModel, build_model, model_dims

LEADER_ID = 0

# Resource limits, checked at load so that a scenario cannot ask for an unbounded run: each message names its limit.
MAX_FILE_BYTES = 1_000_000
MAX_MAGNITUDE = 1e9
"""Every number of a scenario lies within +-1e9 (1e300 initial states overflowed the math)."""
MAX_DURATION_S = 86_400.0
MAX_TICKS = 10_000_000
"""duration / h: the run's observer steps."""
MAX_MOVES = 50
"""T / delta: the MPC's moves (the NLP grows with them)."""
MAX_SUBSTEPS = 64
"""[observer] substeps and [mpc] substeps_per_move."""
MAX_FOLLOWERS = 200
MAX_STATE_DIM = 64
"""r n, the leader's state size (the observers carry (r n)^2 matrices)."""
VEHICLE_KINDS = ("sim", "plant", "external")
"""``[vehicles] kind`` and `swarm up --vehicles`."""
VEHICLE_PROFILES = ("ideal", "px4", "ardupilot")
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


@dataclass(frozen=True)
class Runtime:
    """How the distributed swarm runs."""

    mode: str = "lockstep"
    links: str = "proxy"
    """'proxy' (through the fault-injecting router) or 'direct' (followers subscribe to tx/<j>)."""
    listen: str = "tcp/127.0.0.1:7447"
    """Endpoint the embedded router (the proxy) listens on."""
    key_prefix: str = "swarm"


@dataclass(frozen=True)
class Vehicles:
    """Vehicles the followers fly (Example 2); Example 1's followers use in-process plants."""

    kind: str = "sim"
    """What `swarm up` flies UAV followers on: 'sim' (a `swarm vehicle` MAVLink process per follower), 'plant'
    (in-process truth models) or 'external' (vehicles at each agent's ``vehicle_url``: SITL or real)."""
    autopilot: str = "px4"
    hover_thrust: float = 0.5
    """The autopilot's hover-thrust parameter the bridge expects (PX4 MPC_THR_HOVER, ArduPilot MOT_THST_HOVER):
    used if the vehicle does not answer the parameter read, and given to simulated vehicles as their parameter."""
    profile: str = "ideal"
    """Simulated vehicles' response (`swarm vehicle --profile`): 'ideal' (attitude at once, true hover thrust =
    the parameter: what the paper's examples assume), 'px4' or 'ardupilot' (the delays, lags and hover-thrust
    error identified from real SITL flights; docs/vehicle.md)."""
    attitude_lag_s: float | None = None
    """Overrides the profile's attitude time constant (None: the profile's)."""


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


# --------------------------------------------------------------------------------------------------------
# Loading


class _Table:
    """A TOML table that remembers which keys were read, so unknown keys can be reported."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(path, "must be a table")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise ScenarioError(self.key(name), "missing required key")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = ..., *, positive: bool = False, minimum: float | None = None) -> float:
        value = self.raw(name, default)
        value = _finite(value, self.key(name))
        if positive and value <= 0.0:
            raise ScenarioError(self.key(name), f"must be positive, got {value}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.key(name), f"must be >= {minimum}, got {value}")
        return value

    def probability(self, name: str) -> float:
        value = self.number(name, 0.0)
        if not 0.0 <= value <= 1.0:
            raise ScenarioError(self.key(name), f"is a probability: must lie in [0, 1], got {value}")
        return value

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(self.key(name), f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.key(name), f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise ScenarioError(self.key(name), f"must be <= {maximum} (a resource limit), got {value}")
        return value

    def string(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise ScenarioError(self.key(name), f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ScenarioError(self.key(name), f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise ScenarioError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def vector(self, name: str, length: int, default: Any = ...) -> np.ndarray:
        value = self.raw(name, default)
        return _vector(value, length, self.key(name))

    def table(self, name: str, default: Any = ...) -> _Table:
        value = self.raw(name, default)
        return _Table(value, self.key(name))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(self.key(unknown[0]), "unknown key (check the spelling; see docs/scenarios.md)")


def _finite(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f"must be a number, got {value!r}")
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:
        raise ScenarioError(key, f"must lie within +-{MAX_MAGNITUDE:g}, got {value}")
    if not math.isfinite(float(value)):
        raise ScenarioError(key, f"must be a finite number, got {value!r}")
    if abs(float(value)) > MAX_MAGNITUDE:
        raise ScenarioError(key, f"must lie within +-{MAX_MAGNITUDE:g}, got {value!r}")
    return float(value)


def _vector(value: Any, length: int, key: str) -> np.ndarray:
    if not isinstance(value, list):
        raise ScenarioError(key, f"must be a list of {length} numbers, got {value!r}")
    if len(value) != length:
        raise ScenarioError(key, f"wrong dimension: expected {length} numbers, got {len(value)}")
    return np.array([_finite(v, f"{key}[{k}]") for k, v in enumerate(value)])


def _matrix(value: Any, rows: int, key: str, *, allow_diagonal: bool) -> np.ndarray:
    """A rows x rows matrix, or (if allowed) its diagonal as a list of rows numbers, or a scalar when rows = 1."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and rows == 1:
        return np.array([[_finite(value, key)]])
    if not isinstance(value, list) or not value:
        raise ScenarioError(key, f"must be a {rows}x{rows} matrix (list of rows) or its diagonal")
    if all(not isinstance(v, list) for v in value):
        if not allow_diagonal:
            raise ScenarioError(key, f"must be a {rows}x{rows} matrix (list of rows)")
        return np.diag(_vector(value, rows, key))
    if len(value) != rows:
        raise ScenarioError(key, f"wrong dimension: expected {rows} rows, got {len(value)}")
    return np.array([_vector(row, rows, f"{key}[{k}]") for k, row in enumerate(value)])


def _parse_edge_name(text: Any, key: str) -> tuple[int, int]:
    if not isinstance(text, str) or text.count("-") != 1:
        raise ScenarioError(key, f"an edge is spelled 'J-I' (the link from J to I, 0 = leader), got {text!r}")
    left, right = text.split("-")
    if not (left.isdigit() and right.isdigit()):
        raise ScenarioError(key, f"an edge is spelled 'J-I' with integer ids, got {text!r}")
    return int(left), int(right)


AGENT_KEYS = (
    "model", "model_params", "initial_state", "input_lower", "input_upper", "displacement", "c_xi", "lambda",
    "c", "Q", "R", "c_S0", "c_Delta0", "vehicle_url",
)


BUILTIN_SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
"""The scenarios shipped inside the package (the paper's examples, the field template); ``deploy/scenarios/``
links to them, so the copy a user edits and the one ``swarm reproduce ex2`` runs are the same file."""


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (``ex1``, ``ex2``, ...)."""
    return sorted(p.stem for p in BUILTIN_SCENARIO_DIR.glob("*.toml"))


def resolve_scenario(name_or_path: str | Path) -> Path:
    """A scenario file from a built-in name (``ex1``, ``ex2``, ...) or a path; raises ``ScenarioError`` if neither.

    A path wins over a name (``./ex2.toml`` is the user's file); a bare name without a file of that name is looked
    up among the built-in scenarios.
    """
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    named = BUILTIN_SCENARIO_DIR / f"{name_or_path}.toml"
    if not named.is_file():
        raise ScenarioError("<file>", f"no scenario named {str(name_or_path)!r} (built-in: "
                                      f"{', '.join(builtin_scenarios())}; or give a path to a .toml file)")
    return named


def load_scenario(source: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ``ScenarioError`` naming the key and the rule."""
    path = Path(source)
    try:
        if not path.exists():
            raise ScenarioError("<file>", f"scenario file {path} does not exist")
        if not path.is_file():  # a directory, or a FIFO that would block the read for ever
            raise ScenarioError("<file>", f"{path} is not a regular file")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError("<file>", f"{path} is larger than {MAX_FILE_BYTES} bytes (a resource limit)")
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError("<file>", f"{path} is not UTF-8 text (TOML must be): {exc.reason} at byte "
                                      f"{exc.start}") from None
    except OSError as exc:
        raise ScenarioError("<file>", f"{path} cannot be read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<file>", f"{path} is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError("<file>", f"{path} nests too deeply") from None
    return parse_scenario(data, source_path=str(path))


def parse_scenario(data: dict[str, Any], source_path: str = "") -> Scenario:
    """Validate an already-parsed TOML document (see ``load_scenario``)."""
    root = _Table(data, "")
    name = root.string("name")
    description = root.string("description", "")
    seed = root.integer("seed", 0, minimum=0, maximum=2**63 - 1)

    timing = _parse_timing(root.table("timing"))

    leader_table = root.table("leader")
    xi0_raw = leader_table.raw("initial_state")
    if not isinstance(xi0_raw, list) or not xi0_raw:
        raise ScenarioError(leader_table.key("initial_state"), "must be a non-empty list of numbers")
    state_dim = len(xi0_raw)
    if state_dim > MAX_STATE_DIM:
        raise ScenarioError(leader_table.key("initial_state"), f"has {state_dim} entries: at most {MAX_STATE_DIM} "
                                                               f"(a resource limit)")
    leader_initial_state = leader_table.vector("initial_state", state_dim)
    leader_dynamics_matrix = _matrix(
        leader_table.raw("dynamics_matrix"), state_dim, leader_table.key("dynamics_matrix"), allow_diagonal=False
    )
    leader_table.finish()

    defaults = root.table("agent_defaults", {})
    agents_raw = root.raw("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ScenarioError("agents", "must be a non-empty array of tables ([[agents]])")
    if len(agents_raw) > MAX_FOLLOWERS:
        raise ScenarioError("agents", f"has {len(agents_raw)} followers: at most {MAX_FOLLOWERS} (a resource limit: "
                                      f"one process each)")
    agents = tuple(
        _parse_agent(raw, k + 1, defaults, state_dim) for k, raw in enumerate(agents_raw)
    )
    for key in defaults.data:
        if key not in AGENT_KEYS:
            raise ScenarioError(defaults.key(key), "unknown key (check the spelling)")
    defaults.used.update(defaults.data)

    edges = _parse_graph(root.table("graph"), len(agents))
    faults_table = root.table("faults", {})
    weight_faults = _parse_weight_faults(faults_table, edges)
    network_faults = _parse_network_faults(faults_table, edges)
    faults_table.finish()

    observer = _parse_observer(root.table("observer", {}))
    mpc = _parse_mpc(root.table("mpc", {}))
    runtime = _parse_runtime(root.table("runtime", {}))
    vehicles = _parse_vehicles(root.table("vehicles", {}))
    root.finish()

    return Scenario(
        name=name, description=description, seed=seed, timing=timing,
        leader_dynamics_matrix=leader_dynamics_matrix, leader_initial_state=leader_initial_state,
        agents=agents, edges=edges, weight_faults=weight_faults, network_faults=network_faults,
        observer=observer, mpc=mpc, runtime=runtime, vehicles=vehicles, source_path=source_path,
    )


def _parse_timing(t: _Table) -> Timing:
    h = t.number("observer_step_s", positive=True)
    delta = t.number("mpc_period_s", positive=True)
    horizon = t.number("horizon_s", positive=True)
    duration = t.number("duration_s", positive=True)
    t.finish()
    if duration > MAX_DURATION_S:
        raise ScenarioError(t.key("duration_s"), f"must be <= {MAX_DURATION_S:g} s (a resource limit)")
    if duration / h > MAX_TICKS:
        raise ScenarioError(t.key("observer_step_s"), f"gives {duration / h:.3g} steps over duration_s: at most "
                                                      f"{MAX_TICKS} (a resource limit)")
    if horizon / delta > MAX_MOVES + 1e-9:
        raise ScenarioError(t.key("horizon_s"), f"gives {horizon / delta:.3g} moves of mpc_period_s: at most "
                                                f"{MAX_MOVES} (a resource limit)")
    if abs(delta / h - round(delta / h)) > 1e-9 or round(delta / h) < 1:
        raise ScenarioError(t.key("mpc_period_s"), f"must be a whole multiple of observer_step_s ({h})")
    if abs(horizon / delta - round(horizon / delta)) > 1e-9 or round(horizon / delta) < 2:
        raise ScenarioError(
            t.key("horizon_s"), f"must be a whole multiple (>= 2) of mpc_period_s ({delta}): delta < T (Sec. III-B)"
        )
    return Timing(h, delta, horizon, duration)


def _merged(raw: Any, index: int, defaults: _Table) -> _Table:
    path = f"agents[{index}]"
    if not isinstance(raw, dict):
        raise ScenarioError(path, "must be a table")
    merged = dict(defaults.data)
    merged.update(raw)
    return _Table(merged, path)


def _parse_agent(raw: Any, index: int, defaults: _Table, state_dim: int) -> AgentSpec:
    a = _merged(raw, index, defaults)
    agent_id = a.integer("id") if "id" in a.data else index
    if agent_id != index:
        raise ScenarioError(a.key("id"), f"followers are numbered 1..M in order: expected {index}, got {agent_id}")
    model_name = a.string("model", choices=MODEL_NAMES)
    r, n, m = model_dims(model_name)
    if r * n != state_dim:
        raise ScenarioError(
            a.key("model"),
            f"wrong dimension: model {model_name} has r*n = {r * n} states but leader.initial_state has {state_dim}",
        )
    params_table = a.table("model_params", {})
    params = {k: params_table.number(k, positive=True) for k in list(params_table.data)}
    if model_name == "uav":
        for k in params:
            if k not in ("mass_kg", "gravity_mps2"):
                raise ScenarioError(params_table.key(k), "unknown key; the UAV model takes mass_kg, gravity_mps2")
        # Example 2's values unless given: one place (the model's defaults) for every reader of the spec.
        params = {"mass_kg": UavTranslationalModel.mass_kg, "gravity_mps2": UavTranslationalModel.gravity_mps2,
                  **params}
    elif params:
        raise ScenarioError(params_table.key(next(iter(params))), f"model {model_name} takes no parameters")
    lower = a.vector("input_lower", m)
    upper = a.vector("input_upper", m)
    for j in range(m):
        if lower[j] >= upper[j]:
            raise ScenarioError(
                a.key("input_lower"),
                f"lower bound above upper: input_lower[{j}] = {lower[j]} >= input_upper[{j}] = {upper[j]}",
            )
        if not lower[j] < 0.0 < upper[j]:
            raise ScenarioError(
                a.key("input_lower"),
                f"eq. (3) needs 0 strictly inside the input box (u_lower, u_upper in R^n+);"
                f" input {j} is [{lower[j]}, {upper[j]}]",
            )
    displacement = a.vector("displacement", state_dim)
    if np.any(displacement[n:] != 0.0):
        raise ScenarioError(
            a.key("displacement"),
            "Assumption 4: the displacement's derivative segments must be zero (constant formation offsets)",
        )
    lambdas = a.vector("lambda", r - 1)
    if np.any(lambdas <= 0.0) or not _hurwitz(lambdas):
        raise ScenarioError(a.key("lambda"), "the sliding surface s = sum lambda_l e_{l+1} + e_r must be Hurwitz")
    q_weight = _matrix(a.raw("Q"), n, a.key("Q"), allow_diagonal=True)
    r_weight = _matrix(a.raw("R"), m, a.key("R"), allow_diagonal=True)
    if not np.allclose(q_weight, q_weight.T) or np.min(np.linalg.eigvalsh(q_weight)) < 0.0:
        raise ScenarioError(a.key("Q"), "must be symmetric positive semidefinite")
    if not np.allclose(r_weight, r_weight.T) or np.min(np.linalg.eigvalsh(r_weight)) <= 0.0:
        raise ScenarioError(a.key("R"), "must be symmetric positive definite")
    initial_state = a.vector("initial_state", state_dim)
    spec = AgentSpec(
        id=agent_id, model_name=model_name, model_params=params, initial_state=initial_state,
        input_lower=lower, input_upper=upper, displacement=displacement,
        leader_state_gain=a.number("c_xi", positive=True), sliding_lambdas=lambdas,
        control_gain=a.number("c", positive=True), state_weight=q_weight, input_weight=r_weight,
        initial_dynamics_gain=_gain(a, "c_S0"), initial_displacement_gain=_gain(a, "c_Delta0"),
        vehicle_url=a.string("vehicle_url", None) if a.has("vehicle_url") else None,
    )
    a.used.update(k for k in defaults.data)  # defaults not overridden are consumed by this agent
    a.finish()
    return spec


def _gain(a: _Table, name: str) -> float:
    value = a.number(name, 1.0)
    if value < 1.0:
        raise ScenarioError(a.key(name), f"the adaptive gains start at c(0) >= 1 (eqs. 11, 13), got {value}")
    return value


def _hurwitz(lambdas: np.ndarray) -> bool:
    # s = lambda_0 e + lambda_1 e' + ... + e^{(r-1)}: characteristic polynomial p^{r-1} + ... + lambda_0.
    coefficients = np.concatenate([[1.0], lambdas[::-1]])
    return bool(np.all(np.real(np.roots(coefficients)) < 0.0)) if len(lambdas) else True


def _parse_graph(g: _Table, num_followers: int) -> tuple[Edge, ...]:
    edges: list[Edge] = []
    seen: set[tuple[int, int]] = set()
    for list_name, pinning in (("edges", False), ("pinning", True)):
        raw_list = g.raw(list_name)
        if not isinstance(raw_list, list):
            raise ScenarioError(g.key(list_name), "must be an array of tables")
        for k, raw in enumerate(raw_list):
            e = _Table(raw, f"{g.key(list_name)}[{k}]")
            target = e.integer("to")
            source = LEADER_ID if pinning else e.integer("from")
            weight = e.number("weight")
            e.finish()
            if not 1 <= target <= num_followers:
                raise ScenarioError(e.key("to"), f"no follower {target} (followers are 1..{num_followers})")
            if not pinning and not 1 <= source <= num_followers:
                raise ScenarioError(e.key("from"), f"no follower {source} (followers are 1..{num_followers})")
            if source == target:
                raise ScenarioError(e.key("from"), "self loops are not edges of the graph (i != j)")
            if (source, target) in seen:
                raise ScenarioError(e.path, f"duplicate edge {source}-{target}")
            if weight <= 0.0:
                raise ScenarioError(
                    e.key("weight"),
                    f"nominal weights must be positive (a_ij > 0 for (j, i) in E, b_i > 0 when pinned), got {weight}",
                )
            seen.add((source, target))
            edges.append(Edge(source, target, weight))
    g.finish()
    # Assumption 3 (via Lemma in Sec. II-C): the leader has a directed path to every follower.
    reached, frontier = {LEADER_ID}, [LEADER_ID]
    while frontier:
        node = frontier.pop()
        for edge in edges:
            if edge.source == node and edge.target not in reached:
                reached.add(edge.target)
                frontier.append(edge.target)
    missing = sorted(set(range(1, num_followers + 1)) - reached)
    if missing:
        raise ScenarioError(
            g.key("edges"),
            f"Assumption 3: the leader must reach every follower through the graph; unreachable: {missing}",
        )
    return tuple(edges)


def _edge_ref(text: Any, key: str, edges: tuple[Edge, ...], allow_all: bool) -> str:
    if allow_all and text == "all":
        return "all"
    source, target = _parse_edge_name(text, key)
    if not any(e.source == source and e.target == target for e in edges):
        raise ScenarioError(key, f"no edge {source}-{target} in the graph")
    return f"{source}-{target}"


def _parse_weight_faults(faults: _Table, edges: tuple[Edge, ...]) -> tuple[WeightFault, ...]:
    result = []
    raw_list = faults.raw("weights", [])
    if not isinstance(raw_list, list):
        raise ScenarioError(faults.key("weights"), "must be an array of tables ([[faults.weights]])")
    for k, raw in enumerate(raw_list):
        f = _Table(raw, f"{faults.key('weights')}[{k}]")
        edge_name = _edge_ref(f.raw("edge"), f.key("edge"), edges, allow_all=True)
        kind = f.string("kind", choices=("sin_rand", "fading", "bias"))
        fault = WeightFault(
            edge=edge_name, kind=kind,
            amplitude=f.number("amplitude", 0.0), hold_s=f.number("hold_s", 0.1, positive=True),
            scale=f.number("scale", 1.0), bias=f.number("bias", 0.0),
            start_s=f.number("start_s", 0.0, minimum=0.0), stop_s=_stop(f),
        )
        f.finish()
        if kind == "fading" and not 0.0 < fault.scale <= 1.0:
            raise ScenarioError(f.key("scale"), f"a fading scale lies in (0, 1], got {fault.scale}")
        targets = [e for e in edges if edge_name in ("all", e.name)]
        for e in targets:
            low, _ = fault.weight_range(e.weight)
            if low <= 0.0:
                raise ScenarioError(
                    f.path,
                    f"Assumption 2: the faulty weight of edge {e.name} could reach {low:g} <= 0 (its sign must stay"
                    " that of the nominal weight; an outage is a network fault: use cut or drop)",
                )
        result.append(fault)
    return tuple(result)


def _stop(f: _Table) -> float:
    if not f.has("stop_s"):
        return math.inf
    stop = f.number("stop_s", minimum=0.0)
    start = float(f.data.get("start_s", 0.0))
    if stop <= start:
        raise ScenarioError(f.key("stop_s"), f"must be after start_s ({start})")
    return stop


def _parse_network_faults(faults: _Table, edges: tuple[Edge, ...]) -> tuple[NetworkFault, ...]:
    result = []
    raw_list = faults.raw("network", [])
    if not isinstance(raw_list, list):
        raise ScenarioError(faults.key("network"), "must be an array of tables ([[faults.network]])")
    for k, raw in enumerate(raw_list):
        f = _Table(raw, f"{faults.key('network')}[{k}]")
        fault = NetworkFault(
            edge=_edge_ref(f.raw("edge"), f.key("edge"), edges, allow_all=True),
            start_s=f.number("start_s", 0.0, minimum=0.0), stop_s=_stop(f),
            drop=f.probability("drop"), delay_ms=f.number("delay_ms", 0.0, minimum=0.0),
            jitter_ms=f.number("jitter_ms", 0.0, minimum=0.0), duplicate=f.probability("duplicate"),
            reorder=f.probability("reorder"), corrupt=f.probability("corrupt"), cut=f.boolean("cut", False),
        )
        f.finish()
        result.append(fault)
    return tuple(result)


def _parse_observer(o: _Table) -> ObserverOptions:
    substeps = o.integer("substeps", ObserverOptions.substeps, minimum=1, maximum=MAX_SUBSTEPS)
    options = ObserverOptions(
        substeps=substeps, delay_compensation=o.boolean("delay_compensation", ObserverOptions.delay_compensation),
        adaptive_gains=o.boolean("adaptive_gains", ObserverOptions.adaptive_gains),
    )
    o.finish()
    return options


def _parse_mpc(m: _Table) -> MpcOptions:
    options = MpcOptions(
        solver=m.string("solver", MpcOptions.solver, choices=("sqp", "ipopt")),
        time_budget_s=m.number("time_budget_s", MpcOptions.time_budget_s, positive=True),
        max_iterations=m.integer("max_iterations", MpcOptions.max_iterations, minimum=1, maximum=10_000),
        fallback_switching_gain=m.number("fallback_switching_gain", MpcOptions.fallback_switching_gain, minimum=0.0),
        fallback_saturation_lower=m.number("fallback_saturation_lower", MpcOptions.fallback_saturation_lower,
                                           positive=True),
        substeps_per_move=m.integer("substeps_per_move", MpcOptions.substeps_per_move, minimum=1,
                                    maximum=MAX_SUBSTEPS),
        lyapunov=m.string("lyapunov", MpcOptions.lyapunov, choices=("hard", "soft")),
        bias_estimation=m.boolean("bias_estimation", MpcOptions.bias_estimation),
        bias_time_constant_s=m.number("bias_time_constant_s", MpcOptions.bias_time_constant_s, positive=True),
        bias_limit_mps2=m.number("bias_limit_mps2", MpcOptions.bias_limit_mps2, minimum=0.0),
        attitude_delay_s=m.number("attitude_delay_s", MpcOptions.attitude_delay_s, minimum=0.0),
        attitude_lag_s=m.number("attitude_lag_s", MpcOptions.attitude_lag_s, minimum=0.0),
    )
    if options.fallback_saturation_lower > 1.0:
        raise ScenarioError(m.key("fallback_saturation_lower"), "eq. (17f): 0 < chi_lower <= I")
    if options.substeps_per_move < 1:
        raise ScenarioError(m.key("substeps_per_move"), "must be >= 1")
    m.finish()
    return options


def _parse_runtime(r: _Table) -> Runtime:
    runtime = Runtime(
        mode=r.string("mode", Runtime.mode, choices=("lockstep", "realtime")),
        links=r.string("links", Runtime.links, choices=("proxy", "direct")),
        listen=r.string("listen", Runtime.listen),
        key_prefix=r.string("key_prefix", Runtime.key_prefix),
    )
    r.finish()
    return runtime


def _parse_vehicles(v: _Table) -> Vehicles:
    vehicles = Vehicles(
        kind=v.string("kind", Vehicles.kind, choices=VEHICLE_KINDS),
        autopilot=v.string("autopilot", Vehicles.autopilot, choices=("px4", "ardupilot")),
        hover_thrust=v.number("hover_thrust", Vehicles.hover_thrust, positive=True),
        profile=v.string("profile", Vehicles.profile, choices=VEHICLE_PROFILES),
        attitude_lag_s=v.number("attitude_lag_s", minimum=0.0) if v.has("attitude_lag_s") else None,
    )
    v.finish()
    if vehicles.hover_thrust >= 1.0:
        raise ScenarioError(v.key("hover_thrust"), "normalized hover thrust must lie in (0, 1)")
    return vehicles
