"""Build the stand-in vendor libraries (``standins/*.c``) with ``cc``, for tests and benches.

They implement just the calls cohaptic's adapters make, so the wrappers' own ctypes code
(pyOpenHaptics, forcedimension-core) runs unchanged against them: :func:`build_libhd`
makes a folder with ``libHD.so`` (for ``LD_LIBRARY_PATH``); :func:`build_libdrd` an SDK
tree with ``lib/release/lin-<arch>-gcc/libdrd.so.3.17.0`` (for ``FDSDK``), the ~160
symbols the bindings bind on import but the adapter never calls generated as stubs that
return -1. A hand holds each handle; :class:`StandinHand` steers it through files.
"""

from __future__ import annotations

import os
import platform
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

__all__ = ["build_libhd", "build_libdrd", "StandinHand", "SOURCES"]

SOURCES = Path(__file__).with_name("standins")


def _cc(sources: list[Path], out: Path, soname: str) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("the stand-in libraries need a C compiler (cc)")
    out.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([cc, "-O2", "-shared", "-fPIC", f"-Wl,-soname,{soname}", "-I", str(SOURCES),
                    *map(str, sources), "-o", str(out), "-lpthread", "-lm"],
                   check=True, capture_output=True, text=True)
    return out


def build_libhd(folder: str | os.PathLike) -> Path:
    """Compile the OpenHaptics stand-in into ``folder/libHD.so``; returns the folder."""
    d = Path(folder)
    _cc([SOURCES / "libhd_standin.c"], d / "libHD.so", "libHD.so")
    return d


def _fd_symbols() -> set[str]:
    import importlib.util
    spec = importlib.util.find_spec("forcedimension_core")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("forcedimension-core is not installed")
    names: set[str] = set()
    for py in Path(list(spec.submodule_search_locations)[0]).rglob("*.py"):
        names |= set(re.findall(r"_lib(?:dhd|drd)\.((?:dhd|drd)\w+)", py.read_text()))
    return names


def build_libdrd(folder: str | os.PathLike) -> Path:
    """Compile the Force Dimension stand-in as an SDK tree under ``folder``; returns the
    folder (the value for ``FDSDK``)."""
    d = Path(folder)
    src = (SOURCES / "libdrd_standin.c").read_text()
    defined = set(re.findall(r"^\S.*?\b((?:dhd|drd)\w+)\(", src, re.M))
    stubs = sorted(_fd_symbols() - defined)
    stub_c = d / "libdrd_stubs.c"
    d.mkdir(parents=True, exist_ok=True)
    stub_c.write_text("/* generated: SDK calls the adapter never makes; -1 if called */\n" +
                      "".join(f"int {name}(void) {{ return -1; }}\n" for name in stubs))
    lib = d / "lib" / "release" / f"lin-{platform.machine()}-gcc" / "libdrd.so.3.17.0"
    _cc([SOURCES / "libdrd_standin.c", stub_c], lib, "libdrd.so.3")
    return d


@dataclass
class StandinHand:
    """The control/status files of a stand-in's hand (device units, device axes)."""

    control: Path
    status: Path

    @classmethod
    def in_folder(cls, folder: str | os.PathLike) -> "StandinHand":
        d = Path(folder)
        hand = cls(d / "standin-control.txt", d / "standin-status.txt")
        hand.set((0.0, 0.0, 0.0))
        return hand

    def env(self) -> dict[str, str]:
        return {"STANDIN_CONTROL": str(self.control), "STANDIN_STATUS": str(self.status)}

    def set(self, target: tuple[float, float, float], unplugged: bool = False) -> None:
        """Where the hand holds the handle (device units), and whether the device is unplugged."""
        tmp = self.control.with_suffix(".tmp")
        tmp.write_text(f"{target[0]!r} {target[1]!r} {target[2]!r} {int(unplugged)}\n")
        os.replace(tmp, self.control)

    def read(self) -> tuple[int, tuple[float, float, float], tuple[float, float, float]] | None:
        """(servo ticks, rendered force N, handle position) or None before the first status."""
        try:
            v = self.status.read_text().split()
        except FileNotFoundError:
            return None
        if len(v) != 7:
            return None
        f = tuple(float(x) for x in v[1:4])
        p = tuple(float(x) for x in v[4:7])
        return int(v[0]), f, p  # type: ignore[return-value]
