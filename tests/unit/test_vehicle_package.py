"""Structure of the sim.vehicle package: its import boundary, its size limits, and the consistency of its
tables (every streamed message has an encoder, every command handler is a known MAV_CMD)."""

from __future__ import annotations

import ast
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.commands import COMMAND_HANDLERS
from sim.vehicle.microservices import MESSAGE_HANDLERS
from sim.vehicle.telemetry import ENCODERS, STREAM_DEFAULT_HZ

PACKAGE = Path(__file__).resolve().parents[2] / "sim" / "vehicle"
MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 400


def _modules() -> list[Path]:
    return sorted(PACKAGE.glob("*.py"))


def test_the_vehicle_imports_neither_the_agents_nor_the_bridge() -> None:
    # the vehicle and the bridge are two independent sides of one protocol: a shared bug must not cancel out
    for path in _modules():
        roots = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                roots |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                roots.add(node.module.split(".")[0])
        assert not roots & {"agents", "bridge"}, path


def test_modules_and_classes_stay_small() -> None:
    for path in _modules():
        text = path.read_text()
        assert len(text.splitlines()) <= MAX_MODULE_LINES, path
        for node in ast.parse(text).body:
            if isinstance(node, ast.ClassDef):
                assert node.end_lineno - node.lineno + 1 <= MAX_CLASS_LINES, (path, node.name)


def test_every_streamed_message_has_an_encoder_and_handlers_are_known_ids() -> None:
    assert set(STREAM_DEFAULT_HZ) <= set(ENCODERS)
    known_commands = {value for name, value in vars(mavlink2).items() if name.startswith("MAV_CMD_")}
    assert set(COMMAND_HANDLERS) <= known_commands
    known_messages = {cls.msgname for cls in mavlink2.mavlink_map.values()}
    assert set(MESSAGE_HANDLERS) <= known_messages
