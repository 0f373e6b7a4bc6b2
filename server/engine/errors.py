"""Typed errors of the engine, in one place (python-control's ``exception.py`` habit)."""

from __future__ import annotations

__all__ = ["CohapticError", "SessionError", "PacketError"]


class CohapticError(Exception):
    """Base class of every error cohaptic raises on purpose."""


class SessionError(CohapticError, ValueError):
    """A session file or object is invalid; the message names the offending field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class PacketError(CohapticError, ValueError):
    """A peer packet could not be decoded; ``reason`` is a short machine-readable tag
    (``size``, ``version``, ``non_finite``, ...) used to count rejections by reason."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")
