"""Exceptions of the hardware backends, named after the phase that failed.

::

    BackendError
    ├── BackendInitError      open() or create_backend() failed (unknown name, missing driver)
    │   └── BackendOptionError    an option is unknown or its value is bad (also a ValueError)
    ├── BackendIOError        a read or write failed on an active backend (backend -> FAULTED)
    ├── BackendTimeoutError   a read or write got no answer in time (also a TimeoutError;
    │                         transient, the backend stays in its state)
    └── BackendStateError     the call is not allowed in the backend's lifecycle state
"""

from __future__ import annotations

__all__ = [
    "BackendError",
    "BackendIOError",
    "BackendInitError",
    "BackendOptionError",
    "BackendStateError",
    "BackendTimeoutError",
]


class BackendError(Exception):
    """Base class of every backend error."""


class BackendInitError(BackendError):
    """Creating or opening a backend failed."""


class BackendOptionError(BackendInitError, ValueError):
    """An option given to build a backend is unknown or its value is bad; nothing was built.

    ``option`` names it: the command-line flag of a declared option (``--can-node-id``), else
    the keyword as given (``None`` when the constructor's message names no option)."""

    def __init__(self, message: str, *, option: str | None = None) -> None:
        super().__init__(message)
        self.option = option


class BackendIOError(BackendError):
    """Reading feedback or writing a command failed; the backend is FAULTED."""


class BackendTimeoutError(BackendError, TimeoutError):
    """A read or write got no answer in time; the backend keeps its state."""


class BackendStateError(BackendError):
    """The call is not allowed in the backend's current lifecycle state."""
