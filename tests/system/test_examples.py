"""The scripts in ``examples/`` run as a user would run them (a fresh interpreter, bounded
time, output in a temporary directory) and do what they say: the simulation writes a
trace and readable plots of a stable run, the gain design improves the objective and
writes a session that loads, the offline viewer serves its page while the simulation
advances in real time."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.trace import read_csv

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
pytestmark = pytest.mark.timeout(300)


def _run(script: str, *args: str, cwd: Path, timeout_s: float = 240.0) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_simulate_and_plot_writes_a_stable_trace_and_its_plots(tmp_path):
    out = _run("simulate_and_plot.py", str(tmp_path / "sim"), "--duration-s", "3",
               cwd=tmp_path)
    assert "stable: True" in out
    columns, table = read_csv(tmp_path / "sim" / "trace.csv")
    assert table.shape[0] == 3000 and "box3_y_m" in columns       # 3 s at 1 kHz, three sites
    assert np.ptp(table[:, columns.index("box1_y_m")]) > 1e-3     # the box was pushed
    for name in ("positions.png", "forces.png"):
        png = (tmp_path / "sim" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_optimise_gains_improves_the_objective_and_writes_a_loadable_session(tmp_path):
    out = _run("optimise_gains.py", str(tmp_path / "gains.toml"), "--maxiter", "8",
               cwd=tmp_path)
    m = re.search(r"objective ([\d.]+) -> ([\d.]+) \(feasible: True", out)
    assert m, out
    assert float(m.group(2)) < float(m.group(1))
    designed = load_session(str(tmp_path / "gains.toml"))
    preset = load_session("two-user-ff-prediction")
    assert designed.links[0].rtt_s == pytest.approx(0.144)
    assert designed.gains(1, 2) != preset.gains(1, 2)


def test_offline_viewer_serves_its_page_while_the_simulation_runs(tmp_path):
    out = _run("offline_viewer.py", "--seconds", "3", cwd=tmp_path, timeout_s=120.0)
    assert "page served: HTTP 200" in out
    simulated = float(re.search(r"simulated ([\d.]+) s in 3 s", out).group(1))
    assert simulated > 1.5          # real time, within what a loaded machine allows
