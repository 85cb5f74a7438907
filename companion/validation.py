"""Range checks shared by the config sections' dataclasses."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable

logger = logging.getLogger(__name__)


def check_ranges(section: str, obj: object, specs: Iterable[tuple[str, float, float]]) -> None:
    """Each (name, lo, hi): ``obj.name`` is a real number (not a bool) within [lo, hi], else
    ValueError naming ``section.name``."""
    for name, lo, hi in specs:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or not lo <= v <= hi:
            raise ValueError(f"{section}.{name}: must be a number in [{lo}, {hi}], got {v!r}")
