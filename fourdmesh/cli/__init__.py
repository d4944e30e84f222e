"""The `fourdmesh` command: argument parsing and printing only.

Each verb lives in a module of this package that defines ``ORDER`` (its place in
``--help``) and ``register(subparsers)``; ``register`` adds the verb's parser and sets
``func`` to a handler ``func(args) -> int``. Handlers call one library function each and
print its result. Modules are found automatically, so verbs are added without touching
this file.

Start-up stays fast whatever the verb modules import: ``fourdmesh --help`` (and a usage
error) lists the verbs from the modules' source text, read with :mod:`ast` without
running it, and ``fourdmesh VERB ...`` imports the one module that registers VERB
(:func:`verb_index`). ``build_parser()`` still imports every module (tests, completions).

Exit status: 0 success, 2 bad input (one line on stderr), 1 internal failure
(traceback with ``--debug``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import pkgutil
import re
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..errors import UserError

PROG = "fourdmesh"


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error on one line (and exit 2), not a usage dump."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: {message} (see '{self.prog} --help')\n")


def _top_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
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
    return parser, sub


def _verb_module_names() -> list[str]:
    return [info.name for info in pkgutil.iter_modules(__path__) if not info.name.startswith("_")]


def build_parser() -> argparse.ArgumentParser:
    """The full parser: every verb module imported and registered."""
    parser, sub = _top_parser()
    modules = []
    for name in _verb_module_names():
        module = importlib.import_module(f"{__name__}.{name}")
        if hasattr(module, "register"):
            modules.append(module)
    for module in sorted(modules, key=lambda m: (getattr(m, "ORDER", 100), m.__name__)):
        module.register(sub)
    return parser


@dataclass
class VerbModule:
    """What --help needs from a verb module, read from its source: no import, no side effects."""

    name: str
    order: int
    verbs: list[tuple[str, str | None]]  # (verb, help) in registration order
    readable: bool  # False: the source did not say plainly; import the module to know


def verb_index() -> list[VerbModule]:
    """Verb modules in --help order, each with the verbs its ``register`` adds."""
    out = []
    for name in _verb_module_names():
        entry = _read_verb_module(name, Path(__path__[0]) / f"{name}.py")
        if entry is not None:
            out.append(entry)
    return sorted(out, key=lambda e: (e.order, f"{__name__}.{e.name}"))


_TOP_LEVEL = re.compile(r"^(?:ORDER\s*=.*|def register\(.*)$", re.M)


def _read_verb_module(name: str, path: Path) -> VerbModule | None:
    # Only ORDER and register() are parsed: the whole module would cost every command ~5 ms a verb.
    try:
        text = path.read_text(encoding="utf-8")
        order, register = 100, None
        for m in _TOP_LEVEL.finditer(text):
            if m.group().startswith("ORDER"):
                order = int(ast.literal_eval(ast.parse(m.group()).body[0].value))
            else:  # the function runs to the next line that starts a top-level statement
                end = re.compile(r"^[^\s#)]", re.M).search(text, m.end() + 1)
                register = ast.parse(text[m.start():end.start() if end else len(text)]).body[0]
    except (OSError, SyntaxError, ValueError, TypeError, IndexError, AttributeError):
        return VerbModule(name, 100, [], readable=False)
    if not isinstance(register, ast.FunctionDef):
        return None  # a helper module, not a verb
    if not register.args.args:
        return VerbModule(name, order, [], readable=False)
    sub_name = register.args.args[0].arg
    verbs = []
    for node in ast.walk(register):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_parser"
                and isinstance(node.func.value, ast.Name) and node.func.value.id == sub_name):
            try:
                verb = ast.literal_eval(node.args[0])
                help_text = next((ast.literal_eval(k.value) for k in node.keywords if k.arg == "help"), None)
            except (ValueError, TypeError, IndexError):
                return VerbModule(name, order, [], readable=False)
            if any(k.arg == "aliases" for k in node.keywords):
                return VerbModule(name, order, [], readable=False)
            verbs.append(((node.lineno, node.col_offset), verb, help_text))
    verbs.sort()  # source order, as register() runs them (ast.walk goes breadth-first)
    return VerbModule(name, order, [v[1:] for v in verbs], readable=bool(verbs))


def lazy_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser for this command line, importing only the verb module it needs.

    The verb is the first argument that is not an option. A known verb: its module is
    imported and registered. No verb (``--help``, ``--version``) or an unknown one: the
    verbs are listed from :func:`verb_index` alone, so argparse words help and errors
    exactly as the full parser would. A module whose source is not plain enough to read
    is imported and registered in every case.
    """
    index = verb_index()
    word = next((a for a in argv if not a.startswith("-")), None)
    owner = next((e for e in index if e.readable and any(v == word for v, _ in e.verbs)), None)
    parser, sub = _top_parser()
    for entry in index:
        if entry is owner or not entry.readable:
            module = importlib.import_module(f"{__name__}.{entry.name}")
            if hasattr(module, "register"):
                module.register(sub)
        elif owner is None:
            for verb, help_text in entry.verbs:
                sub.add_parser(verb, **({} if help_text is None else {"help": help_text}))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    try:
        parser = lazy_parser(argv)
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
