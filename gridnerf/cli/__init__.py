"""The `gridnerf` command line: train | eval | render | export (+ the commands in parser.PLUGINS).

Every user error (GridNerfError, or an OSError about a file) becomes one line on stderr,
`gridnerf: error: <message>`, and exit status 2; --debug adds the traceback (report.report, the one
handler, also used by each rank of `train --nproc`). An interrupted training run (Ctrl-C) writes a
checkpoint and exits 130.

Modules: parser (argparse, plugin registration), report (exit statuses, error lines), runs (what the
commands share: load_run, write_video, threads), one per command group: train (+ ranks: --nproc),
render (eval, render), export, visibility (distill, relight), bench.
"""
from __future__ import annotations

import sys

from .parser import build_parser
from .report import EXIT_ERROR, report
from .runs import set_threads

__all__ = ["main", "build_parser"]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_ERROR)
        if args.command is None:  # no subcommand: train the default preset (top-level options kept)
            try:
                args = parser.parse_args(argv + ["train"])
            except SystemExit as e:
                return e.code if isinstance(e.code, int) else EXIT_ERROR
        debug = debug or getattr(args, "debug", False)
        set_threads(getattr(args, "threads", None))
        return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - every failure is one line
        return report(e, debug)
