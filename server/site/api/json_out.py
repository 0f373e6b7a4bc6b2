"""JSON responses for the read endpoints: fast (no re-encoding walk) and always valid.

A diverged VE can hold NaN or infinite numbers; JSON has no spelling for them, so they
go out as ``null`` rather than failing the request: a site that went unstable must
still answer ``/api/state`` so that one can see what happened.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi.responses import Response

from ...jsonsafe import finite_or_none

__all__ = ["json_response", "json_bytes", "finite_or_none", "MEDIA_TYPE"]

MEDIA_TYPE = "application/json"


def json_bytes(doc: Any) -> bytes:
    """``doc`` as compact JSON (UTF-8), non-finite numbers as null."""
    try:
        body = json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except ValueError:
        body = json.dumps(finite_or_none(doc), separators=(",", ":"), allow_nan=False)
    return body.encode("utf-8")


def json_response(doc: Any, status_code: int = 200) -> Response:
    """``doc`` as a JSON response, encoded by :func:`json_bytes` (as the fast read path
    encodes it, :mod:`cohaptic.site.api.fast_reads`: both answers are the same bytes)."""
    return Response(json_bytes(doc), status_code=status_code, media_type=MEDIA_TYPE)
