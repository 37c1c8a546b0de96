"""Scenario files: built-in names, paths, and reading a file safely before it is parsed."""

from __future__ import annotations

import tomllib
from pathlib import Path

from agents.errors import ScenarioError
from agents.scenario.limits import MAX_FILE_BYTES
from agents.scenario.model import Scenario
from agents.scenario.parse import parse_scenario

BUILTIN_SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
"""The scenarios shipped inside the package (the paper's examples, the field template); ``deploy/scenarios/``
links to them, so the copy a user edits and the one ``swarm reproduce ex2`` runs are the same file."""


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (``ex1``, ``ex2``, ...)."""
    return sorted(p.stem for p in BUILTIN_SCENARIO_DIR.glob("*.toml"))


def resolve_scenario(name_or_path: str | Path) -> Path:
    """A scenario file from a built-in name (``ex1``, ``ex2``, ...) or a path; raises ``ScenarioError`` if neither.

    A path wins over a name (``./ex2.toml`` is the user's file); a bare name without a file of that name is looked
    up among the built-in scenarios.
    """
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    named = BUILTIN_SCENARIO_DIR / f"{name_or_path}.toml"
    if not named.is_file():
        raise ScenarioError("<file>", f"no scenario named {str(name_or_path)!r} (built-in: "
                                      f"{', '.join(builtin_scenarios())}; or give a path to a .toml file)")
    return named


def load_scenario(source: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ``ScenarioError`` naming the key and the rule."""
    path = Path(source)
    try:
        if not path.exists():
            raise ScenarioError("<file>", f"scenario file {path} does not exist")
        if not path.is_file():  # a directory, or a FIFO that would block the read for ever
            raise ScenarioError("<file>", f"{path} is not a regular file")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError("<file>", f"{path} is larger than {MAX_FILE_BYTES} bytes (a resource limit)")
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError("<file>", f"{path} is not UTF-8 text (TOML must be): {exc.reason} at byte "
                                      f"{exc.start}") from None
    except OSError as exc:
        raise ScenarioError("<file>", f"{path} cannot be read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<file>", f"{path} is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError("<file>", f"{path} nests too deeply") from None
    return parse_scenario(data, source_path=str(path))

