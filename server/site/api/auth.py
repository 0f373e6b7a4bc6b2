"""The write endpoints' guard: ``Authorization: Bearer <session token>``, constant time."""

from __future__ import annotations

from fastapi import Header, HTTPException, Request

from ...security.tokens import bearer_token, token_matches

__all__ = ["require_token"]


def require_token(request: Request, authorization: str | None = Header(default=None)) -> None:
    ctx = request.app.state.ctx
    if not token_matches(ctx.token, bearer_token(authorization)):
        ctx.runtime.rejected["api:token"] += 1
        raise HTTPException(401, "a valid session token is required (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})
