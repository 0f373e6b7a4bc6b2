"""The streaming recording writer (a real file in tmp_path; a full disk injected)."""

from __future__ import annotations

import errno

import numpy as np
import pytest

from cohaptic.engine.trace import read_csv, write_csv
from cohaptic.site.recording_writer import MAX_QUEUED_ROWS, RecordingDiskFull, RecordingWriter

COLUMNS = ["t", "x", "y"]


def _rows(n: int, start: int = 0) -> list[tuple[float, ...]]:
    return [(k * 1e-3, k * 0.1234567891, -k / 3.0) for k in range(start, start + n)]


class FullDisk:
    """A file that takes ``room`` bytes, writes the part of a write that fits, then
    raises ENOSPC (what a full disk does to a buffered write)."""

    def __init__(self, path, room: int) -> None:
        self.fh = open(path, "w", encoding="ascii")
        self.room = room

    def write(self, text: str) -> int:
        fits = text[:max(0, self.room)]
        self.fh.write(fits)
        self.fh.flush()
        self.room -= len(fits)
        if len(fits) < len(text):
            raise OSError(errno.ENOSPC, "No space left on device")
        return len(text)

    def flush(self) -> None:
        self.fh.flush()

    def fileno(self) -> int:
        return self.fh.fileno()

    def close(self) -> None:
        self.fh.close()


def test_rows_stream_in_the_trace_format(tmp_path):
    w = RecordingWriter(tmp_path / "a.csv", COLUMNS)
    for k in range(10):
        w.put(_rows(100, 100 * k))
    done = w.close()
    assert done["rows"] == 1000 and done["lost_rows"] == 0
    cols, _ = read_csv(tmp_path / "a.csv")
    write_csv(tmp_path / "b.csv", COLUMNS, np.asarray(_rows(1000)))
    assert cols == COLUMNS and (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_a_full_disk_keeps_every_whole_row_written(tmp_path):
    path = tmp_path / "full.csv"
    w = RecordingWriter(path, COLUMNS, opener=lambda p: FullDisk(p, 5000))
    for k in range(50):
        w.put(_rows(20, 20 * k))
    with pytest.raises(RecordingDiskFull) as err:
        w.close()
    kept = err.value.rows_kept
    assert 0 < kept < 1000 and "disk is full" in str(err.value)
    assert err.value.lost_rows == 1000 - kept
    cols, table = read_csv(path)                       # readable, whole rows only
    assert cols == COLUMNS and table.shape == (kept, 3)
    assert np.allclose(table, np.asarray(_rows(kept)), rtol=1e-8)
    assert path.read_text().endswith("\n")


def test_memory_is_bounded_and_the_cap_holds(tmp_path):
    w = RecordingWriter(tmp_path / "c.csv", COLUMNS, max_rows=150)
    w.put(_rows(100))
    w.put(_rows(100, 100))
    assert w.queued_rows() <= MAX_QUEUED_ROWS
    assert w.close()["rows"] == 150
