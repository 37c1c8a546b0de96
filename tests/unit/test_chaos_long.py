"""bench.chaos's long and storage rows (issue 19, items 10 and 11): late kills, a full disk, the soak's memory."""

from __future__ import annotations

from bench.chaos import cases, table
from bench.chaos_long import RSS_TOLERANCE, RssSampler, memory_table


def test_the_late_kills_the_full_disk_and_the_soak_are_rows() -> None:
    full = {c.name: c for c in cases(False, soak_minutes=30.0)}
    assert full["kill-follower3-at-70"].at_s == 70.0 and full["kill-follower3-at-70"].duration_s == 100.0
    assert full["kill-follower3-at-300"].at_s == 300.0 and full["kill-follower3-at-300"].duration_s == 330.0
    assert full["disk-full"].disk == "48m"
    assert full["soak"].duration_s == 1800.0 and full["soak"].at_s == 180.0  # sampled from the warm-up on
    short = {c.name: c for c in cases(False, soak_minutes=6.0)}["soak"]
    assert short.duration_s == 360.0 and short.at_s == 120.0
    quick = {c.name for c in cases(True)}
    assert "soak" not in quick and "kill-follower3-at-300" not in quick and "disk-full" in quick


def test_the_soak_is_flat_when_every_process_ends_within_ten_percent_of_its_start() -> None:
    now = [180.0]
    sampler = RssSampler({"recorder": 1, "proxy": 2}, lambda: now[0], 1790.0)
    sampler.samples = {"recorder": [(180.0, 100_000), (1790.0, 109_000)],
                       "proxy": [(180.0, 50_000), (1790.0, 50_000 * (1 + RSS_TOLERANCE) + 100)]}
    verdict = sampler.verdict()
    assert verdict["processes"]["recorder"]["flat"] and verdict["processes"]["recorder"]["ratio"] == 1.09
    assert not verdict["processes"]["proxy"]["flat"] and not verdict["flat"]
    lines = memory_table([{"case": "soak", "memory": verdict}]).splitlines()
    assert len(lines) == 4 and "| soak | recorder | 97.7 (t = 180 s) | 106.4 (t = 1790 s) | 1.090 |" in lines[3]


def test_a_skipped_row_says_why() -> None:
    lines = table([{"case": "disk-full", "exit_code": None, "skipped": "needs root"}]).splitlines()
    assert lines[2].startswith("| disk-full |") and "skipped: needs root" in lines[2]
    assert lines[2].count("|") == 11
