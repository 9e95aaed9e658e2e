"""``emacap`` entry point.

Every module in :mod:`emacap.cli` that defines ``register(subparsers)`` adds one
subcommand; ``register`` builds its parser and sets ``func=run`` through
``parser.set_defaults``. ``run(args) -> int`` does the work. Subcommand modules
import heavy dependencies inside ``run`` so ``emacap --help`` stays fast and a
missing optional library breaks only the subcommand that needs it.

Errors: any :class:`~emacap.errors.EmaError` becomes one line on stderr and exit
status 1 (2 for a usage error); anything unexpected becomes one line too, with
``--debug`` to see the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from .. import __version__
from ..errors import EmaError, UsageError

_NOT_COMMANDS = {"main", "common"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # argparse's own message already names the option; keep it to one line.
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="emacap",
        description="Electromagnetic articulography capture: simulate, record, sync, "
        "calibrate, inspect and export EMA data.",
    )
    parser.add_argument("--version", action="version", version=f"emacap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    from . import __path__ as cli_path

    for mod in sorted(pkgutil.iter_modules(cli_path), key=lambda m: m.name):
        if mod.name.startswith("_") or mod.name in _NOT_COMMANDS:
            continue
        module = importlib.import_module(f"{__package__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    given = list(sys.argv[1:] if argv is None else argv)
    for token in given:
        # argparse (3.11) turns "--opt=--" into an empty list that no command expects
        opt, eq, value = token.partition("=")
        if opt.startswith("--") and eq and value == "--":
            print(f"emacap: error: {opt}: '--' is not a value", file=sys.stderr)
            return 2
    args = parser.parse_args(given)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .common import warnings_as_lines

    try:
        with warnings_as_lines(args.command):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("emacap: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except UsageError as e:
        if args.debug:
            raise
        print(f"emacap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except EmaError as e:
        if args.debug:
            raise
        print(f"emacap {args.command}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        if args.debug:
            raise
        name = f"{e.filename}: " if e.filename else ""
        print(f"emacap {args.command}: error: {name}{e.strerror or e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - the command line never shows a traceback
        if args.debug:
            raise
        print(
            f"emacap {args.command}: internal error: {type(e).__name__}: {e} "
            "(run with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 3


if __name__ == "__main__":
    sys.exit(main())
