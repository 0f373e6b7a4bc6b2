"""A wheel of the project installs with no warning and serves the dashboard and device page.

The wheel is built from this checkout and installed, not editable, into a fresh venv whose
dependencies come from the test venv's site-packages (a path entry: the test venv's own
editable install of this checkout is not activated there), and a site is started from it
outside the repository, so only package data can give it its web assets and presets.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import httpx
import pytest

from site_helpers import REPO, TOKEN, free_port, wait_until

pytestmark = pytest.mark.timeout(600)


def _build_wheel(out: Path) -> tuple[Path, str]:
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(out),
                           str(REPO)], capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr
    return next(out.glob("cohaptic-*.whl")), done.stdout + done.stderr


def _fresh_venv(where: Path) -> Path:
    venv.EnvBuilder(with_pip=False).create(where)
    python = where / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # the test venv's dependencies, as a plain path entry (its .pth files are not run)
    Path(purelib, "test-venv-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python


def _warnings(log: str) -> list[str]:
    """The build's and the install's warnings; pip's notes on this machine's package index
    locations are about the index, not about the package."""
    return [line for line in log.splitlines()
            if "warning" in line.lower() and not line.lstrip().startswith("WARNING: Location '")]


def test_the_wheel_installs_without_warnings_and_its_site_serves_the_pages(tmp_path: Path) -> None:
    wheel, build_log = _build_wheel(tmp_path / "dist")
    assert not _warnings(build_log), build_log
    python = _fresh_venv(tmp_path / "venv")
    done = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "--no-deps", "--no-index", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and not _warnings(done.stdout + done.stderr), \
        done.stdout + done.stderr
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    where = subprocess.run([str(python), "-c", "import cohaptic; print(cohaptic.__file__)"],
                           cwd=run_dir, capture_output=True, text=True, check=True).stdout
    assert str(REPO) not in where and "site-packages" in where, where
    (run_dir / "token").write_text(TOKEN + "\n")
    port = free_port()
    log = run_dir / "site.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen([str(python), "-m", "cohaptic.cli", "site", "--session",
                                 "two-user-prediction", "--site", "1", "--api-port", str(port),
                                 "--no-viewer", "--token-file", "token"], cwd=run_dir,
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as client:
            def healthy() -> bool:
                assert proc.poll() is None, log.read_text()
                try:
                    return client.get("/api/health").status_code == 200
                except httpx.HTTPError:
                    return False
            wait_until(healthy, 120, f"the wheel's site never answered:\n{log.read_text()}", 0.2)
            index, device = client.get("/"), client.get("/device.html")
            assert index.status_code == 200 and "<html" in index.text.lower()
            assert device.status_code == 200 and "device" in device.text.lower()
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
