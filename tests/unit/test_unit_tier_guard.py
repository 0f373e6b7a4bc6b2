"""The unit tier's guard (conftest.py) refuses what makes a test a system test."""

from __future__ import annotations

import multiprocessing
import socket
import subprocess
import sys

import pytest

from conftest import UnitTierViolation


def test_a_socket_pair_is_allowed_but_a_network_address_is_not() -> None:
    a, b = socket.socketpair()
    a.sendall(b"x")
    assert b.recv(1) == b"x"
    a.close(), b.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        with pytest.raises(UnitTierViolation):
            s.bind(("127.0.0.1", 0))
        with pytest.raises(UnitTierViolation):
            s.sendto(b"x", ("127.0.0.1", 9))
        with pytest.raises(UnitTierViolation):
            s.connect(("127.0.0.1", 9))


def test_a_process_is_refused() -> None:
    with pytest.raises(UnitTierViolation):
        subprocess.run([sys.executable, "-c", "pass"])
    with pytest.raises(UnitTierViolation):
        multiprocessing.get_context("spawn").Process(target=print).start()


def test_no_two_test_files_share_a_name_across_the_tiers() -> None:
    """pytest imports test files by their base name (rootdir mode): two alike would stop
    the whole run at collection."""
    from collections import Counter
    from pathlib import Path

    tests = Path(__file__).resolve().parents[1]
    names = Counter(p.name for p in tests.rglob("test_*.py"))
    assert not [n for n, k in names.items() if k > 1]
