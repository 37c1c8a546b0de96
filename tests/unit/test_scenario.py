"""Bad scenarios fail at load with an error that names the key and the rule."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from agents.errors import ScenarioError
from agents.scenario import load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "deploy" / "scenarios"


@pytest.fixture()
def ex2_doc() -> dict[str, Any]:
    return tomllib.loads((SCENARIOS / "ex2.toml").read_text())


def _fails(doc: dict[str, Any], key: str, rule_fragment: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(doc)
    assert info.value.key == key, str(info.value)
    assert rule_fragment.lower() in info.value.rule.lower(), str(info.value)
    assert key in str(info.value)
    return info.value


def test_shipped_scenarios_load() -> None:
    for path in SCENARIOS.glob("*.toml"):
        scenario = load_scenario(path)
        assert scenario.num_followers >= 1


def test_missing_key(ex2_doc: dict[str, Any]) -> None:
    del ex2_doc["timing"]["horizon_s"]
    _fails(ex2_doc, "timing.horizon_s", "missing")


def test_unknown_key(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["agents"][2]["c_xii"] = 1.0
    _fails(ex2_doc, "agents[3].c_xii", "unknown key")


def test_unknown_top_level_key(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["timming"] = {}
    _fails(ex2_doc, "timming", "unknown key")


def test_a_renamed_key_is_read_under_its_new_name_with_a_warning_naming_both(
        ex2_doc: dict[str, Any], caplog: pytest.LogCaptureFixture) -> None:
    # [runtime] links (a word that also means a MAVLink link and the paper's graph edge) is now routing; a
    # scenario written before still loads, as the value it gave, and says what to rename.
    ex2_doc.setdefault("runtime", {})["links"] = "direct"
    before = copy.deepcopy(ex2_doc)
    with caplog.at_level("WARNING", logger="swarm.scenario"):
        scenario = parse_scenario(ex2_doc)
    assert scenario.runtime.routing == "direct"
    assert "runtime.links is deprecated: it is now runtime.routing" in caplog.text
    assert ex2_doc == before  # the caller's document is not rewritten
    ex2_doc["runtime"]["routing"] = "proxy"
    _fails(ex2_doc, "runtime.links", "old name of runtime.routing")  # both: which one was meant?
    del ex2_doc["runtime"]["routing"]
    ex2_doc["runtime"]["links"] = "sideways"
    _fails(ex2_doc, "runtime.routing", "proxy")  # its value is checked as the new key's


def test_wrong_dimension(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["agents"][1]["initial_state"] = [7.0, 0.0, 0.0]
    _fails(ex2_doc, "agents[2].initial_state", "wrong dimension")


def test_wrong_matrix_dimension(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["leader"]["dynamics_matrix"] = ex2_doc["leader"]["dynamics_matrix"][:5]
    _fails(ex2_doc, "leader.dynamics_matrix", "wrong dimension")


def test_lower_bound_above_upper(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["agents"][0]["input_lower"] = [5.0, -0.5, -0.5, -0.1]
    _fails(ex2_doc, "agents[1].input_lower", "lower bound above upper")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers(ex2_doc: dict[str, Any], bad: float) -> None:
    ex2_doc["agents"][3]["displacement"][0] = bad
    _fails(ex2_doc, "agents[4].displacement[0]", "finite")


def test_not_a_number(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["timing"]["mpc_period_s"] = "0.2"
    _fails(ex2_doc, "timing.mpc_period_s", "must be a number")


def test_non_positive_nominal_weight(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["graph"]["edges"][3]["weight"] = 0.0
    _fails(ex2_doc, "graph.edges[3].weight", "positive")


def test_leader_must_reach_every_follower(ex2_doc: dict[str, Any]) -> None:
    # Without 1 -> 3 follower 3 has no in-edge at all; 4 and 5 are still reached through 2 -> 4 -> 5.
    ex2_doc["graph"]["edges"] = [e for e in ex2_doc["graph"]["edges"] if (e["from"], e["to"]) != (1, 3)]
    error = _fails(ex2_doc, "graph.edges", "Assumption 3")
    assert "[3]" in error.rule


def test_no_pinning_breaks_assumption_3(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["graph"]["pinning"] = []
    _fails(ex2_doc, "graph.edges", "Assumption 3")


def test_fault_that_could_flip_a_weights_sign(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["faults"]["weights"][1]["amplitude"] = 1.2  # 1 + 1.2 sin(t) rand can reach -0.2
    _fails(ex2_doc, "faults.weights[1]", "Assumption 2")


def test_bias_fault_that_reaches_zero(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["faults"]["weights"].append({"edge": "2-4", "kind": "bias", "bias": -1.0})
    _fails(ex2_doc, "faults.weights[3]", "Assumption 2")


def test_fault_on_an_edge_that_does_not_exist(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["faults"]["weights"][0]["edge"] = "2-1"
    _fails(ex2_doc, "faults.weights[0].edge", "no edge 2-1")


def test_probability_out_of_range(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["faults"]["network"] = [{"edge": "all", "drop": 1.5}]
    _fails(ex2_doc, "faults.network[0].drop", "[0, 1]")


def test_initial_adaptive_gain_below_one(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["agents"][0]["c_S0"] = 0.5
    _fails(ex2_doc, "agents[1].c_S0", "c(0) >= 1")


def test_mpc_period_not_a_multiple_of_observer_step(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["timing"]["observer_step_s"] = 0.03
    _fails(ex2_doc, "timing.mpc_period_s", "multiple")


def test_non_constant_displacement(ex2_doc: dict[str, Any]) -> None:
    ex2_doc["agents"][0]["displacement"][4] = 0.1
    _fails(ex2_doc, "agents[1].displacement", "Assumption 4")


def test_unknown_model(ex2_doc: dict[str, Any]) -> None:
    doc = copy.deepcopy(ex2_doc)
    doc["agent_defaults"]["model"] = "hexacopter"
    _fails(doc, "agents[1].model", "one of")


def test_errors_are_value_errors(ex2_doc: dict[str, Any]) -> None:
    del ex2_doc["name"]
    with pytest.raises(ValueError):
        parse_scenario(ex2_doc)


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_a_vehicle_placement_is_one_of_the_known_and_not_beside_a_gps_origin(ex2_doc: dict[str, Any]) -> None:
    ex2_doc.setdefault("vehicles", {})["placement"] = "launch_point"
    _fails(ex2_doc, "vehicles.placement", "one of")
    ex2_doc["vehicles"]["placement"] = "initial_state"
    placed = parse_scenario(copy.deepcopy(ex2_doc))
    assert list(placed.vehicles.local_origin_nwu_m(placed.agent(2).initial_state)) == [7.0, 0.0, 0.0]
    ex2_doc["vehicles"]["origin"] = [47.397742, 8.545594, 488.0]
    _fails(ex2_doc, "vehicles.placement", "set one")
