"""JSON has no spelling for NaN or infinity: a diverged run or VE reports them as null.

One home for the rule, used by ``cohaptic simulate --json`` and the site's read endpoints
(an unstable run must still print valid JSON; an unstable site must still answer).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["finite_or_none"]


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (in nested dicts, lists, tuples) as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj
