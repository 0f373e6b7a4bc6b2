"""``POST /api/recording/start|stop``: record this site's trace (token required).

The file is the simulator's trace format (``cohaptic.engine.trace``: one CSV row per
control period, loadable with ``np.genfromtxt(path, delimiter=",", names=True)``), for
this site's columns. Files go into the site's recordings folder (``out/recordings``
under the working directory); a client may choose only the file name. With a ``trial``
in the body the recording starts (and ``stop`` stops it) at every site at one agreed
tick (:mod:`cohaptic.site.trials`). Rows stream to the file while recording
(:mod:`cohaptic.site.recording_writer`); a full disk keeps the whole rows written and the
stop answers 507 with how many.
"""

from __future__ import annotations

import re
import time
from typing import Any

from fastapi import APIRouter, Body, Depends, HTTPException, Request

from ..auth import require_token
from ...runtime import RecordingDiskFull, RecordingWriteError, SiteRuntimeError

__all__ = ["router"]

router = APIRouter(tags=["recording"])

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,100}\.csv$")


def _trial(request: Request, action: str, trial: Any) -> dict:
    """A trial recording at every site (:mod:`cohaptic.site.trials`)."""
    from ...trials import TrialError

    trials = getattr(request.app.state, "trials", None)
    if trials is None:
        raise HTTPException(409, "this site records no trials (no peer bridge)")
    if trial is not None and not isinstance(trial, str):
        raise HTTPException(422, {"field": "trial", "problem": "a trial id (string)"})
    try:
        return trials.request(action, trial or None)
    except TrialError as exc:
        raise HTTPException(exc.status, str(exc)) from None


@router.get("/api/recording")
def recording_status(request: Request) -> dict:
    """The trial recording now and the last one written (no token: a read)."""
    trials = getattr(request.app.state, "trials", None)
    return trials.status() if trials is not None else {"trial": None}


@router.post("/api/recording/start", dependencies=[Depends(require_token)])
def start(request: Request, body: dict | None = Body(default=None)) -> dict:
    """Start recording this site's trace to a file."""
    ctx = request.app.state.ctx
    rt = ctx.runtime
    body = body or {}
    if "trial" in body:
        return _trial(request, "start", body["trial"])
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
    """Stop recording; the file and its row count (a trial: at every site)."""
    trials = getattr(request.app.state, "trials", None)
    if trials is not None and trials.trial is not None:
        return _trial(request, "stop", None)
    try:
        return request.app.state.ctx.runtime.recording_stop()
    except RecordingWriteError as exc:
        status = 507 if isinstance(exc, RecordingDiskFull) else 500
        raise HTTPException(status, {"error": "disk_full" if status == 507 else "write_failed",
                                     "path": str(exc.path), "rows_kept": exc.rows_kept,
                                     "lost_rows": exc.lost_rows, "message": str(exc)}) from None
    except SiteRuntimeError as exc:
        raise HTTPException(409, str(exc)) from None
