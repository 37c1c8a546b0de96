"""Generated scenarios of N followers for the scale and proxy measurements."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from agents.scenario import load_scenario


# ------------------------------------------------------------------------------------------------ scenarios
def _floats(values: Iterable[float]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


EX1_LEADER = ("dynamics_matrix = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -1.16, -2.0]]",
              "initial_state = [1.0, 0.0, 0.0]")
EX1_DEFAULTS = ('input_lower = [-3.0]', 'input_upper = [3.0]', "c_xi = 2.0", "lambda = [1.0, 2.0]", "c = 2.0",
                "Q = 10.0", "R = 0.1", "c_S0 = 1.0", "c_Delta0 = 1.0")
EX2_LEADER = ("dynamics_matrix = [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0], "
              "[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [-0.0676, 0.0, 0.0, -0.104, 0.0, 0.0], "
              "[0.0, -0.0676, 0.0, 0.0, -0.104, 0.0], [0.0, 0.0, -0.0025, 0.0, 0.0, -0.02]]",
              "initial_state = [10.0, 0.0, 0.0, 0.0, 3.0, 1.2]")
EX2_DEFAULTS = ('model = "uav"', "model_params = { mass_kg = 2.618, gravity_mps2 = 9.81 }",
                "input_lower = [-4.0, -0.5, -0.5, -0.1]", "input_upper = [4.0, 0.5, 0.5, 0.1]", "c_xi = 1.2",
                "lambda = [1.0]", "c = 2.0", "Q = [2.0, 2.0, 5.0]", "R = [0.1, 10.0, 10.0, 10.0]", "c_S0 = 1.0",
                "c_Delta0 = 1.0")


def generate_scenario(n: int, topology: str, path: str | Path, *, model: str = "uav", observer_step_s: float = 0.05,
                      mpc_period_s: float = 0.2, horizon_s: float = 0.8, duration_s: float = 15.0,
                      seed: int = 1) -> Path:
    """Write a valid scenario TOML of ``n`` followers and return its path (it is loaded once to check it).

    ``model`` ``uav``: Example 2's UAV translational model, gains, bounds and leader, flown as in-process plants
    (``vehicles.kind = "plant"``); followers on a grid of 1.5 m (five abreast), each starting 0.5 m off its
    place. ``ex1``: Example 1's scalar models in turn (``ex1_follower1..3``), gains, bounds and leader. The UAV is
    the default because it hovers with u = 0: a follower that starts late (the launcher gives all processes one
    fixed start-up allowance) finds its plant where it was, while Example 1's chains of integrators drift open
    loop from t = 0 and, with zero initial estimates, can leave the region the bounded input holds (seen: a
    formation error of 1e5 in a loaded 10-follower run), which changes the load being measured.

    The leader is pinned to follower 1 (b_1 = 1); ``topology`` is ``tree`` (a binary tree: j = i // 2 -> i, depth
    log2 n, so estimates converge quickly everywhere) or ``ring`` (1 -> 2 -> ... -> n -> 1). Every follower has
    one in-neighbour (follower 1 of a ring two) and the leader reaches every follower (Assumption 3). No link
    faults: the figure is about the runtime's cost, not the channel.
    """
    if n < 1:
        raise ValueError("a scenario needs at least one follower")
    if topology not in ("tree", "ring"):
        raise ValueError(f"topology is tree or ring, got {topology!r}")
    if model not in ("uav", "ex1"):
        raise ValueError(f"model is uav or ex1, got {model!r}")
    leader, defaults = (EX2_LEADER, EX2_DEFAULTS) if model == "uav" else (EX1_LEADER, EX1_DEFAULTS)
    lines = [
        f'name = "bench-{topology}{n}-{model}"',
        f'description = "bench.swarm: {n} {model} followers in a {topology}, leader pinned to follower 1"',
        f"seed = {seed}", "",
        "[timing]", f"observer_step_s = {observer_step_s!r}", f"mpc_period_s = {mpc_period_s!r}",
        f"horizon_s = {horizon_s!r}", f"duration_s = {duration_s!r}", "",
        "[leader]", *leader, "", "[agent_defaults]", *defaults, "",
    ]
    for i in range(1, n + 1):
        wobble = 0.5 * (i % 3 - 1)
        if model == "uav":
            place = [1.5 * ((i - 1) % 5 - 2), -1.5 * ((i - 1) // 5), 0.0]
            initial = [10.0 + place[0] + wobble, place[1] - wobble, 0.0, 0.0, 0.0, 0.0]
            lines += ["[[agents]]", f"id = {i}", f"initial_state = {_floats(initial)}",
                      f"displacement = {_floats([*place, 0.0, 0.0, 0.0])}", ""]
        else:
            offset = 0.2 * ((i - 1) % 5 - 2)
            lines += ["[[agents]]", f"id = {i}", f'model = "ex1_follower{(i - 1) % 3 + 1}"',
                      f"initial_state = {_floats([1.0 + offset + 0.1 * wobble, 0.0, 0.0])}",
                      f"displacement = {_floats([offset, 0.0, 0.0])}", ""]
    if topology == "tree":
        edges = [(i // 2, i) for i in range(2, n + 1)]
    else:
        edges = [(i, i + 1) for i in range(1, n)] + ([(n, 1)] if n > 2 else [])
    lines += ["[graph]", "edges = ["]
    lines += [f"  {{ from = {j}, to = {i}, weight = 1.0 }}," for j, i in edges]
    lines += ["]", "pinning = [{ to = 1, weight = 1.0 }]", "", "[vehicles]", 'kind = "plant"', ""]
    target = Path(path)
    target.write_text("\n".join(lines))
    load_scenario(target)  # raises ScenarioError naming the key if the generator is wrong
    return target
