"""The unit tier is pure: a unit test that opens a network socket or starts a process fails.

Sockets are refused at ``connect``/``bind``/``sendto`` (creating one is harmless: asyncio
makes a socket pair for its own wake-ups), processes at ``subprocess.Popen``,
``os.fork``/``os.posix_spawn`` and ``multiprocessing``'s start. Such tests belong in
``tests/system``.
"""

from __future__ import annotations

import multiprocessing.process
import os
import socket
import subprocess
from typing import Any, Iterator

import pytest


class UnitTierViolation(AssertionError):
    """A unit test reached for the network or a process."""


def _refuse(what: str) -> Any:
    def refused(*_args: Any, **_kwargs: Any) -> Any:
        raise UnitTierViolation(f"a unit test may not {what}: move it to tests/system")
    return refused


def _network(address: Any) -> bool:
    """AF_UNIX pairs and asyncio's self-pipe stay allowed; an (host, port) address is not."""
    return isinstance(address, tuple)


@pytest.fixture(autouse=True)
def _unit_tier_is_pure(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    real_connect, real_bind, real_sendto = socket.socket.connect, socket.socket.bind, socket.socket.sendto

    def connect(self: socket.socket, address: Any) -> Any:
        if _network(address):
            raise UnitTierViolation("a unit test may not connect a socket: move it to tests/system")
        return real_connect(self, address)

    def bind(self: socket.socket, address: Any) -> Any:
        if _network(address):
            raise UnitTierViolation("a unit test may not bind a socket: move it to tests/system")
        return real_bind(self, address)

    def sendto(self: socket.socket, *args: Any) -> Any:
        if _network(args[-1]):
            raise UnitTierViolation("a unit test may not send a datagram: move it to tests/system")
        return real_sendto(self, *args)

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "bind", bind)
    monkeypatch.setattr(socket.socket, "sendto", sendto)
    monkeypatch.setattr(subprocess.Popen, "__init__", _refuse("start a process"))
    monkeypatch.setattr(os, "fork", _refuse("fork"))
    monkeypatch.setattr(os, "posix_spawn", _refuse("spawn a process"))
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", _refuse("start a process"))
    yield
