"""Harnesses of the simulation's inputs: the status table, the recorder, the fault admin, the scenario loader."""

from __future__ import annotations

import json
import random
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from agents.errors import ScenarioError
from agents.kinds import Mode
from agents.scenario import BUILTIN_SCENARIO_DIR, Scenario, load_scenario, parse_scenario
from bench.fuzz.core import Mutator, SurfaceReport, builtin, finite_tree, variant
from bench.fuzz.decoders import counters_map, status_map

# ------------------------------------------------------------------------------------------------ results, admin

RUN_KEY = "swarm/fuzz"


def _results_input(rng: random.Random, m: Mutator, t_s: float) -> tuple[str, bytes]:
    """A (key, payload) the launcher or the recorder could receive, valid or mutated."""
    agent = rng.choice((1, 2, 3, 4, 5, 1, 0, 6, 99))
    roll = rng.random()
    if roll < 0.45:
        valid = status_map(rng, agent, t_s)
    elif roll < 0.6:
        valid = {"v": 1, "k": "health", "agent": agent, "t": t_s, "pid": 7, "vehicle": {"lost": True}}
    elif roll < 0.75:
        valid = counters_map(agent, t_s)
    elif roll < 0.9:
        valid = {"v": 1, "k": "proxy", "stats": {
            "received": 10, "forwarded": 9, "dropped_by_fault": {"drop": 1}, "dropped_by_edge": {"0-1": 1},
            "corrupted": 0, "duplicated": 0, "undeliverable": 0, "rejected": {"malformed": 1}}}
    else:
        valid = {"v": 1, "k": "event", "t_s": t_s, "op": "set", "edges": ["0-1"], "changes": {"drop": 0.1}}
    kind = valid["k"]
    keys = {"proxy": f"{RUN_KEY}/status/proxy", "event": f"{RUN_KEY}/proxy/events"}
    key = keys.get(kind, f"{RUN_KEY}/status/{agent}")
    if rng.random() < 0.05:
        # Keys the subscriptions (status/**, proxy/events) can deliver, with odd last chunks.
        key = rng.choice((f"{RUN_KEY}/status/-1", f"{RUN_KEY}/status/1" + "0" * 30, f"{RUN_KEY}/status/1/2",
                          f"{RUN_KEY}/status/x", f"{RUN_KEY}/status/proxy", f"{RUN_KEY}/proxy/events"))
    return key, variant(m, valid)


class _Child:
    """A supervised process as the status table sees it."""

    pid = 4242
    restarts = 1


def fuzz_status_board(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """StatusBoard.take, then rows and format_table (Example 2, its 5 followers)."""
    from sim.results.status import StatusBoard, format_table

    scenario = builtin("ex2")
    m = Mutator(rng)
    board = StatusBoard(scenario)
    children = {f"follower{i}": _Child() for i in range(1, 6)}
    rows: list[dict[str, Any]] = []
    for k in range(n):
        if k % 500 == 0:
            board = StatusBoard(scenario)  # a new run: the truth starts again at t = 0
        key, data = _results_input(rng, m, (k % 500) * scenario.timing.duration_s / 500)
        report.inputs += 1
        before = (dict(board.last), dict(board.vehicle), board.proxy)
        try:
            board.take(key, data)
            changed = (board.last, board.vehicle, board.proxy) != before
            if changed or k % 10 == 0:  # an unchanged board gives the table it gave
                rows = board.rows(children)  # type: ignore[arg-type]
                format_table(rows, "fuzz")
        except Exception as exc:
            report.fail(f"StatusBoard(load_scenario('ex2')).take({key!r}, bytes.fromhex({data.hex()!r})); "
                        "then rows({}) and format_table", exc)
            continue
        report.accepted += changed
        if not changed:
            report.reject("ignored")
        numbers = [v for row in rows for v in row.values() if isinstance(v, float)]
        if not finite_tree(numbers):  # errors of accepted values near 1e308 overflow: shown as inf, not a crash
            report.notes["table figure overflowed to inf"] += 1


def fuzz_recorder(rng: random.Random, n: int, report: SurfaceReport, batch: int = 50) -> None:
    """Recorder.take on batches of inputs, each batch then written (log.csv, summary.json, events.jsonl)."""
    from sim.results.recorder import Recorder

    scenario = builtin("ex2")
    m = Mutator(rng)
    with tempfile.TemporaryDirectory(prefix="fuzz-recorder-") as tmp:
        out = Path(tmp)
        for start in range(0, n, batch):
            # Streamed to ``out`` as `swarm recorder` does (rows go out, and fail, as they are taken).
            recorder = Recorder(scenario, 1, rng.choice((Mode.LOCKSTEP, Mode.REALTIME)), out=out)
            taken: list[tuple[str, bytes]] = []
            for k in range(min(batch, n - start)):
                key, data = _results_input(rng, m, k * scenario.timing.duration_s / batch)
                taken.append((key, data))
                report.inputs += 1
                refused = sum(recorder.rejected.values())
                try:
                    recorder.take(key, data)
                except Exception as exc:
                    report.fail(f"Recorder(load_scenario('ex2'), 1, 'realtime', out=Path(tmp)).take({key!r}, "
                                f"bytes.fromhex({data.hex()!r}))", exc)
                    continue
                report.accepted += sum(recorder.rejected.values()) == refused  # (health reports count as taken)
            for reason, count in recorder.rejected.items():
                report.rejections[reason] += count
            try:
                recorder.write(out, scenario.timing.duration_s)
                json.loads((out / "summary.json").read_text())
            except Exception as exc:
                takes = "; ".join(f"r.take({key!r}, bytes.fromhex({data.hex()!r}))" for key, data in taken)
                report.fail(f"r = Recorder(load_scenario('ex2'), 1, {recorder.mode!r}, out=Path(tmp)); {takes}; "
                            f"r.write(Path(tmp), {scenario.timing.duration_s})", exc)


def _json_text(m: Mutator, obj: Any) -> bytes:
    """JSON bytes of ``obj`` as a client could send them, sometimes with a 400-digit number or deep nesting."""
    text = json.dumps(obj, default=lambda value: value.hex() if isinstance(value, bytes) else repr(value))
    roll = m.rng.random()
    if roll < 0.05:
        text = text.replace("0.1", "1" + "0" * 400, 1).replace("0.5", "-1" + "0" * 400, 1)
    elif roll < 0.07:
        text = "[" * m.rng.choice((10, 5000, 100000)) + "]" * m.rng.choice((0, 10))
    data = text.encode()
    return m.mutate_bytes(data) if m.rng.random() < 0.15 else data


def fuzz_admin(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """FaultAdmin.handle (the proxy's fault queryable) on Example 2's links."""
    import threading

    from sim.network.admin import FaultAdmin, describe_edges
    from sim.network.fate import KNOBS
    from sim.network.faults import LinkFaults

    scenario = builtin("ex2")
    m = Mutator(rng)

    def fresh() -> FaultAdmin:
        faults = LinkFaults(scenario, 3)
        return FaultAdmin(faults, threading.Lock(), now_s=lambda: 1.5,
                          describe=lambda: {"edges": describe_edges(faults, 1.5)}, publish_event=lambda _e: None)

    admin = fresh()
    edges = sorted(admin.faults.edges)
    for k in range(n):
        if k % 1000 == 0:
            admin = fresh()
        op = rng.choice(("set", "set", "set", "clear", "list"))
        valid: dict[str, Any] = {"op": op, "edge": rng.choice([*edges, "all"])}
        if op == "set":
            for name in rng.sample([*KNOBS, "cut_s", "weight_scale"], rng.randint(1, 3)):
                valid[name] = rng.choice((0.1, 0.5, 1.0, 20.0))
        data = _json_text(m, m.mutate(valid) if rng.random() < 0.7 else valid)
        report.inputs += 1
        try:
            reply = json.loads(admin.handle(data))
            ok = reply["ok"]
        except Exception as exc:
            report.fail(f"FaultAdmin(...).handle({data[:2000]!r})", exc)
            continue
        if ok is True:
            report.accepted += 1
        else:
            words = str(reply.get("error", "?")).split()
            report.reject(" ".join(w for w in words[:4] if not any(c in w for c in "'\"{[(0123456789")))


# ------------------------------------------------------------------------------------------------ scenario


def _rule_reason(exc: ScenarioError) -> str:
    """A ScenarioError's rule, its numbers and quoted values dropped, as a reason name."""
    words = [w for w in exc.rule.split() if not any(c.isdigit() for c in w) and "'" not in w][:5]
    return " ".join(words).rstrip(":,;")


def _scenario_arrays(s: Scenario) -> list[Any]:
    arrays: list[Any] = [s.leader_dynamics_matrix, s.leader_initial_state, [e.weight for e in s.edges],
                         [s.timing.observer_step_s, s.timing.mpc_period_s, s.timing.horizon_s, s.timing.duration_s]]
    for a in s.agents:
        arrays += [a.initial_state, a.input_lower, a.input_upper, a.displacement, a.sliding_lambdas,
                   a.state_weight, a.input_weight, [a.leader_state_gain, a.control_gain]]
    return arrays


def fuzz_scenario(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """parse_scenario on mutated built-in documents; one in ten through load_scenario from mutated TOML text."""
    m = Mutator(rng)
    texts = {p.stem: p.read_text() for p in sorted(BUILTIN_SCENARIO_DIR.glob("*.toml"))}
    docs = {name: tomllib.loads(text) for name, text in texts.items()}
    with tempfile.TemporaryDirectory(prefix="fuzz-scenario-") as tmp:
        path = Path(tmp) / "mutated.toml"
        for _ in range(n):
            name = rng.choice(sorted(docs))
            from_text = rng.random() < 0.1
            report.inputs += 1
            try:
                if from_text:
                    data = m.mutate_bytes(texts[name].encode())
                    path.write_bytes(data)
                    scenario = load_scenario(path)
                else:
                    doc = m.mutate(docs[name], max_ops=2)
                    scenario = parse_scenario(doc)
            except ScenarioError as exc:
                report.reject(_rule_reason(exc))
                continue
            except Exception as exc:
                repro = (f"Path('x.toml').write_bytes({data!r}); load_scenario('x.toml')" if from_text
                         else f"parse_scenario({doc!r})")
                report.fail(repro[:20000], exc)
                continue
            report.accepted += 1
            if not finite_tree(_scenario_arrays(scenario)):
                report.non_finite["scenario value"] += 1
