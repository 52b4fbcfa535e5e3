"""The `gridnerf` command line: train | eval | render | export (+ the commands in parser.PLUGINS).

Every user error (GridNerfError, or an OSError about a file) becomes one line on stderr,
`gridnerf: error: <message>`, and exit status 2; --debug adds the traceback (report.report, the one
handler, also used by each rank of `train --nproc`). An interrupted training run (Ctrl-C) writes a
checkpoint and exits 130; an internal fault (a bug) exits 1, its traceback appended to the run's train.log.
A command's run locks (report.hold) are released when it ends, and what a failed command created
(report.created) is removed again.

Modules: parser (argparse, plugin registration), report (exit statuses, error lines), runs (what the
commands share: load_run, write_video, threads), one per command group: train (+ ranks: --nproc),
render (eval, render), export, visibility (distill, relight), bench, captures (import colmap, process).
"""
from __future__ import annotations

import sys

from .parser import build_parser
from .report import EXIT_ERROR, EXIT_INTERNAL, EXIT_INTERRUPTED, release_held, report
from .runs import set_threads

__all__ = ["main", "build_parser"]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    rc = EXIT_INTERNAL  # until a command has run (the returns before it leave nothing to release)
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_ERROR)
        if args.command is None:  # a bare `gridnerf` only shows what it can do: it never starts work
            parser.print_help()
            return 0
        debug = debug or getattr(args, "debug", False)
        set_threads(getattr(args, "threads", None))
        rc = int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - every failure is one line
        rc = report(e, debug)
    finally:
        # the command's run locks (report.hold) and, had it failed, what it created (report.created)
        release_held(failed=rc not in (0, EXIT_INTERRUPTED))
    return rc
