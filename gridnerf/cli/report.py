"""How every `gridnerf` command ends: the exit statuses and the one handler that turns an exception into
one line on stderr (used by `main` and by each rank of `train --nproc`)."""
from __future__ import annotations

import sys
import traceback

from ..errors import GridNerfError

PROG = "gridnerf"

EXIT_ERROR = 2  # bad input: a GridNerfError, an OSError about a file, a usage error
EXIT_INTERNAL = 1  # a bug
EXIT_INTERRUPTED = 130  # Ctrl-C


def one_line(text) -> str:
    """str(text) with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


def report(error: BaseException, debug: bool = False, rank: int | None = None) -> int:
    """Print `error` as `gridnerf: error: <message>` (or `internal error`, naming `rank` if given) on stderr,
    the traceback first with `debug`; return the exit status. Call it from the `except` block."""
    if debug:
        traceback.print_exception(error)
    if isinstance(error, GridNerfError):
        print(f"{PROG}: error: {one_line(error)}", file=sys.stderr)
        return EXIT_ERROR
    if isinstance(error, OSError):
        where = f"{error.filename}: " if getattr(error, "filename", None) else ""
        print(f"{PROG}: error: {where}{one_line(error.strerror or error)}", file=sys.stderr)
        return EXIT_ERROR
    if isinstance(error, KeyboardInterrupt):
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    who = f" (rank {rank})" if rank is not None else ""
    print(f"{PROG}: internal error{who}: {type(error).__name__}: {one_line(error)[:300]} (rerun with --debug for "
          f"the traceback)", file=sys.stderr)
    return EXIT_INTERNAL


def run_command(args, rank: int | None = None) -> int:
    """args.func(args) (a parsed command) -> exit status, its failure reported by `report`."""
    try:
        return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - every failure is one line
        return report(e, getattr(args, "debug", False), rank)
