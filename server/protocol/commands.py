"""Command ops' outcome codes and the fault bits: what the control process and its clients
(the server, scripts) agree on.  The ops themselves are documented in
:mod:`server.loop.control`."""

from __future__ import annotations

import enum

__all__ = ["ACK_INVALID", "ACK_REFUSED", "CommandError", "Fault", "fault_names"]

#: Ack status codes (0 = applied).
ACK_INVALID = 1
ACK_REFUSED = 2


class Fault(enum.IntFlag):
    """Latched fault bits (record field ``fault`` and the header's ``fault``)."""

    NONE = 0
    ESTOP = 1 << 0
    TORQUE_NONFINITE = 1 << 1
    POSITION_LIMIT = 1 << 2
    DEFLECTION_LIMIT = 1 << 3
    SENSOR_NONFINITE = 1 << 4
    BACKEND_IO = 1 << 5
    BACKEND_TIMEOUT = 1 << 6
    CONTROLLER_ERROR = 1 << 7


class CommandError(ValueError):
    """A command was invalid (``status`` ACK_INVALID) or refused in this state (ACK_REFUSED)."""

    def __init__(self, message: str, status: int = ACK_INVALID) -> None:
        super().__init__(message)
        self.status = status


def fault_names(bits: int) -> list[str]:
    """Names of the set fault bits."""
    return [f.name for f in Fault if f.value and bits & f.value]
