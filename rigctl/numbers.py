"""The one test of a number read from a TOML file, for every checker of the project's
files (configurations, profiles, sequences). It imports nothing of the project."""

from __future__ import annotations

import math
from typing import Any


def finite_number(value: Any) -> float | None:
    """``value`` as a finite float, None if it is not a finite number (booleans are not)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None
