"""Subcommands of the ``marted`` CLI, one module each (see :mod:`marted.cli`), and their shared checks.

The checks here turn bad arguments into :class:`UsageError` (exit 2, one line) before any work
starts: an output directory that is a file or not writable, a port or seed out of range. The
default config is found beside the package, so commands work from any directory.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from marted.config import Config, ConfigError, load
from marted.errors import BadInput

DEFAULT_CONFIG = "configs/sim.toml"
# Seeds feed numpy's generators, which take non-negative integers.
MAX_SEED = 2**63 - 1
# The repository (or source tree) the package was installed from: configs/ lives there.
REPO_ROOT = Path(__file__).resolve().parents[2]


class UsageError(BadInput):
    """An argument out of range or naming a place that cannot be used."""


def add_config_argument(parser: argparse.ArgumentParser, required: bool = False) -> None:
    parser.add_argument(
        "--config",
        metavar="FILE",
        required=required,
        help="TOML config file (configs/sim.toml for the simulator, configs/rover.toml on the rover)",
    )


def default_config() -> Config:
    """``configs/sim.toml`` of the working directory, else of the source tree beside the package.

    Relative paths of the tree's file (state and log directories, the DBC file) are taken
    relative to that tree, so the default works from any directory.
    """
    if Path(DEFAULT_CONFIG).is_file():
        return load(DEFAULT_CONFIG)
    path = REPO_ROOT / DEFAULT_CONFIG
    if not path.is_file():
        raise ConfigError(DEFAULT_CONFIG, ["no --config given and no configs/sim.toml in the working "
                                           f"directory or in {REPO_ROOT}: pass --config FILE"])
    config = load(path)

    def rooted(p: str) -> str:
        return p if Path(p).is_absolute() else str(REPO_ROOT / p)

    return config.with_updates(paths={"state_dir": rooted(config.paths.state_dir)},
                               can={"dbc_path": rooted(config.can.dbc_path)})


def config_from_args(args: argparse.Namespace) -> Config:
    """The config named by ``--config``; the simulator default when the command allows one."""
    return load(args.config) if args.config else default_config()


def check_output_dir(path: str, option: str = "--out") -> Path:
    """``path`` as a directory that exists (created if missing) and can be written to."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{option} {path}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"{option} {path}: cannot create the directory: {err.strerror or err}") from err
    if not os.access(p, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: directory is not writable")
    return p


def check_output_file(path: str, option: str) -> Path:
    """``path`` as a file that can be written: not a directory, in a writable directory."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a directory, expected a file name")
    parent = p.parent
    if not parent.is_dir():
        raise UsageError(f"{option} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UsageError(f"{option} {path}: not writable")
    return p


def check_range(value: int | float | None, option: str, low: float, high: float) -> None:
    """A number argument within ``low..high`` (None: not given)."""
    def shown(v: float) -> str:
        return str(v) if isinstance(v, int) else f"{v:g}"

    if value is not None and not low <= value <= high:
        raise UsageError(f"{option} must be within {shown(low)}..{shown(high)} (got {value})")


def add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    """Where a campaign's missions run (see :mod:`marted.campaign`)."""
    parser.add_argument("--engine", choices=("local", "ray"), default="local",
                        help="local worker processes (default) or Ray (pip install 'marted[ray]')")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="Ray cluster to join (e.g. auto on a cluster node; default: a local Ray instance)")
    parser.add_argument("--timeout-s", type=float, default=None, metavar="S",
                        help="wall time after which one mission is stopped and recorded as a timeout")
    parser.add_argument("--resume", action="store_true",
                        help="skip the missions of --out already done (their result.json is kept)")



def run_on_engine(command: str, args: argparse.Namespace, specs: list[Any], out: Path, level: str) -> list[Any] | None:
    """Run a campaign's missions on the engine ``args`` name (:func:`add_engine_arguments`); None
    after one line on stderr when that engine is not installed (the caller exits 2)."""
    from marted.campaign import EngineUnavailable, make_engine, run_campaign

    try:
        engine = make_engine(args.engine, args.jobs, args.address, args.timeout_s, level)
        return run_campaign(specs, engine, out, resume=args.resume)
    except EngineUnavailable as err:
        print(f"marted {command}: {err}", file=sys.stderr)
        return None
