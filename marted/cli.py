"""The ``marted`` command: subcommands only. Parse, load config, call into the package, print.

Each subcommand lives in :mod:`marted.commands` as a module with ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``; heavy imports happen inside ``run`` so
``marted --help`` stays fast on the rover.

Exit codes are one scheme for every command: 0 ok, 1 runtime failure (a plan not found, a device
gone), 2 bad input or usage (a bad argument, config or file: :class:`marted.errors.BadInput`), 3
refused (zeroing on a moving rover). Errors are one line on stderr, never a traceback
(``MARTED_TRACEBACK=1`` re-raises an unexpected exception for debugging).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from marted import __version__

# One line per subcommand module, in the order ``--help`` lists them.
COMMANDS: tuple[str, ...] = (
    "marted.commands.sim",
    "marted.commands.study",
    "marted.commands.run",
    "marted.commands.world",
    "marted.commands.localize",
    "marted.commands.lidar_emulator",
    "marted.commands.can_emulator",
    "marted.commands.detect",
    "marted.commands.plan",
    "marted.commands.zero_gyro",
    "marted.commands.attitude",
    "marted.commands.operator",
    "marted.commands.plot",
    "marted.commands.replay",
    "marted.commands.bench",
)


EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_REFUSED = 3

# Values such as "-5", "-0.5", "-5,1.9,0" or "-1e3" are arguments, not options.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)[\d.,eE+-]*$")


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and negative numbers (lists too) taken as values."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._negative_number_matcher = _NEGATIVE_VALUE

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _load(name: str) -> ModuleType:
    return importlib.import_module(name)


def _one_line(text: str) -> str:
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="marted", description="Onboard autonomy daemon for a planetary mining rover."
    )
    parser.add_argument("--version", action="version", version=f"marted {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=Parser)
    for module_name in COMMANDS:
        module = _load(module_name)
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from marted.config import ConfigError
    from marted.errors import BadInput, MartedError

    args = build_parser().parse_args(argv)
    name = f"marted {args.command}"
    try:
        return int(args._run(args))
    except ConfigError as err:
        print(f"{name}: bad config {err.path}: {'; '.join(err.problems)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInput as err:
        print(f"{name}: {_one_line(str(err))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MartedError as err:
        print(f"{name}: {_one_line(str(err))}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130
    except Exception as err:
        if os.environ.get("MARTED_TRACEBACK"):
            raise
        print(f"{name}: internal error: {type(err).__name__}: {_one_line(str(err))[:300]} "
              "(MARTED_TRACEBACK=1 shows where)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
