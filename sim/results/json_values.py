"""Values as plain JSON for the project's results files (summary.json, benchmark results), with no heavy imports."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON: non-finite floats as None (JSON has no NaN or infinity), numpy scalars as numbers,
    tuples as lists, keys and paths as strings. The one converter of the project's results files."""
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
