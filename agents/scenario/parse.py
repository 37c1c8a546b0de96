"""Validation of a parsed TOML document into a ``Scenario``: every rule checked, errors naming the key.

A broken rule raises ``ScenarioError`` naming the offending key (dotted path, e.g. ``agents[2].input_lower``) and
the rule, citing the paper's assumption where one applies. Unknown keys are errors too: a typo must not silently
fall back to a default.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agents.errors import ScenarioError
from agents.kinds import Autopilot, Mode
from agents.models import MODEL_NAMES, UavTranslationalModel, model_dims
from agents.scenario.limits import (
    MAX_DURATION_S,
    MAX_FOLLOWERS,
    MAX_MOVES,
    MAX_STATE_DIM,
    MAX_SUBSTEPS,
    MAX_TICKS,
)
from agents.scenario.model import (
    LEADER_ID,
    ROUTINGS,
    VEHICLE_KINDS,
    VEHICLE_PLACEMENTS,
    VEHICLE_PROFILES,
    AgentSpec,
    Edge,
    InsiderOptions,
    MpcOptions,
    NetworkFault,
    ObserverOptions,
    Runtime,
    Scenario,
    Timing,
    Vehicles,
    WeightFault,
    reached_from,
)
from agents.scenario.table import _matrix, _parse_edge_name, _Table

AGENT_KEYS = (
    "model", "model_params", "initial_state", "input_lower", "input_upper", "displacement", "c_xi", "lambda",
    "c", "Q", "R", "c_S0", "c_Delta0", "vehicle_url",
)

UAV_MODEL_PARAMS = ("mass_kg", "gravity_mps2", "linear_drag_per_s")
"""The UAV model's ``model_params`` keys."""
MAX_LINEAR_DRAG_PER_S = 10.0
"""Largest linear drag coefficient accepted [1/s] (PX4 SIH's default is 1)."""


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
    insider = _parse_insider(root.table("insider", {}), edges, len(agents))
    mpc = _parse_mpc(root.table("mpc", {}))
    runtime = _parse_runtime(root.table("runtime", {}))
    vehicles = _parse_vehicles(root.table("vehicles", {}))
    root.finish()

    return Scenario(
        name=name, description=description, seed=seed, timing=timing,
        leader_dynamics_matrix=leader_dynamics_matrix, leader_initial_state=leader_initial_state,
        agents=agents, edges=edges, weight_faults=weight_faults, network_faults=network_faults,
        observer=observer, insider=insider, mpc=mpc, runtime=runtime, vehicles=vehicles, source_path=source_path,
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
    if model_name == "uav":
        for k in params_table.data:
            if k not in UAV_MODEL_PARAMS:
                raise ScenarioError(params_table.key(k),
                                    f"unknown key; the UAV model takes {', '.join(UAV_MODEL_PARAMS)}")
        params = {k: params_table.number(k, positive=True)
                  for k in ("mass_kg", "gravity_mps2") if k in params_table.data}
        if "linear_drag_per_s" in params_table.data:
            drag = params_table.number("linear_drag_per_s", minimum=0.0)
            if drag > MAX_LINEAR_DRAG_PER_S:
                raise ScenarioError(params_table.key("linear_drag_per_s"),
                                    f"must be <= {MAX_LINEAR_DRAG_PER_S:g} 1/s (a drag time constant under "
                                    f"{1 / MAX_LINEAR_DRAG_PER_S:g} s is not a multirotor), got {drag}")
            params["linear_drag_per_s"] = drag
        # Example 2's values unless given: one place (the model's defaults) for every reader of the spec.
        params = {"mass_kg": UavTranslationalModel.mass_kg, "gravity_mps2": UavTranslationalModel.gravity_mps2,
                  **params}
    elif params_table.data:
        raise ScenarioError(params_table.key(next(iter(params_table.data))), f"model {model_name} takes no parameters")
    else:
        params = {}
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
    missing = sorted(set(range(1, num_followers + 1)) - reached_from(edges, LEADER_ID))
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


def _parse_insider(t: _Table, edges: tuple[Edge, ...], num_followers: int) -> InsiderOptions:
    """[insider]: the detection's tolerances and the trimming's F, with the graph redundancy F needs."""
    d = InsiderOptions()
    options = InsiderOptions(
        detect=t.boolean("detect", d.detect),
        trimmed_neighbours=t.integer("trimmed_neighbours", d.trimmed_neighbours, minimum=0, maximum=num_followers),
        leader_state_tolerance=t.number("leader_state_tolerance", d.leader_state_tolerance, positive=True),
        dynamics_tolerance=t.number("dynamics_tolerance", d.dynamics_tolerance, positive=True),
        displacement_tolerance=t.number("displacement_tolerance", d.displacement_tolerance, positive=True),
        settle_s=t.number("settle_s", d.settle_s, positive=True),
    )
    t.finish()
    f = options.trimmed_neighbours
    if f > 0:
        # W-MSR leaves out up to 2F values per entry: with fewer than 2F+1 in-neighbours nothing may remain.
        for i in range(1, num_followers + 1):
            count = sum(1 for e in edges if e.target == i)
            if count < 2 * f + 1:
                raise ScenarioError(t.key("trimmed_neighbours"),
                                    f"W-MSR trimming of F = {f} needs at least 2F+1 = {2 * f + 1} in-neighbours per "
                                    f"follower; follower {i} has {count} (a graph without that redundancy can only "
                                    f"detect and hold: trimmed_neighbours = 0)")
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
        thrust_delay_s=m.number("thrust_delay_s", 0.0, minimum=0.0) if m.has("thrust_delay_s") else None,
        input_reference=m.boolean("input_reference", MpcOptions.input_reference),
        min_altitude_m=m.number("min_altitude_m") if m.has("min_altitude_m") else None,
    )
    if options.fallback_saturation_lower > 1.0:
        raise ScenarioError(m.key("fallback_saturation_lower"), "eq. (17f): 0 < chi_lower <= I")
    if options.substeps_per_move < 1:
        raise ScenarioError(m.key("substeps_per_move"), "must be >= 1")
    m.finish()
    return options


def _parse_runtime(r: _Table) -> Runtime:
    r.renamed("links", "routing")  # "link" is a MAVLink link, and the paper's graph edge
    runtime = Runtime(
        mode=Mode(r.string("mode", Runtime.mode, choices=tuple(Mode))),
        routing=r.string("routing", Runtime.routing, choices=ROUTINGS),
        listen=r.string("listen", Runtime.listen),
        key_prefix=r.string("key_prefix", Runtime.key_prefix),
    )
    r.finish()
    return runtime


def _origin(v: _Table) -> tuple[float, float, float]:
    lat, lon, alt = (float(x) for x in v.vector("origin", 3))
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
        raise ScenarioError(v.key("origin"), f"[latitude, longitude, altitude] in degrees and metres: latitude in "
                                             f"(-90, 90) and longitude in [-180, 180], got [{lat}, {lon}, {alt}]")
    if not -1000.0 <= alt <= 10000.0:
        raise ScenarioError(v.key("origin"), f"altitude AMSL must lie in [-1000, 10000] m, got {alt}")
    return lat, lon, alt


def _parse_vehicles(v: _Table) -> Vehicles:
    vehicles = Vehicles(
        kind=v.string("kind", Vehicles.kind, choices=VEHICLE_KINDS),
        autopilot=Autopilot(v.string("autopilot", Vehicles.autopilot, choices=tuple(Autopilot))),
        hover_thrust=v.number("hover_thrust", Vehicles.hover_thrust, positive=True),
        profile=v.string("profile", Vehicles.profile, choices=VEHICLE_PROFILES),
        attitude_lag_s=v.number("attitude_lag_s", minimum=0.0) if v.has("attitude_lag_s") else None,
        max_altitude_m=v.number("max_altitude_m", positive=True) if v.has("max_altitude_m") else None,
        max_distance_m=v.number("max_distance_m", positive=True) if v.has("max_distance_m") else None,
        max_tilt_deg=v.number("max_tilt_deg", positive=True) if v.has("max_tilt_deg") else None,
        origin=_origin(v) if v.has("origin") else None,
        placement=v.string("placement", Vehicles.placement, choices=VEHICLE_PLACEMENTS),
    )
    v.finish()
    if vehicles.placement != "local" and vehicles.origin is not None:
        raise ScenarioError(v.key("placement"), f"{vehicles.placement!r} places each vehicle by its agent's "
                                                f"initial state, `origin` by its GPS origin: set one of them")
    if vehicles.max_tilt_deg is not None and vehicles.max_tilt_deg > 90.0:
        raise ScenarioError(v.key("max_tilt_deg"), f"a tilt limit lies in (0, 90] deg, got {vehicles.max_tilt_deg}")
    if vehicles.hover_thrust >= 1.0:
        raise ScenarioError(v.key("hover_thrust"), "normalized hover thrust must lie in (0, 1)")
    return vehicles
