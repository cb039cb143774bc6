"""Subcommands of the ``marted`` CLI, one module each (see :mod:`marted.cli`)."""

from __future__ import annotations

import argparse

from marted.config import Config, load


def add_config_argument(parser: argparse.ArgumentParser, required: bool = False) -> None:
    parser.add_argument(
        "--config",
        metavar="FILE",
        required=required,
        help="TOML config file (configs/sim.toml for the simulator, configs/rover.toml on the rover)",
    )


def config_from_args(args: argparse.Namespace, default: str = "configs/sim.toml") -> Config:
    """The config named by ``--config``; the simulator default when the command allows one."""
    return load(args.config or default)
