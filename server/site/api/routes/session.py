"""``/api/session``: read the session; change the scheme or gains live (token required).

Thin over :class:`cohaptic.site.session_control.SessionControl`: a bad field is a 422
naming it, gains the analysis finds unstable a 409 with the spectral radius (unless
``force``), a change some site refused a 409 and one that cannot reach every site (a link
down, a vote missing) a 503 with the reason; an accepted change is applied at every site
at one tick.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Request, Response

from ....engine.errors import SessionError
from ..auth import require_token
from ..json_out import json_response
from ...session_control import ChangeRefused, UnstableChange

if TYPE_CHECKING:
    from ..context import SiteContext

__all__ = ["router", "session_document"]

router = APIRouter(tags=["session"])


async def session_document(ctx: SiteContext) -> dict[str, Any]:
    """The ``GET /api/session`` document; its parts are built once per session object
    (:attr:`SiteRuntime.fingerprint`)."""
    rt = ctx.runtime
    doc = {"site": rt.site_id, "fingerprint": rt.fingerprint, "session": rt.session_document()}
    if ctx.schedule_follower is not None:       # --schedule: the row in force and why
        doc["schedule"] = ctx.schedule_follower.status()
    return doc


# async, and answered before FastAPI for plain GETs: see routes/health.py
@router.get("/api/session")
async def get_session(request: Request) -> Response:
    """The session in force (with its fingerprint)."""
    return json_response(await session_document(request.app.state.ctx))


def _run(fn: Any, *args: Any) -> dict:
    try:
        return fn(*args)
    except SessionError as exc:
        raise HTTPException(422, {"field": exc.field, "problem": exc.problem}) from None
    except UnstableChange as exc:
        raise HTTPException(409, {"error": "unstable", "spectral_radius": exc.spectral_radius,
                                  "delta": exc.delta, "configuration": exc.configuration,
                                  "message": str(exc)}) from None
    except ChangeRefused as exc:
        raise HTTPException(exc.status, {"error": "not_agreed", "reason": exc.reason,
                                         "message": str(exc)}) from None


@router.put("/api/session/scheme", dependencies=[Depends(require_token)])
def put_scheme(request: Request, body: dict = Body(..., examples=[{"scheme": "predictive"}])) -> dict:
    """Change the scheme live on every site (validated, then flooded to peers)."""
    extra = sorted(set(body) - {"scheme"})
    if extra:
        raise HTTPException(422, {"field": extra[0], "problem": "unknown field"})
    if "scheme" not in body:
        raise HTTPException(422, {"field": "scheme", "problem": "missing"})
    return _run(request.app.state.ctx.session_control.change_scheme, body["scheme"])


@router.put("/api/session/gains", dependencies=[Depends(require_token)])
def put_gains(request: Request, body: dict = Body(..., examples=[
        {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 40.0, "force": False}])) -> dict:
    """Change gains live (refused if unstable unless ``force``)."""
    force = body.get("force", False)
    if not isinstance(force, bool):
        raise HTTPException(422, {"field": "force", "problem": "must be true or false"})
    return _run(request.app.state.ctx.session_control.change_gains, body, force)
