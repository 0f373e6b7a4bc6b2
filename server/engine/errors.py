"""Typed errors, rooted in one place (python-control's ``exception.py`` habit).

Every error cohaptic raises on purpose is a :class:`CohapticError`; catching it catches
them all, and the ones that are bad values are also ``ValueError``. The tree below lists
where each lives.
"""

# CohapticError
# ├── SessionError (ValueError)          engine.errors: a session field is invalid
# ├── PacketError (ValueError)           engine.errors: a peer packet does not decode (reason)
# ├── IpcError (ValueError)              site.ipc: a loop message does not decode
# ├── SiteRuntimeError                   site.runtime: the loop cannot start / be commanded
# ├── UnstableChange                     site.session_control: the analysis refuses a change
# ├── TokenError                         site.tokens: token file missing or unusable
# ├── TlsError, CertificateError         site.tls, site.certificates
# ├── AnalysisUnavailable                site.analysis_worker: the worker cannot answer
# ├── Refusal                            bridge.handshake: a handshake that must not go on
# ├── BridgeConfigError (ValueError)     bridge.bridge: peers/emulation that cannot work
# ├── DeviceConfigError (ValueError)     devices.device_config: a bad device file
# ├── DeviceMessageError (ValueError)    devices.ws_protocol: a bad /ws/device message
# ├── MissingDeviceSupport (RuntimeError)  devices.adapter: a vendor library is missing
# ├── DeviceLost (RuntimeError)          devices.adapter: the device stopped answering
# ├── LinkError                          viewer.remote: the viewer process lost the site
# ├── ClientError                        client_sim.hand_client: the site refused the client
# └── BehaviourError (ValueError)        client_sim.behaviours: a bad behaviour script

from __future__ import annotations

__all__ = ["CohapticError", "SessionError", "PacketError"]


class CohapticError(Exception):
    """Base class of every error cohaptic raises on purpose."""


class SessionError(CohapticError, ValueError):
    """A session file or object is invalid; the message names the offending field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class PacketError(CohapticError, ValueError):
    """A peer packet could not be decoded; ``reason`` is a short machine-readable tag
    (``size``, ``version``, ``non_finite``, ...) used to count rejections by reason."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")
