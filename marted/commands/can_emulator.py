"""``marted can-emulator``: the drive motor-controller emulator as a bus node, for bench work.

On a bus named by ``[can]`` (or ``--interface``/``--channel``), or behind an slcan adapter
emulator on a TCP port (``--slcan-port``), so that slcan tools and the driver with
``can.interface = "slcan"``, ``can.channel = "socket://127.0.0.1:N"`` can talk to it. One JSON line
reports where it listens, one the counters when it stops (Ctrl-C, SIGTERM or ``--duration-s``).
``--stuck-at-s``/``--bus-off-at-s`` inject the emulator's stuck-sender and bus-off faults at a time
after start, for ``--stuck-for-s``/``--bus-off-for-s`` (default: until it stops).
"""

from __future__ import annotations

import argparse

from marted.commands import add_config_argument, config_from_args

NAME = "can-emulator"
HELP = "run the drive motor-controller emulator on a CAN bus (or behind an slcan TCP port)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", choices=("socketcan", "slcan", "virtual", "udp_multicast"),
                        help="bus interface (overrides can.interface)")
    parser.add_argument("--channel", help="bus channel (overrides can.channel)")
    parser.add_argument("--udp-port", type=int, metavar="N", help="udp_multicast port (overrides can.udp_port)")
    parser.add_argument("--slcan-port", type=int, metavar="N",
                        help="instead of a bus: an slcan adapter on TCP port N (0: any) with the controller "
                             "behind it")
    parser.add_argument("--slcan-host", default="127.0.0.1", metavar="H", help="address for --slcan-port")
    parser.add_argument("--duration-s", type=float, default=0.0, metavar="S",
                        help="stop after S seconds (default: run until interrupted)")
    faults = parser.add_argument_group("fault injection")
    faults.add_argument("--stuck-at-s", type=float, metavar="S",
                        help="S seconds after start, repeat the last odometry/speed/status frames (same counter)")
    faults.add_argument("--stuck-for-s", type=float, metavar="S", help="how long the sender stays stuck")
    faults.add_argument("--bus-off-at-s", type=float, metavar="S",
                        help="S seconds after start, the host goes bus-off (error frame, no traffic)")
    faults.add_argument("--bus-off-for-s", type=float, metavar="S",
                        help="bus-off until the restart, announced with a 'restarted' error frame")
    add_config_argument(parser)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import json
    import math
    import signal
    import sys
    import uuid
    from typing import Any

    from marted.clock import LoopClock
    from marted.commands import check_range
    from marted.drivers.can.bus import open_bus_async

    # marted.drivers is mapped onto drivers/ by the package layout, which mypy cannot follow.
    from marted.drivers.can.codec import DriveCodec
    from marted.drivers.can.emulator import MotorControllerEmulator, WheelModel  # type: ignore[import-not-found, unused-ignore]
    from marted.drivers.can.slcan import SlcanAdapter  # type: ignore[import-not-found, unused-ignore]
    from marted.logsetup import configure
    from marted.sim.drive_model import DriveModel

    check_range(args.udp_port, "--udp-port", 1, 65535)
    check_range(args.duration_s, "--duration-s", 0.0, 1e6)
    if args.slcan_port is not None and not 0 <= args.slcan_port <= 65535:
        print(f"marted {NAME}: --slcan-port must be in 0..65535 (got {args.slcan_port})", file=sys.stderr)
        return 2
    for fault in ("stuck", "bus_off"):
        at_s, for_s = getattr(args, f"{fault}_at_s"), getattr(args, f"{fault}_for_s")
        flag = "--" + fault.replace("_", "-")
        if at_s is not None and not at_s >= 0.0:
            print(f"marted {NAME}: {flag}-at-s must be >= 0 (got {at_s})", file=sys.stderr)
            return 2
        if for_s is not None and (at_s is None or not for_s > 0.0):
            print(f"marted {NAME}: {flag}-for-s needs {flag}-at-s and must be > 0 (got {for_s})", file=sys.stderr)
            return 2
    config = config_from_args(args)
    updates: dict[str, Any] = {}
    if args.slcan_port is not None:
        # The controller and the adapter share a private in-process bus.
        updates.update(interface="virtual", channel=f"slcan-{uuid.uuid4().hex}")
    else:
        if args.interface:
            updates["interface"] = args.interface
        if args.channel:
            updates["channel"] = args.channel
    if args.udp_port:
        updates["udp_port"] = args.udp_port
    if updates:
        config = config.with_updates(can=updates)
    configure(config.logging.level, config.logging.format, stream=sys.stderr)  # stdout carries the JSON

    async def serve() -> int:
        loop = asyncio.get_running_loop()
        clock = LoopClock(loop)
        codec = DriveCodec.from_file(config.can.dbc_path)
        bus = await open_bus_async(config.can)
        adapter_bus = await open_bus_async(config.can) if args.slcan_port is not None else None
        node = MotorControllerEmulator(bus, codec, clock, node_id=config.can.controller_node_id,
                                       drive=DriveModel(config.sim.drive, config.rover),
                                       model=WheelModel(config.rover.max_accel_m_s2, config.rover.max_speed_m_s))
        adapter = SlcanAdapter(adapter_bus, args.slcan_host, args.slcan_port) if adapter_bus else None
        try:
            await node.start()
            where: dict[str, object] = {"interface": config.can.interface, "channel": config.can.channel}
            if adapter is not None:
                try:
                    await adapter.start()
                except OSError as err:
                    print(f"marted {NAME}: cannot listen on {args.slcan_host}:{args.slcan_port}: "
                          f"{err.strerror or err}", file=sys.stderr)
                    return 1
                where = {"slcan_url": adapter.url}
            print(json.dumps({"event": "listening", "node_id": node.node_id, **where}), flush=True)
            stopped = asyncio.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stopped.set)
            if args.duration_s > 0:
                loop.call_later(args.duration_s, stopped.set)
            if args.stuck_at_s is not None:
                loop.call_later(args.stuck_at_s, node.stick, args.stuck_for_s or math.inf)
            if args.bus_off_at_s is not None:
                loop.call_later(args.bus_off_at_s, node.bus_off, args.bus_off_for_s or math.inf)
            await stopped.wait()
        finally:
            if adapter is not None:
                await adapter.stop()
            await node.stop()
            bus.shutdown()
            if adapter_bus is not None:
                adapter_bus.shutdown()
        print(json.dumps({"event": "stopped", "commands_accepted": node.commands_accepted,
                          "commands_stale": node.commands_stale, "rx_errors": node.rx_errors,
                          "deadman_trips": node.deadman_trips, "travel_m": list(node.travel_m)}), flush=True)
        return 0

    return asyncio.run(serve())
