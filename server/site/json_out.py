"""JSON responses for the read endpoints: fast (no re-encoding walk) and always valid.

A diverged VE can hold NaN or infinite numbers; JSON has no spelling for them, so they
go out as ``null`` rather than failing the request: a site that went unstable must
still answer ``/api/state`` so that one can see what happened.
"""

from __future__ import annotations

import json
import math
from typing import Any

from fastapi.responses import Response

__all__ = ["json_response", "finite_or_none"]


def finite_or_none(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def json_response(doc: Any, status_code: int = 200) -> Response:
    try:
        body = json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except ValueError:
        body = json.dumps(finite_or_none(doc), separators=(",", ":"), allow_nan=False)
    return Response(body, status_code=status_code, media_type="application/json")
