"""A recording streamed to disk by a writer thread: bounded memory, whole rows, a full disk survived.

The main process hands over each batch of trace rows it drains from the loop's ring
(:meth:`RecordingWriter.put`, never blocking); the writer thread formats and appends them
in the trace format (``cohaptic.engine.trace``: a header line, then ``%.9g`` values
separated by commas, one row per control period). At most :data:`MAX_QUEUED_ROWS` rows
wait in memory; past that a batch is dropped and counted lost. A write that fails (a full
disk: ``ENOSPC``) truncates the file back to the last whole row, so every row written so
far is kept and readable, and the recording stops there: :meth:`close` then raises
:class:`RecordingDiskFull` with what was kept.
"""

from __future__ import annotations

import errno
import os
import queue
import threading
from pathlib import Path
from typing import IO, Any, Callable, Sequence

from ..engine.errors import CohapticError

__all__ = ["RecordingWriter", "RecordingDiskFull", "RecordingWriteError", "MAX_QUEUED_ROWS"]

MAX_QUEUED_ROWS = 20_000          # 20 s at 1 kHz waiting for the disk, ~6 MB of tuples
CLOSE_TIMEOUT_S = 30.0


class RecordingWriteError(CohapticError):
    """The recording could not be written (``rows_kept`` whole rows are in the file)."""

    def __init__(self, path: Path, rows_kept: int, lost_rows: int, reason: str) -> None:
        self.path, self.rows_kept, self.lost_rows, self.reason = path, rows_kept, lost_rows, reason
        super().__init__(f"recording {path}: {reason}; the {rows_kept} whole rows written "
                         "before it are kept")


class RecordingDiskFull(RecordingWriteError):
    """The disk filled up (``ENOSPC`` or ``EDQUOT``) while recording."""


class RecordingWriter:
    """One recording file and the thread that writes it."""

    def __init__(self, path: str | Path, columns: Sequence[str], *, max_rows: int | None = None,
                 opener: Callable[[Path], IO[str]] | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.max_rows = max_rows
        self.rows = 0                 # whole rows in the file
        self.lost = 0                 # rows dropped (queue full, past the cap, after a failure)
        self.bytes = 0
        self.error: OSError | None = None
        self._fmt = ",".join(["%.9g"] * len(self.columns)) + "\n"
        self._queued = 0
        self._lock = threading.Lock()
        self._q: queue.SimpleQueue[list[tuple[float, ...]] | None] = queue.SimpleQueue()
        opener = opener or (lambda p: open(p, "w", encoding="ascii", newline="\n"))
        self._fh = opener(self.path)          # a missing folder fails here, at start
        self._write(",".join(self.columns) + "\n", rows=0)
        self._thread = threading.Thread(target=self._run, name=f"recording {self.path.name}",
                                        daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- the producer's side
    def put(self, rows: list[tuple[float, ...]]) -> None:
        """Queue ``rows`` for the file (never blocks; dropped and counted past the bound)."""
        if not rows:
            return
        with self._lock:
            if self.error is not None or self._queued + len(rows) > MAX_QUEUED_ROWS:
                self.lost += len(rows)
                return
            self._queued += len(rows)
        self._q.put(rows)

    def queued_rows(self) -> int:
        """Rows waiting for the writer (bounded by :data:`MAX_QUEUED_ROWS`)."""
        return self._queued

    def close(self) -> dict[str, Any]:
        """Write what is queued, close the file, stop the thread; what was written.
        Raises :class:`RecordingDiskFull` (or :class:`RecordingWriteError`) if a write
        failed: the whole rows before it stay in the file."""
        self._q.put(None)
        self._thread.join(CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            raise RecordingWriteError(self.path, self.rows, self.lost,
                                      f"the disk did not take the rows within {CLOSE_TIMEOUT_S:g} s")
        err = self.error
        if err is not None:
            kind = RecordingDiskFull if err.errno in (errno.ENOSPC, errno.EDQUOT) else RecordingWriteError
            reason = ("the disk is full" if kind is RecordingDiskFull
                      else f"writing failed ({err.strerror or err})")
            raise kind(self.path, self.rows, self.lost, reason)
        return {"path": str(self.path), "rows": self.rows, "lost_rows": self.lost,
                "bytes": self.bytes}

    # ---------------------------------------------------------------- the writer thread
    def _run(self) -> None:
        while True:
            rows = self._q.get()
            if rows is None:
                break
            with self._lock:
                self._queued -= len(rows)
            if self.error is not None:
                self.lost += len(rows)
                continue
            if self.max_rows is not None:
                room = max(0, self.max_rows - self.rows)
                if room < len(rows):
                    self.lost += len(rows) - room
                    rows = rows[:room]
            if rows:
                fmt = self._fmt
                self._write("".join(fmt % r for r in rows), rows=len(rows))
        self._finish()

    def _write(self, text: str, rows: int) -> None:
        """Append ``text`` (``rows`` whole rows) and flush; on failure, cut the file back
        to the last whole row and stop writing."""
        if self.error is not None:
            self.lost += rows
            return
        try:
            self._fh.write(text)
            self._fh.flush()
        except OSError as exc:
            self.error = exc
            self.lost += rows
            self._truncate()
            return
        self.rows += rows
        self.bytes += len(text)

    def _truncate(self) -> None:
        """Drop a partly written row (the file keeps ``self.bytes``: header + whole rows)."""
        try:
            fd = self._fh.fileno()
        except (OSError, ValueError, AttributeError):
            return
        try:
            os.ftruncate(fd, self.bytes)
        except OSError:
            pass

    def _finish(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:        # the buffered tail did not fit either
            if self.error is None:
                self.error = exc
            self._truncate_path()

    def _truncate_path(self) -> None:
        try:
            os.truncate(self.path, self.bytes)
        except OSError:
            pass
