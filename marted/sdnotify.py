"""sd_notify(3) over the datagram socket systemd passes in ``NOTIFY_SOCKET``.

Type=notify services send ``READY=1`` once they can do their job, ``WATCHDOG=1`` at least every
``WATCHDOG_USEC / 2`` while healthy, ``STATUS=...`` for ``systemctl status``, and ``STOPPING=1``.
Outside systemd (no ``NOTIFY_SOCKET``) every call is a no-op that returns False.

The protocol is one datagram per message, so it is written here: the pure-Python ``sdnotify``
(last release 2017) hides every error behind a bare ``except`` and knows nothing of
``WATCHDOG_USEC``/``WATCHDOG_PID``; ``systemd-python`` and ``cysystemd`` are native bindings to
libsystemd, a build dependency the rover does not otherwise need.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        if address.startswith("@"):
            address = "\0" + address[1:]  # abstract namespace
        self._address = address
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        watchdog_for_us = not pid or pid == str(os.getpid())
        self.watchdog_interval_s: float | None = (
            int(usec) / 1e6 / 2.0 if usec.isdigit() and int(usec) > 0 and watchdog_for_us else None
        )
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return bool(self._address)

    def _send(self, message: str) -> bool:
        if not self._address:
            return False
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            self._sock.sendto(message.encode("utf-8"), self._address)
        except OSError:
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self._send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self._send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self._send(f"STATUS={text}")

    def stopping(self) -> bool:
        return self._send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
