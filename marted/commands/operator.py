"""``marted operator``: the command center's client for the rover's operator link."""

from __future__ import annotations

import argparse
import json
import math

from marted.commands import UsageError, add_config_argument, check_range, config_from_args

NAME = "operator"
HELP = "send start/pause/resume/abort/estop to the rover, read its status, watch telemetry, make a key"

ACTIONS = ("start", "pause", "resume", "abort", "estop", "status", "watch", "keygen")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=ACTIONS, help="what to do (keygen writes a new key file, mode 0600)")
    parser.add_argument("--host", help="rover address (default: operator.host, 127.0.0.1 when that is 0.0.0.0)")
    parser.add_argument("--port", type=int, help="rover UDP port (default: operator.port)")
    parser.add_argument("--key", metavar="FILE", help="shared key file (default: operator.key_path under "
                                                      "paths.state_dir)")
    parser.add_argument("--retries", type=int, default=3, help="resends before giving up (default 3)")
    parser.add_argument("--timeout-ms", type=int, default=500, help="wait per try for the ACK (default 500)")
    parser.add_argument("--count", type=int, default=0, help="watch: stop after this many frames (0: never)")
    add_config_argument(parser)


def _telemetry_doc(t: object) -> dict[str, object]:
    from marted.operator.protocol import Telemetry

    assert isinstance(t, Telemetry)
    return {"mission_s": t.mission_s, "state": t.state, "x_m": t.x_m, "y_m": t.y_m,
            "yaw_deg": round(math.degrees(t.yaw_rad), 2), "progress": t.progress, "loads": t.loads,
            "pose_valid": t.pose_valid, "estopped": t.estopped, "paused": t.paused, "recording": t.recording}


def run(args: argparse.Namespace) -> int:
    import asyncio

    from marted.config import state_path
    from marted.operator import protocol as p
    from marted.operator.client import OperatorClient, OperatorTimeout

    check_range(args.port, "--port", 1, 65535)
    check_range(args.retries, "--retries", 0, 1000)
    check_range(args.timeout_ms, "--timeout-ms", 1, 600_000)
    check_range(args.count, "--count", 0, 10**9)
    config = config_from_args(args)
    key_path = args.key or str(state_path(config, config.operator.key_path))
    if args.action == "keygen":
        import os
        from pathlib import Path

        parent = Path(key_path).parent
        if not parent.is_dir():
            try:
                # The state directory holds keys and calibrations: owner only.
                parent.mkdir(mode=0o700, parents=True)
            except OSError as err:
                raise UsageError(f"cannot create the key directory {parent}: {err.strerror or err}") from err
        elif not os.access(parent, os.W_OK | os.X_OK):
            raise UsageError(f"key directory {parent} is not writable")
        p.write_new_key(key_path)
        print(json.dumps({"key_path": key_path, "mode": "0600"}))
        return 0
    key = p.load_key(key_path)
    host = args.host or (config.operator.host if config.operator.host != "0.0.0.0" else "127.0.0.1")
    port = args.port if args.port is not None else config.operator.port
    timeout_s = args.timeout_ms / 1000.0

    async def main() -> int:
        async with OperatorClient(host, port, key) as client:
            if args.action in ("status", "watch"):
                # STATUS also makes this socket the telemetry destination.
                ack = await client.send(p.Command.STATUS, retries=args.retries, timeout_s=timeout_s)
                frames = client.telemetry()
                shown = 0
                try:
                    while args.action == "watch" or shown == 0:
                        wait_s = timeout_s if args.action == "status" else None
                        try:
                            t = await asyncio.wait_for(anext(frames), wait_s)
                        except TimeoutError:
                            raise OperatorTimeout(f"no telemetry from {host}:{port}") from None
                        print(json.dumps(_telemetry_doc(t)), flush=True)
                        shown += 1
                        if args.count and shown >= args.count:
                            break
                finally:
                    await frames.aclose()
                return 0 if ack.outcome is p.Outcome.ACCEPTED else 1
            command = p.Command[args.action.upper()]
            ack = await client.send(command, retries=args.retries, timeout_s=timeout_s)
            print(json.dumps({"command": args.action, "outcome": ack.outcome.name.lower(), "state": ack.state,
                              "attempts": ack.attempts}))
            return 0 if ack.outcome is p.Outcome.ACCEPTED else 1

    return asyncio.run(main())
