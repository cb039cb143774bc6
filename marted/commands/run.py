"""``marted run``: the daemon, as systemd runs it (Type=notify)."""

from __future__ import annotations

import argparse

from marted.commands import add_config_argument

NAME = "run"
HELP = "run the autonomy daemon on the devices named in the config (systemd Type=notify service)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser, required=True)
    parser.add_argument("--no-mission", action="store_true",
                        help="keep attitude, gimbal and drive tasks running but do not start the mission")


def run(args: argparse.Namespace) -> int:
    from marted import clock, logsetup
    from marted.config import load
    from marted.service import serve

    config = load(args.config)
    logsetup.configure(config.logging.level, config.logging.format)
    # A daemon lives on the wall clock, whatever its backends (``marted sim`` is the virtual-time run).
    return int(clock.run(serve(config, start_mission=not args.no_mission), virtual=False))
