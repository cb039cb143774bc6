"""SocketCAN error frames (``linux/can/error.h``) as pure functions: decode to condition names,
encode for the emulator, which plays the host's CAN controller on a virtual bus.
"""

from __future__ import annotations

# SocketCAN error frame classes (linux/can/error.h): bits of the error-frame ID.
_ERR_TX_TIMEOUT = 0x001
_ERR_LOSTARB = 0x002
_ERR_CRTL = 0x004
_ERR_PROT = 0x008
_ERR_TRX = 0x010
_ERR_ACK = 0x020
_ERR_BUSOFF = 0x040
_ERR_BUSERROR = 0x080
_ERR_RESTARTED = 0x100
# data[1] controller status bits (CAN_ERR_CRTL_*).
_CRTL_RX_OVERFLOW = 0x01
_CRTL_TX_OVERFLOW = 0x02
_CRTL_RX_WARNING = 0x04
_CRTL_TX_WARNING = 0x08
_CRTL_RX_PASSIVE = 0x10
_CRTL_TX_PASSIVE = 0x20
_CRTL_ACTIVE = 0x40  # recovered to error-active

# Condition name -> (ID class bits, data[1] bits) of the error frame that reports it.
_ERROR_FRAME_LAYOUT: dict[str, tuple[int, int]] = {
    "tx_timeout": (_ERR_TX_TIMEOUT, 0),
    "lost_arbitration": (_ERR_LOSTARB, 0),
    "controller_overflow": (_ERR_CRTL, _CRTL_RX_OVERFLOW),
    "error_passive": (_ERR_CRTL, _CRTL_TX_PASSIVE),
    "error_warning": (_ERR_CRTL, _CRTL_TX_WARNING),
    "error_active": (_ERR_CRTL, _CRTL_ACTIVE),
    "protocol_violation": (_ERR_PROT, 0),
    "transceiver": (_ERR_TRX, 0),
    "no_ack": (_ERR_ACK, 0),
    "bus_off": (_ERR_BUSOFF, 0),
    "bus_error": (_ERR_BUSERROR, 0),
    "restarted": (_ERR_RESTARTED, 0),
}
ERROR_FRAME_CONDITIONS: tuple[str, ...] = tuple(_ERROR_FRAME_LAYOUT)



# The error classes of the frame's identifier (linux/can/error.h), in the order they are reported.
_CLASS_NAMES = ((_ERR_PROT, "protocol_violation"), (_ERR_TRX, "transceiver"), (_ERR_ACK, "no_ack"),
                (_ERR_BUSOFF, "bus_off"), (_ERR_BUSERROR, "bus_error"), (_ERR_RESTARTED, "restarted"))

def decode_error_frame(arbitration_id: int, data: bytes) -> tuple[str, ...]:
    """Names of the conditions a SocketCAN error frame reports (empty: none we know)."""
    names: list[str] = []
    if arbitration_id & _ERR_TX_TIMEOUT:
        names.append("tx_timeout")
    if arbitration_id & _ERR_LOSTARB:
        names.append("lost_arbitration")
    if arbitration_id & _ERR_CRTL:
        status = data[1] if len(data) > 1 else 0
        if status & (_CRTL_RX_OVERFLOW | _CRTL_TX_OVERFLOW):
            names.append("controller_overflow")
        if status & (_CRTL_RX_PASSIVE | _CRTL_TX_PASSIVE):
            names.append("error_passive")
        elif status & (_CRTL_RX_WARNING | _CRTL_TX_WARNING):
            names.append("error_warning")
        elif status & _CRTL_ACTIVE:
            names.append("error_active")
    names += [name for bit, name in _CLASS_NAMES if arbitration_id & bit]
    return tuple(names)


def encode_error_frame(*names: str) -> tuple[int, bytes]:
    """The (ID, 8 data bytes) of a SocketCAN error frame reporting ``names``, as the kernel builds it.

    For emulators and tests: the inverse of :func:`decode_error_frame`.
    """
    if not names:
        raise ValueError("an error frame reports at least one condition")
    unknown = [n for n in names if n not in _ERROR_FRAME_LAYOUT]
    if unknown:
        raise ValueError(f"unknown error-frame condition(s) {unknown}; known: {list(ERROR_FRAME_CONDITIONS)}")
    arbitration_id, status = 0, 0
    for name in names:
        id_bits, status_bits = _ERROR_FRAME_LAYOUT[name]
        arbitration_id |= id_bits
        status |= status_bits
    return arbitration_id, bytes([0, status, 0, 0, 0, 0, 0, 0])


# Conditions after which the drive must stop. The others (warnings, single bus errors, lost
# arbitration, a restart notice) are counted and logged: the frames still get through, and the
# counter and freshness checks stop the wheels if they do not.
HOLDING_BUS_CONDITIONS = frozenset({"bus_off", "error_passive"})
