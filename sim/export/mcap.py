"""A run as an MCAP file that Foxglove and PlotJuggler open (`swarm export mcap RUN_DIR`).

Topics (JSON messages, each channel with a JSON Schema; log time = the run's time t, from 0):

  /formation               foxglove.SceneUpdate: per MPC instant, the virtual leader (a sphere), each follower
                           (a sphere), its slot xi_0 + Delta_i (a translucent cube), the line between them, a label
  /follower/<i>/errors     {formation_error, leader_state_error, dynamics_error, displacement_error}: plots
  /follower/<i>/input      {u: [...], lower: [...], upper: [...], fallback, solve_ms}: inputs against their bounds
  /weights                 {"1-2": a_12(t), ...}: each edge's weight as the follower at its head last used it
  /events                  foxglove.Log: every fault change of events.jsonl, and the run's stop reason

Frames: everything is in ``world``, the paper's NWU frame (z up, as Foxglove's 3D panel expects). The schemas
are foxglove's own message schemas (https://docs.foxglove.dev/docs/visualization/message-schemas), written here
as JSON Schema with only the fields we send (Foxglove reads the rest as absent). log.csv and the tlogs stay.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from sim.export.rundir import ERROR_COLUMNS, RunData, read_run

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_SHAPE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_LINE = {"type": "object", "properties": {
    "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3}, "color": _COLOR}}
_TEXT = {"type": "object", "properties": {
    "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}}}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "spheres": {"type": "array", "items": _SHAPE}, "cubes": {"type": "array", "items": _SHAPE},
            "lines": {"type": "array", "items": _LINE}, "texts": {"type": "array", "items": _TEXT}}}}},
}
"""foxglove.SceneUpdate (the fields sent)."""
LOG_SCHEMA = {
    "title": "foxglove.Log", "type": "object",
    "properties": {"timestamp": _TIME, "level": {"type": "integer"}, "message": {"type": "string"},
                   "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}},
}
"""foxglove.Log; level 2 = INFO, 3 = WARNING."""

LOG_INFO, LOG_WARNING = 2, 3
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def _stamp(t_s: float) -> dict[str, int]:
    ns = max(0, round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _point(xyz: tuple[float, float, float]) -> dict[str, float]:
    return {"x": xyz[0], "y": xyz[1], "z": xyz[2]}


def _color(agent: int, alpha: float = 1.0) -> dict[str, float]:
    r, g, b = _PALETTE[(agent - 1) % len(_PALETTE)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def _finite(value: float) -> float | None:
    """JSON has no NaN: an absent value (a weight before its first message) is null."""
    return value if math.isfinite(value) else None


def scene_update(run: RunData, t_s: float, rows: list[Any]) -> dict[str, Any]:
    """The foxglove.SceneUpdate of one MPC instant: ``rows`` are log.csv's rows at ``t_s``."""
    stamp = _stamp(t_s)
    entities = []
    for row in rows:
        position, slot = run.position(row), run.slot(row)
        entities.append({
            "timestamp": stamp, "frame_id": "world", "id": f"follower{row.agent}", "lifetime": _stamp(0.0),
            "frame_locked": False,
            "spheres": [{"pose": {"position": _point(position), "orientation": _IDENTITY},
                         "size": {"x": 0.4, "y": 0.4, "z": 0.4}, "color": _color(row.agent)}],
            "cubes": [{"pose": {"position": _point(slot), "orientation": _IDENTITY},
                       "size": {"x": 0.3, "y": 0.3, "z": 0.3}, "color": _color(row.agent, 0.35)}],
            "lines": [{"type": 0, "pose": {"position": _point((0, 0, 0)), "orientation": _IDENTITY},
                       "thickness": 0.03, "scale_invariant": False,
                       "points": [_point(position), _point(slot)], "color": _color(row.agent, 0.8)}],
            "texts": [{"pose": {"position": _point((position[0], position[1], position[2] + 0.4)),
                                "orientation": _IDENTITY}, "billboard": True, "font_size": 14.0,
                       "scale_invariant": True, "color": _color(row.agent), "text": str(row.agent)}],
        })
    if rows:
        entities.append({
            "timestamp": stamp, "frame_id": "world", "id": "leader", "lifetime": _stamp(0.0), "frame_locked": False,
            "spheres": [{"pose": {"position": _point(run.leader_position(rows[0])), "orientation": _IDENTITY},
                         "size": {"x": 0.25, "y": 0.25, "z": 0.25}, "color": {"r": 0, "g": 0, "b": 0, "a": 1}}],
            "cubes": [], "lines": [], "texts": []})
    return {"deletions": [], "entities": entities}


def event_log(event: dict[str, Any]) -> dict[str, Any]:
    """An events.jsonl fault event as a foxglove.Log."""
    t_s = event.get("t_s") if isinstance(event.get("t_s"), (int, float)) else 0.0
    edges = event.get("edges") if isinstance(event.get("edges"), list) else []
    changes = event.get("changes") or {}
    message = f"fault {event.get('op', '?')} on {','.join(map(str, edges)) or '-'}: {json.dumps(changes)}"
    return {"timestamp": _stamp(float(t_s)), "level": LOG_WARNING, "message": message, "name": "proxy",
            "file": "events.jsonl", "line": 0}


class _Topics:
    """The writer's channels, registered on first use."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}

    def write(self, topic: str, schema_name: str, schema: dict[str, Any], t_s: float, message: dict[str, Any]) -> None:
        if topic not in self.channels:
            if schema_name not in self.schemas:
                self.schemas[schema_name] = self.writer.register_schema(
                    schema_name, "jsonschema", json.dumps(schema).encode())
            self.channels[topic] = self.writer.register_channel(topic, "json", self.schemas[schema_name])
        ns = max(0, round(t_s * 1e9))
        self.writer.add_message(self.channels[topic], log_time=ns, publish_time=ns,
                                data=json.dumps(message, allow_nan=False).encode())


def _plain_schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties}


def write_mcap(run: RunData, path: Path) -> dict[str, int]:
    """Write ``run`` to ``path`` (module docstring); returns the message count per topic."""
    by_time: dict[float, list[Any]] = {}
    for row in run.rows:
        by_time.setdefault(row.t_s, []).append(row)
    errors_schema = _plain_schema("ado_swarm.Errors", {c: {"type": ["number", "null"]} for c in ERROR_COLUMNS})
    input_schema = _plain_schema("ado_swarm.Input", {
        "u": {"type": "array", "items": {"type": ["number", "null"]}}, "lower": {"type": "array"},
        "upper": {"type": "array"}, "fallback": {"type": "boolean"}, "solve_ms": {"type": ["number", "null"]}})
    weights_schema = _plain_schema("ado_swarm.Weights", {e.name: {"type": ["number", "null"]}
                                                         for e in run.scenario.edges})
    counts: dict[str, int] = {}
    with path.open("wb") as handle:
        writer = Writer(handle, compression=CompressionType.LZ4)
        writer.start(profile="", library="ado-swarm")
        topics = _Topics(writer)

        def put(topic: str, name: str, schema: dict[str, Any], t_s: float, message: dict[str, Any]) -> None:
            topics.write(topic, name, schema, t_s, message)
            counts[topic] = counts.get(topic, 0) + 1

        events = sorted(run.events, key=lambda e: float(e.get("t_s", 0.0)) if isinstance(
            e.get("t_s"), (int, float)) else 0.0)
        pending = list(events)
        for t_s in sorted(by_time):
            while pending and float(pending[0].get("t_s", 0.0) or 0.0) <= t_s:
                event = pending.pop(0)
                put("/events", "foxglove.Log", LOG_SCHEMA, float(event.get("t_s", 0.0) or 0.0), event_log(event))
            rows = by_time[t_s]
            put("/formation", "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, t_s, scene_update(run, t_s, rows))
            weights: dict[str, float | None] = {}
            for row in rows:
                spec = run.scenario.agent(row.agent)
                put(f"/follower/{row.agent}/errors", "ado_swarm.Errors", errors_schema, t_s,
                    {c: _finite(v) for c, v in row.errors.items()})
                put(f"/follower/{row.agent}/input", "ado_swarm.Input", input_schema, t_s, {
                    "u": [_finite(v) for v in row.input], "lower": [float(v) for v in spec.input_lower],
                    "upper": [float(v) for v in spec.input_upper], "fallback": row.fallback,
                    "solve_ms": _finite(row.solve_ms)})
                for name, value in row.weights.items():  # an edge's weight is in its head's row
                    if name.endswith(f"-{row.agent}") and math.isfinite(value):
                        weights[name] = value
            if weights:
                put("/weights", "ado_swarm.Weights", weights_schema, t_s, weights)
        end_s = max(by_time) if by_time else 0.0
        for event in pending:
            put("/events", "foxglove.Log", LOG_SCHEMA, float(event.get("t_s", end_s) or end_s), event_log(event))
        stop = run.summary.get("stop_reason")
        if stop:
            put("/events", "foxglove.Log", LOG_SCHEMA, end_s, {
                "timestamp": _stamp(end_s), "level": LOG_INFO, "message": f"run stopped: {stop}",
                "name": "launcher", "file": "summary.json", "line": 0})
        writer.finish()
    return counts


def export_run(directory: Path, out: Path | None = None, scenario: str | None = None) -> tuple[Path, dict[str, int]]:
    """`swarm export mcap`: ``directory``'s run to ``out`` (default ``<directory>/run.mcap``)."""
    run = read_run(directory, scenario)
    path = out or directory / "run.mcap"
    return path, write_mcap(run, path)
