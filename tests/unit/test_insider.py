"""The insider checks, W-MSR trimming and containment of agents/insider.py, and their scenario options and verdict.

The lies are those of issue 19, item 5 (bench.insider.lies): on today's main a 10 m leader-state bias moved
Example 2's followers 2-5 by 7.8-8.8 m with no warning.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents.errors import ScenarioError
from agents.estimate import Estimate
from agents.insider import InsiderMonitor, resilient_neighbours, trimmed
from agents.leader_core import LeaderTrajectory, VirtualLeader
from agents.observer import NeighbourEstimate, ObserverState
from agents.scenario import Scenario, load_scenario, parse_scenario
from bench.insider.lies import Lie
from bench.insider.sweep import run_lie
from sim.results.completeness import insider_summary, launcher_verdict, suspects
from sim.results.status import format_table
from sim.world.reference import ClosedLoop
from tests.conftest import SCENARIOS


@pytest.fixture(scope="module")
def redundant() -> Scenario:
    return load_scenario(SCENARIOS / "ex2_redundant.toml")


# ------------------------------------------------------------------------------------------------ W-MSR trimming
def test_trimming_leaves_out_the_largest_above_and_the_smallest_below_own() -> None:
    own = np.array([1.5, 0.0])
    values = np.array([[5.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    # Column 0: above own are 5 and 2 (5 is the largest: out), below is 1 (out); column 1: all equal own, kept.
    np.testing.assert_array_equal(trimmed(own, values, 1), [[1.5, 0.0], [1.5, 0.0], [2.0, 0.0]])
    assert trimmed(own, values, 0) is values  # F = 0: the paper's sums, untouched


def test_trimming_keeps_every_value_within_the_honest_ones_whatever_one_liar_sends() -> None:
    """The W-MSR property (LeBlanc et al. 2013): with at most F liars among >= 2F+1 values, every value kept lies
    in the hull of the honest values and the own one. Exact comparisons: trimming only moves values."""
    rng = np.random.default_rng(7)
    for _ in range(500):
        honest = rng.normal(size=(3, 4))
        own = rng.normal(size=4)
        lie = rng.normal(scale=100.0, size=(1, 4))
        values = np.concatenate([honest[:2], lie]) if rng.random() < 0.5 else np.concatenate([lie, honest[:2]])
        kept = trimmed(own, values, 1)
        low = np.minimum(honest[:2].min(axis=0), own)
        high = np.maximum(honest[:2].max(axis=0), own)
        assert np.all(kept >= low) and np.all(kept <= high)


def test_resilient_neighbours_never_trim_the_leader_and_replace_a_liar_by_the_own_value() -> None:
    own = ObserverState(np.ones(2), np.zeros((2, 2)), np.zeros(2), 1.0, 1.0)
    leader = NeighbourEstimate(1.0, np.full(2, 50.0), np.eye(2), np.zeros(2), source=0)
    honest = [NeighbourEstimate(1.0, np.full(2, v), np.zeros((2, 2)), np.zeros(2), source=s)
              for s, v in ((1, 1.2), (2, 0.9))]
    liar = NeighbourEstimate(1.0, np.full(2, 1e3), np.zeros((2, 2)), np.zeros(2), source=3)
    out = resilient_neighbours(own, [leader, *honest, liar], 1, delay_compensation=False)
    assert out[0] is leader  # 50 is the most extreme value, but the b_i term is never trimmed
    by_source = {nb.source: nb for nb in out}
    np.testing.assert_array_equal(by_source[3].leader_state_estimate, own.leader_state_estimate)
    np.testing.assert_array_equal(by_source[1].leader_state_estimate, [1.2, 1.2])  # 1.2 < 1e3: kept
    np.testing.assert_array_equal(by_source[2].leader_state_estimate, own.leader_state_estimate)  # lowest below


# ------------------------------------------------------------------------------------------------ the checks
def _message(source: int, t_s: float, xi: np.ndarray, s: np.ndarray, d: np.ndarray) -> Estimate:
    return Estimate(source, t_s, xi, s, d)


def test_the_leader_trajectory_is_the_leader_process_own(ex2: Scenario) -> None:
    """The follower's prediction of xi_0(t) is what the leader publishes: the same recursion, so equal to the
    bit on the tick grid; half-way between two ticks the flow is within 1e-3 of their midpoint (this leader moves
    at most ~3 m/s, curving slowly: the midpoint's error over 20 ms is ~1e-4)."""
    trajectory = LeaderTrajectory.of(ex2)
    leader = VirtualLeader(ex2.leader_dynamics_matrix, ex2.leader_initial_state, ex2.timing.observer_step_s)
    for _ in range(1234):
        leader.advance()
    np.testing.assert_array_equal(trajectory.at(1234 * ex2.timing.observer_step_s), leader.state)
    between = trajectory.at(1234.5 * ex2.timing.observer_step_s)
    leader.advance()
    assert np.max(np.abs(between - 0.5 * (leader.state + trajectory.at(1234 * 0.02)))) < 1e-3  # on the way


def test_a_settled_neighbour_that_jumps_is_distrusted_at_once(ex2: Scenario) -> None:
    monitor = InsiderMonitor(ex2, 2)
    trajectory = LeaderTrajectory.of(ex2)
    d1 = ex2.agent(1).displacement
    for k in range(200):  # 4 s of an honest, converged follower 1: everything settles (2 s dwell)
        t = 0.02 * k
        assert monitor.check(_message(1, t, trajectory.at(t), ex2.leader_dynamics_matrix, d1), t) is None
    t = 4.0
    lie = trajectory.at(t) + np.array([10.0, 0, 0, 0, 0, 0])
    detection = monitor.check(_message(1, t, lie, ex2.leader_dynamics_matrix, d1), t)
    assert detection is not None and detection.neighbour == 1 and detection.t_s == t
    assert detection.check == "leader state beyond tolerance" and detection.residual == pytest.approx(10.0)
    assert not monitor.trusts(1) and monitor.counts() == {"insider-1": 1}


def test_a_lie_with_the_stamp_of_the_genuine_message_it_replaces_is_checked(ex2: Scenario) -> None:
    """The insider's messages carry the genuine ones' stamps (bench.attacks.insider_lie): each message object is
    checked, whatever its stamp (a lie once slipped through one step this way, and moved Delta_hat_3 2.6 m)."""
    monitor = InsiderMonitor(ex2, 2)
    trajectory = LeaderTrajectory.of(ex2)
    d1 = ex2.agent(1).displacement
    for k in range(201):
        t = 0.02 * k
        genuine = _message(1, t, trajectory.at(t), ex2.leader_dynamics_matrix, d1)
        assert monitor.check(genuine, t) is None
        assert monitor.check(genuine, t) is None  # held: the same object again
    lie = dataclasses.replace(genuine, displacement_estimate=d1 + 5.0)
    detection = monitor.check(lie, genuine.stamp_s)
    assert detection is not None and detection.check == "displacement beyond tolerance"


def test_before_settling_only_the_scenario_envelopes_bound_a_neighbour(ex2: Scenario) -> None:
    monitor = InsiderMonitor(ex2, 2)
    zero = np.zeros(6)
    # An honest start (zero estimates) is inside every envelope.
    assert monitor.check(_message(1, 0.0, zero, np.zeros((6, 6)), zero), 0.0) is None
    # S_0's (0, 3) entry is 1: an S_hat_j entry of 1.5 is outside [0 - tol, 1 + tol] (eq. 11 from zero).
    s = np.zeros((6, 6))
    s[0, 3] = 1.5
    detection = monitor.check(_message(1, 0.02, zero, s, zero), 0.02)
    assert detection is not None and detection.check == "dynamics matrix outside the scenario's envelope"


def test_a_neighbour_displacement_beyond_the_formation_extent_is_refused(ex2: Scenario) -> None:
    monitor = InsiderMonitor(ex2, 2)
    # Delta_hat_1 - Delta_1 must lie in the hull of 0 and every -Delta_k, widened by 0.5: x in [-2.0, 2.0].
    d = ex2.agent(1).displacement + np.array([5.0, 0, 0, 0, 0, 0])
    detection = monitor.check(_message(1, 0.0, np.zeros(6), np.zeros((6, 6)), d), 0.0)
    assert detection is not None and detection.check == "displacement outside the scenario's envelope"


def test_a_neighbour_that_never_settles_is_distrusted_at_settle_s(ex2: Scenario) -> None:
    monitor = InsiderMonitor(ex2, 2)
    d1 = ex2.agent(1).displacement
    t = ex2.insider.settle_s
    xi = LeaderTrajectory.of(ex2).at(t) + 0.9 * 2  # 1.8 > the 1.0 tolerance, well inside the reachable set
    assert monitor.check(_message(1, t - 1.0, xi, ex2.leader_dynamics_matrix, d1), t - 1.0) is None
    detection = monitor.check(_message(1, t, xi, ex2.leader_dynamics_matrix, d1), t)
    assert detection is not None and detection.check == "leader state did not settle by 30 s"


def test_a_restarted_neighbour_settles_again(ex2: Scenario) -> None:
    """A restarted follower (a new incarnation on the wire) starts its observers from zero again: not a lie. The
    same estimates from the same incarnation are one."""
    monitors = [InsiderMonitor(ex2, 2), InsiderMonitor(ex2, 2)]
    trajectory = LeaderTrajectory.of(ex2)
    d1 = ex2.agent(1).displacement
    for monitor in monitors:
        monitor.incarnation(1, 100, 0.0)
        for k in range(200):
            t = 0.02 * k
            monitor.check(_message(1, t, trajectory.at(t), ex2.leader_dynamics_matrix, d1), t)
    monitors[0].incarnation(1, 200, 4.0)
    zero = np.zeros(6)
    detections = [m.check(_message(1, 4.0, zero, np.zeros((6, 6)), zero), 4.0) for m in monitors]
    assert detections[0] is None and monitors[0].trusts(1)
    assert detections[1] is not None and not monitors[1].trusts(1)


def test_a_follower_downstream_of_a_restart_settles_again_without_being_accused(ex2: Scenario) -> None:
    """Follower 3 restarts: follower 4, which hears it, is pulled off its fixed point for a while (here 2 m of
    leader state, inside the reachable set); follower 5 hears both. It accused follower 4 11 s after such a
    restart (bench.chaos, kill-follower3): a restart upstream reopens the settling of every in-neighbour it
    reaches, seen as follower 3's new incarnation or, where follower 3 is not heard, as its alive token coming
    back (``upstream_restarted``). A jump of follower 4 with no restart upstream is still a lie."""
    trajectory = LeaderTrajectory.of(ex2)
    d3, d4 = ex2.agent(3).displacement, ex2.agent(4).displacement
    S0 = ex2.leader_dynamics_matrix
    monitors = [InsiderMonitor(ex2, 5) for _ in range(3)]
    for monitor in monitors:
        monitor.incarnation(3, 100, 0.0)
        monitor.incarnation(4, 100, 0.0)
        for k in range(200):  # 4 s honest and converged: both settle
            t = 0.02 * k
            monitor.check(_message(3, t, trajectory.at(t), S0, d3), t)
            monitor.check(_message(4, t, trajectory.at(t), S0, d4), t)
    monitors[0].incarnation(3, 200, 4.0)  # heard directly: follower 3's new process
    monitors[1].upstream_restarted(3, 4.0)  # not heard: its alive token came back
    pulled = trajectory.at(4.5) + np.array([2.0, 0, 0, 0, 0, 0])
    found = [m.check(_message(4, 4.5, pulled, S0, d4), 4.5) for m in monitors]
    assert found[0] is None and found[1] is None and monitors[0].trusts(4) and monitors[1].trusts(4)
    assert found[2] is not None and found[2].neighbour == 4 and found[2].check == "leader state beyond tolerance"
    # A restart that reaches none of follower 2's in-neighbours (follower 5 has no out-edges) reopens nothing.
    leaf = InsiderMonitor(ex2, 2)
    for k in range(200):
        t = 0.02 * k
        leaf.check(_message(1, t, trajectory.at(t), S0, ex2.agent(1).displacement), t)
    leaf.upstream_restarted(5, 4.0)
    lie = leaf.check(_message(1, 4.5, trajectory.at(4.5) + 2.0, S0, ex2.agent(1).displacement), 4.5)
    assert lie is not None and lie.neighbour == 1


def test_a_lying_leader_login_is_caught_too(ex2: Scenario) -> None:
    monitor = InsiderMonitor(ex2, 1)
    xi = LeaderTrajectory.of(ex2).at(0.0)
    assert monitor.check(_message(0, 0.0, xi, ex2.leader_dynamics_matrix, np.zeros(6)), 0.0) is None
    detection = monitor.check(_message(0, 0.02, xi + 2.0, ex2.leader_dynamics_matrix, np.zeros(6)), 0.02)
    assert detection is not None and detection.neighbour == 0


# ------------------------------------------------------------------------------------------------ scenario options
def _ex2_data(ex2: Scenario, **insider: object) -> dict:
    import tomllib

    data = tomllib.loads((SCENARIOS / "ex2.toml").read_text())
    data["insider"] = {**data["insider"], **insider}
    return data


def test_trimming_without_the_graph_redundancy_fails_at_load_with_the_key_and_the_rule(ex2: Scenario) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_ex2_data(ex2, trimmed_neighbours=1))
    assert err.value.key == "insider.trimmed_neighbours"
    assert "2F+1 = 3 in-neighbours" in err.value.rule and "follower 1 has 1" in err.value.rule


@pytest.mark.parametrize(("key", "value", "rule"), [
    ("leader_state_tolerance", 0.0, "must be positive"),
    ("settle_s", -1.0, "must be positive"),
    ("trimmed_neighbours", -1, ">= 0"),
    ("trimmed_neighbours", 1.5, "must be an integer"),
    ("tolerance", 1.0, "unknown key"),
])
def test_bad_insider_values_fail_at_load(ex2: Scenario, key: str, value: object, rule: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_ex2_data(ex2, **{key: value}))
    assert err.value.key == f"insider.{key}" and rule in err.value.rule


def test_the_redundant_scenario_is_ex2_on_another_graph(ex2: Scenario, redundant: Scenario) -> None:
    assert redundant.insider.trimmed_neighbours == 1 and redundant.insider.detect
    assert all(len(redundant.in_edges(a.id)) >= 3 for a in redundant.agents)
    for a, b in zip(ex2.agents, redundant.agents, strict=True):
        np.testing.assert_array_equal(a.displacement, b.displacement)
        np.testing.assert_array_equal(a.initial_state, b.initial_state)
    np.testing.assert_array_equal(ex2.leader_dynamics_matrix, redundant.leader_dynamics_matrix)
    assert [f.edge for f in ex2.weight_faults] == [f.edge for f in redundant.weight_faults]


# ------------------------------------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("example", ["ex1", "ex2"])
def test_honest_neighbours_change_no_number_of_the_paper_examples(example: str) -> None:
    """Detection on (as shipped) and off give the same observers bit for bit: it only ever leaves a liar out."""
    shipped = load_scenario(SCENARIOS / f"{example}.toml")
    assert shipped.insider.detect
    off = dataclasses.replace(shipped, insider=dataclasses.replace(shipped.insider, detect=False))
    loops = [ClosedLoop(sc, seed=1, closed_loop=False) for sc in (shipped, off)]
    for loop in loops:
        loop.start()
        for _ in range(500):
            loop.step()
    for on_f, off_f in zip(loops[0].followers, loops[1].followers, strict=True):
        assert not on_f.insider.distrusted
        for name in ("leader_state_estimate", "dynamics_matrix_estimate", "displacement_estimate"):
            np.testing.assert_array_equal(getattr(on_f.observer, name), getattr(off_f.observer, name))


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "size"), [("leader-state", 10.0), ("displacement", 5.0), ("dynamics", 0.02)])
def test_the_issue_lies_are_caught_within_2_s_and_contained(kind: str, size: float, ex2: Scenario,
                                                            redundant: Scenario) -> None:
    """Issue 19 item 5's lies from follower 1 once converged (t = 12 s), reference closed loop, 3 s of them (the
    detection is due within 2). On the redundant graph the honest followers stay within 0.5 m of formation (the
    issue's target); on ex2 (no redundancy: detection and hold) too."""
    for scenario in (ex2, redundant):
        result = run_lie(scenario, Lie(kind, size, onset_s=12.0), end_s=15.0)
        assert result["detected"] and result["time_to_detect_s"] <= 2.0, result
        assert result["all_out_neighbours_s"] <= 2.0, result
        assert result["false_alarms"] == [], result
        assert result["honest_max_error_m"] < 0.5, result
        # ex2's followers 2 and 3 hear follower 1 only: they hold; on the redundant graph nobody needs to.
        assert result["holding"] == ([2, 3] if scenario is ex2 else []), result


@pytest.mark.slow
def test_a_lie_within_the_tolerances_is_trimmed_on_the_redundant_graph(redundant: Scenario, ex2: Scenario) -> None:
    """A 0.5 m leader-state bias is within the 1 m tolerance: not detected. W-MSR trims it where the graph allows
    (honest error stays at the converged floor, < 0.05 m); on ex2 it goes through (> 0.3 m): what trimming buys."""
    lie = Lie("leader-state", 0.5, onset_s=12.0)
    trimmed_run = run_lie(redundant, lie, end_s=18.0)
    assert not trimmed_run["detected"] and trimmed_run["honest_max_error_m"] < 0.05, trimmed_run
    through = run_lie(ex2, lie, end_s=18.0)
    assert not through["detected"] and through["honest_max_error_m"] > 0.3, through


# ------------------------------------------------------------------------------------------------ reporting
def test_the_verdict_of_a_run_with_a_detection_is_compromised() -> None:
    statuses = [{"agent": 2, "t": 23.8, "rejected": {"insider-1": 3, "stale": 1}},
                {"agent": 3, "t": 23.6, "rejected": {"insider-1": 1}},
                {"agent": 4, "t": 23.6, "rejected": {"stale": 2}}]
    summary = {"insider": insider_summary(statuses), "completeness": {"rows_complete": True, "problems": []}}
    assert summary["insider"]["accused"] == [1]
    assert summary["insider"]["detections"][0] == {"follower": 3, "neighbour": 1, "reported_at_s": 23.6}
    problems = launcher_verdict(summary, {}, "end of run", [])
    assert summary["completeness"]["compromised"] and not summary["completeness"]["complete"]
    assert problems and problems[0].startswith("compromised")
    honest = {"insider": insider_summary(statuses[2:]), "completeness": {"rows_complete": True, "problems": []}}
    assert launcher_verdict(honest, {}, "end of run", []) == [] and honest["completeness"]["complete"]


def test_the_status_table_shows_whom_a_follower_distrusts() -> None:
    assert suspects({"insider-1": 4, "insider-12": 1, "insider-x": 1, "stale": 3}) == [1, 12]
    row = {"agent": 2, "state": "live", "restarts": 0, "distrusts": [1], "vehicle": "-"}
    table = format_table([row, {**row, "agent": 3, "distrusts": []}], "header")
    assert "distrust" in table.splitlines()[1]
    assert " !1 " in table.splitlines()[2] and " !1 " not in table.splitlines()[3]
