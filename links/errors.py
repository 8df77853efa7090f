"""Errors raised by the links (MAVLink, MAVSDK, Zenoh).

Each subclasses the matching builtin so callers can catch either the precise class or the
builtin (``except TimeoutError`` catches a :class:`LinkTimeout`). Messages say what was
expected and what to check next.
"""

from __future__ import annotations


class LinkError(RuntimeError):
    """Base class for a link that cannot do what was asked (closed, not connected, bad state)."""


class LinkClosed(LinkError):
    """The link was closed while an operation was waiting on it."""


class LinkTimeout(TimeoutError):
    """An expected message (heartbeat, COMMAND_ACK, telemetry, Zenoh sample) did not arrive in time."""


class CommandDenied(RuntimeError):
    """The vehicle answered a command with a result other than ACCEPTED.

    Attributes:
        command: MAV_CMD id (or a MAVSDK action name).
        result: MAV_RESULT value (or a MAVSDK result name).
        sysid: target system id (0 when not applicable).
    """

    def __init__(self, message: str, *, command: int | str = 0, result: int | str = 0, sysid: int = 0) -> None:
        super().__init__(message)
        self.command = command
        self.result = result
        self.sysid = sysid


class LinkConfigError(ValueError):
    """A link URL or option is invalid (names the offending field)."""


class PayloadError(ValueError):
    """A Zenoh payload could not be decoded. ``reason`` is a short counter key (e.g. ``"bad_json"``)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
