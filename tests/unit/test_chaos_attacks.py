"""bench.chaos's attack rows: one per attack of bench.attacks, insecure twins where security is the defence."""

from __future__ import annotations

from bench.attacks import ATTACKS
from bench.chaos import attack_cases, cases, table
from bench.host_attacks import HOST_ATTACKS


def test_every_attack_is_a_row_and_the_insecure_ones_run_without_the_runs_security() -> None:
    rows = attack_cases()
    names = [c.name for c in rows]
    assert len(set(names)) == len(names)
    every = {**ATTACKS, **HOST_ATTACKS}  # the shared host's attacks are rows too
    assert {f"attack-{a}" for a in every} <= set(names)
    insecure = {c.name for c in rows if c.insecure}
    assert insecure == {f"attack-{a}-insecure" for a, (_, both) in every.items() if both}
    for attack in ("router-hold", "login-flood", "replay-displace", "shared-out"):
        assert f"attack-{attack}" in names
    # The attacks the tests send (test_hostile.py, test_secure_swarm.py) and the ones asked for, each a row.
    for attack in ("forged-estimate", "forged-status", "proxy-status", "future-status", "epoch-forgery",
                   "clock-forgery", "wildcard-puts", "fault-query", "mavlink-sysid", "mavlink-position"):
        assert f"attack-{attack}" in names
    assert {"fault-query", "mavlink-sysid", "mavlink-position", "wildcard-puts"} <= {
        a for a, (_, both) in ATTACKS.items() if both}
    quick = [c.name for c in cases(True)]
    assert quick[0] == "baseline" and quick[-len(rows):] == names


def test_the_table_says_where_an_attack_was_refused() -> None:
    row = {"case": "attack-forged-estimate", "acted_at_s": 23.0, "recovered_s": 0.0, "longest_gap_s": 0.0,
           "peak_error_m": 0.002, "final_error_m": 0.001, "exit_code": 0, "missing_rows": {}, "complete": True,
           "refused": {"proxy": {"range": 209, "stale": 19}}, "attack": {"rounds": 228}}
    query = {**row, "case": "attack-fault-query-insecure", "refused": {}, "attack": {"accepted": 25}}
    lines = table([row, query]).splitlines()
    assert lines[2].endswith("| True | proxy: range 209, stale 19 |")
    assert lines[3].endswith("| -; fault sets accepted: 25 |")
    assert all(line.count("|") == 11 for line in lines)
