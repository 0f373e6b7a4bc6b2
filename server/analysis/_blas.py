"""One BLAS thread for the analysis's small dense matrices (≤ ~250 states).

Why: at this size a second OpenBLAS thread buys nothing, and on a shared, loaded 2-core
machine its spin-waiting made one evaluation about 4× slower (0.40 s vs 0.10 s median,
measured). Re-entrant: nested uses cost nothing.
"""

from __future__ import annotations

import functools
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

__all__ = ["single_blas_thread", "one_blas_thread"]

F = TypeVar("F", bound=Callable[..., Any])
_depth = 0


@contextmanager
def single_blas_thread() -> Iterator[None]:
    global _depth
    if _depth:
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1
        return
    from threadpoolctl import threadpool_limits

    _depth = 1
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        _depth = 0


def one_blas_thread(fn: F) -> F:
    """Decorator form of :func:`single_blas_thread`."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with single_blas_thread():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
