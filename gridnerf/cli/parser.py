"""The `gridnerf` argument parser: the built-in commands (train, eval, render, export) and the plugged-in
ones (PLUGINS).

Adding a subcommand: put `register(subparsers)` in its module (it calls `subparsers.add_parser(...)` and
`set_defaults(func=handler)`, handler(args) -> int; keep heavy imports inside the handler) and list
(name, module) in PLUGINS. Modules that do not exist (yet) or have no `register` are skipped.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from ..errors import GridNerfError
from . import export, render, train
from .report import EXIT_ERROR, PROG, one_line

# Subcommands living in other modules: (the names they add, module with register(subparsers)).
PLUGINS: list[tuple[str, str]] = [
    ("bench", "gridnerf.cli.bench"),
    ("inspect", "gridnerf.viz.cli"),
    ("distill relight", "gridnerf.cli.visibility"),
    ("view", "gridnerf.cli.view"),
    ("config", "gridnerf.cli.config"),
    ("import process", "gridnerf.cli.captures"),
]

# register(subparsers, common) of the built-in commands, in --help's order
BUILTIN = [train.register, render.register, export.register]


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`gridnerf: error: ...`) and exit 2, like our own errors."""

    def error(self, message):
        self.exit(EXIT_ERROR, f"{PROG}: error: {self.prog.split(' ', 1)[-1] + ': ' if ' ' in self.prog else ''}"
                              f"{message} (see '{self.prog} --help')\n")


def register_plugins(sub, common) -> None:
    """Each PLUGINS module that exists and has register(subparsers) adds its subcommands. A module that
    fails to import gets stub subcommands that report why (one line), so the rest of the CLI still works."""
    for names, module in PLUGINS:
        if all(n in sub.choices for n in names.split()):
            continue
        mod = sys.modules.get(module)
        if mod is None:
            try:
                if importlib.util.find_spec(module) is None:
                    continue
                mod = importlib.import_module(module)
            except ModuleNotFoundError as e:
                if e.name and (module == e.name or module.startswith(e.name + ".")):
                    continue  # the plugin itself is not there (yet)
                _stub(sub, names, module, e)
                continue
            except Exception as e:  # a plugin's bug or missing extra must not take the CLI down
                _stub(sub, names, module, e)
                continue
        register = getattr(mod, "register", None)
        if register is None:
            continue
        register(sub)
        for p in _parsers(sub):  # plugins take the common options after their command too
            for action in common._actions:  # what parents=[common] does
                if not any(o in p._option_string_actions for o in action.option_strings):
                    p._add_action(action)


def _parsers(sub):
    """Every parser under the subparsers action sub, those of nested subcommands (`import colmap`) too."""
    for p in sub.choices.values():
        yield p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                yield from _parsers(action)


def _stub(sub, names: str, module: str, error: Exception) -> None:
    reason = f"{type(error).__name__}: {one_line(error)}"

    def unavailable(args):
        raise GridNerfError(f"'{args.command}' is unavailable: {module} failed to import ({reason})")

    for name in names.split():
        if name not in sub.choices:
            p = sub.add_parser(name, help=f"(unavailable: {reason})", add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=unavailable)


def version() -> str:
    """The installed package's version."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("gridnerf")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks on errors")
    common.add_argument("--threads", type=int, metavar="N", default=argparse.SUPPRESS,
                        help="CPU threads for torch (default: $GRIDNERF_THREADS, else the idle cores)")
    common.add_argument("--allow-non-finite", action="store_true", default=argparse.SUPPRESS,
                        help="load a checkpoint holding NaN/inf values (refused by default: a diverged run)")
    parser = Parser(prog=PROG, description="Voxel-grid NeRF with Warp kernels.")
    parser.add_argument("--version", action="version", version=f"{PROG} {version()}")
    parser.add_argument("--debug", action="store_true", default=False, help="show tracebacks on errors")
    parser.add_argument("--threads", type=int, metavar="N", default=None,
                        help="CPU threads for torch (default: $GRIDNERF_THREADS, else the idle cores)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for add in BUILTIN:
        add(sub, common)
    register_plugins(sub, common)
    return parser
