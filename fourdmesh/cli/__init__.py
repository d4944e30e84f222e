"""The `fourdmesh` command: argument parsing and printing only.

Each verb lives in a module of this package that defines ``ORDER`` (its place in
``--help``) and ``register(subparsers)``; ``register`` adds the verb's parser and sets
``func`` to a handler ``func(args) -> int``. Handlers call one library function each and
print its result. Modules are found automatically, so verbs are added without touching
this file.

Exit status: 0 success, 2 bad input (one line on stderr), 1 internal failure
(traceback with ``--debug``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import traceback

from .. import __version__
from ..errors import UserError

PROG = "fourdmesh"


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error on one line (and exit 2), not a usage dump."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description=(
            "Design 4D-printed morphing mesh surfaces (the 4DMesh method) and print them: "
            "a CAD surface becomes a flat wireframe pattern that takes the surface's shape in hot water."
        ),
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=OneLineParser)
    modules = []
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(module, "register"):
            modules.append(module)
    for module in sorted(modules, key=lambda m: (getattr(m, "ORDER", 100), m.__name__)):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except UserError as exc:
        if debug:
            traceback.print_exc()
        print(f"{PROG}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as exc:  # an internal failure, not the user's fault
        if debug:
            traceback.print_exc()
        print(
            f"{PROG}: internal error: {type(exc).__name__}: {exc} "
            f"(run again with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1
