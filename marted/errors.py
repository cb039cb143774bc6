"""The error hierarchy every marted package raises from (the CLI maps it to exit codes).

Drivers translate vendor exceptions at the boundary (``raise DeviceNotFound(...) from err``), so
nothing vendor-specific leaks upward; :class:`BadInput` is anything the user gave that marted
cannot use (exit 2). This module imports nothing from marted, so every layer can use it.
"""

from __future__ import annotations


class MartedError(Exception):
    """Base of every error marted raises on purpose."""


class BadInput(MartedError):
    """A file, argument or value given to marted that it cannot use (the CLI exits 2)."""


class DeviceError(MartedError):
    """A device failed; ``device`` names it, the message says what to do."""

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")


class DeviceNotFound(DeviceError):
    """The device (or the library it needs) is not there."""


class DeviceDetached(DeviceError):
    """The device went away during a run."""


class DeviceTimeout(DeviceError):
    """The device stopped answering."""


class ProtocolError(MartedError):
    """Bytes on a wire that do not follow the protocol."""
