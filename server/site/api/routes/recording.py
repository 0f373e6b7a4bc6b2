"""``POST /api/recording/start|stop``: record this site's trace (token required).

The file is the simulator's trace format (``cohaptic.engine.trace``: one CSV row per
control period, loadable with ``np.genfromtxt(path, delimiter=",", names=True)``), for
this site's columns. Files go into the site's recordings folder (``out/recordings``
under the working directory); a client may choose only the file name.
"""

from __future__ import annotations

import re
import time

from fastapi import APIRouter, Body, Depends, HTTPException, Request

from ..auth import require_token
from ...runtime import SiteRuntimeError

__all__ = ["router"]

router = APIRouter(tags=["recording"])

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,100}\.csv$")


@router.post("/api/recording/start", dependencies=[Depends(require_token)])
def start(request: Request, body: dict | None = Body(default=None)) -> dict:
    """Start recording this site's trace to a file."""
    ctx = request.app.state.ctx
    rt = ctx.runtime
    body = body or {}
    name = body.get("name") or f"site{rt.site_id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.csv"
    if not isinstance(name, str) or not _NAME.match(name):
        raise HTTPException(422, {"field": "name", "problem": "a file name like run-1.csv "
                                  "(letters, digits, _ . -; no folders)"})
    ctx.recordings_dir.mkdir(parents=True, exist_ok=True)
    path = (ctx.recordings_dir / name).resolve()
    try:
        rt.recording_start(str(path))
    except SiteRuntimeError as exc:
        raise HTTPException(409, str(exc)) from None
    return {"recording": True, "path": str(path)}


@router.post("/api/recording/stop", dependencies=[Depends(require_token)])
def stop(request: Request) -> dict:
    """Stop recording; the file and its row count."""
    try:
        return request.app.state.ctx.runtime.recording_stop()
    except SiteRuntimeError as exc:
        raise HTTPException(409, str(exc)) from None
