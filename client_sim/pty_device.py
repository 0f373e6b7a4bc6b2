"""A device on a pseudo-terminal: the part every emulated serial board shares.

An emulator opens a pty pair, optionally points a stable name (``link``) at its slave side
the way udev's ``/dev/serial/by-id`` links do, runs its board in one thread, and closes the
pty on :meth:`PtyDevice.stop`, which the host sees exactly as an unplug.
"""

from __future__ import annotations

import os
import threading
import tty
from typing import TypeVar

__all__ = ["PtyDevice"]

_Self = TypeVar("_Self", bound="PtyDevice")


class PtyDevice:
    """Subclasses implement ``_run()`` (the board, until ``self._stop`` is set), reading
    and writing ``self._master``; ``path`` is what the host opens."""

    thread_name = "pty device"

    def _open_pty(self, link: str | None) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)                      # no echo, no line discipline
        os.set_blocking(self._master, False)
        self.tty_path = os.ttyname(self._slave)
        self.link = link
        if link:
            tmp = f"{link}.tmp{os.getpid()}"
            os.symlink(self.tty_path, tmp)
            os.replace(tmp, link)                    # atomic: a replug re-points the name
        self.path = link or self.tty_path

    def _run(self) -> None:
        raise NotImplementedError

    def start(self: _Self) -> _Self:
        """Run the board in its own thread; returns self."""
        self._thread = threading.Thread(target=self._run, name=f"{self.thread_name} {self.path}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop and close the pty: to the host this is an unplug."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.tty_path:
            os.unlink(self.link)

    def __enter__(self: _Self) -> _Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
