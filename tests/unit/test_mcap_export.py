"""`swarm export mcap`: a run's directory as an MCAP file, read back with the `mcap` library's own reader.

The run is the in-process reference (`swarm reproduce ex2`, 2 s simulated) written as `swarm up` writes it (log.csv,
summary.json) plus one fault event; the test checks against log.csv itself: every follower drawn where the log
says it is, its slot at xi_0 + Delta_i (eq. 5), the errors as plots, the event as a foxglove.Log.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from agents.scenario import load_scenario, resolve_scenario
from sim.cli.export import main as export_main
from sim.world.reference import run_reference


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    scenario = load_scenario(resolve_scenario("ex2"))
    result = run_reference(scenario, seed=1, duration_s=2.0)
    result.log.write(out, 2.0, extra={"stop_reason": "end of run"})
    event = {"t_s": 1.0, "op": "set", "edges": ["1-2"], "changes": {"drop": 0.5}}
    (out / "events.jsonl").write_text(json.dumps(event) + "\n")
    return out


def _messages(path: Path) -> dict[str, list[tuple[str, str, int, dict]]]:
    out: dict[str, list[tuple[str, str, int, dict]]] = {}
    with path.open("rb") as handle:
        reader = make_reader(handle)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)  # a schema Foxglove can parse
            out.setdefault(channel.topic, []).append((schema.name, channel.topic, message.log_time,
                                                      json.loads(message.data)))
    return out


def test_the_mcap_file_holds_the_formation_plots_and_events(run_dir: Path, capsys: pytest.CaptureFixture) -> None:
    assert export_main(["mcap", str(run_dir)]) == 0
    assert "messages on" in capsys.readouterr().out
    topics = _messages(run_dir / "run.mcap")
    with (run_dir / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    instants = sorted({float(r["t_s"]) for r in rows})
    # One scene per MPC instant (delta = 0.2 s over 2 s: 11 instants, t = 0 included), in time order.
    scenes = topics["/formation"]
    assert [s[0] for s in scenes] == ["foxglove.SceneUpdate"] * len(instants)
    assert [s[2] for s in scenes] == [round(t * 1e9) for t in instants]
    last = scenes[-1][3]
    ids = sorted(e["id"] for e in last["entities"])
    assert ids == ["follower1", "follower2", "follower3", "follower4", "follower5", "leader"]
    # Follower 4 at the last instant: its sphere at x_4[:3] of log.csv, its slot cube at xi_0[:3] + Delta_4[:3].
    row = next(r for r in rows if float(r["t_s"]) == instants[-1] and r["agent"] == "4")
    entity = next(e for e in last["entities"] if e["id"] == "follower4")
    sphere = entity["spheres"][0]["pose"]["position"]
    assert [sphere[k] for k in "xyz"] == pytest.approx([float(row[f"x_{j}"]) for j in range(3)], abs=1e-12)
    delta = load_scenario(resolve_scenario("ex2")).agent(4).displacement
    cube = entity["cubes"][0]["pose"]["position"]
    assert [cube[k] for k in "xyz"] == pytest.approx([float(row[f"xi0_{j}"]) + delta[j] for j in range(3)])
    # The errors as plain JSON plots, one per follower per instant, equal to log.csv's.
    errors = topics["/follower/4/errors"]
    assert len(errors) == len(instants)
    assert errors[-1][3]["formation_error"] == pytest.approx(float(row["formation_error"]))
    inputs = topics["/follower/4/input"][-1][3]
    assert inputs["lower"] == [-4.0, -0.5, -0.5, -0.1] and len(inputs["u"]) == 4
    assert topics["/weights"] and all(isinstance(v, float) for v in topics["/weights"][-1][3].values())
    # The fault event and the stop reason as foxglove.Log, at their run times.
    logs = topics["/events"]
    assert [entry[0] for entry in logs] == ["foxglove.Log", "foxglove.Log"]
    assert logs[0][2] == 1_000_000_000 and "fault set on 1-2" in logs[0][3]["message"]
    assert logs[0][3]["level"] == 3 and "end of run" in logs[1][3]["message"]


def test_a_directory_without_a_run_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert export_main(["mcap", str(tmp_path)]) == 2
    assert "no log.csv" in capsys.readouterr().out
