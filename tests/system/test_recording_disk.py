"""A recording on a full disk: a real site records into a tiny tmpfs mounted for the test
(root only; skipped otherwise). The stop answers 507 with the rows kept, and the file holds
exactly those whole rows, readable as a trace."""

from __future__ import annotations

import os
import subprocess
import time

import pytest

from cohaptic.engine.trace import read_csv
from site_helpers import site_process, wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def tiny_disk(tmp_path):
    where = tmp_path / "out" / "recordings"
    where.mkdir(parents=True)
    got = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)],
                         capture_output=True, text=True)
    if got.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {got.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_a_full_disk_keeps_the_rows_and_stop_answers_507(tmp_path, tiny_disk):
    with site_process(tmp_path, session="two-user-prediction", site=1, device="sim") as sp:
        r = sp.post("/api/recording/start", {"name": "full.csv"})
        assert r.status_code == 200, r.text
        path = tiny_disk / "full.csv"
        # 64 kB holds about 1.3 s of rows at 1 kHz: wait until the disk has no block left,
        # then long enough for the writer's next rows to meet the full disk
        wait_until(lambda: path.exists() and os.statvfs(tiny_disk).f_bavail == 0, 30.0,
                   "the disk never filled")
        time.sleep(1.0)
        r = sp.post("/api/recording/stop")
        assert r.status_code == 507, r.text
        detail = r.json()["detail"]
        assert detail["error"] == "disk_full" and "disk is full" in detail["message"]
        kept = detail["rows_kept"]
        columns, table = read_csv(path)
        assert kept > 10 and table.shape[0] == kept and len(columns) == table.shape[1]
        assert path.read_text().endswith("\n")
        print(f"64 kB disk: stop {r.status_code}, {kept} whole rows kept, "
              f"{detail['lost_rows']} lost after it")
        # the site goes on
        assert sp.get("/api/health")["status"] == "ok"
