"""How every `gridnerf` command ends: the exit statuses and the one handler that turns an exception into
one line on stderr (used by `main` and by each rank of `train --nproc`).

Exit statuses mean one thing each: 0 success; 2 the user's input is wrong (a GridNerfError, an OSError
about a file, a usage error, memory the input asks for that is not there: the line names the input);
130 interrupted (Ctrl-C); 1 an internal fault, a bug: its traceback goes to the run's train.log (the run a
command works on, see note_run_log) and the line says to re-run with --debug.
"""
from __future__ import annotations

import contextlib
import sys
import time
import traceback
from pathlib import Path

from ..errors import GridNerfError

PROG = "gridnerf"

EXIT_ERROR = 2  # bad input: a GridNerfError, an OSError about a file, a usage error, out of memory
EXIT_INTERNAL = 1  # a bug
EXIT_INTERRUPTED = 130  # Ctrl-C


_RUN_LOG: list[Path] = []  # the log of the run the current command works on (at most one)


def note_run_log(path) -> None:
    """The command now works on a run: an internal fault's traceback goes to this log file."""
    _RUN_LOG[:] = [Path(path)]


def forget_run_log() -> None:
    _RUN_LOG.clear()


_HELD: list = []  # the folder locks (files.DirLock) the current command holds


def hold(lock):
    """Keep `lock`, a DirLock just acquired, until the command ends (release_held, called when main or
    run_command returns, however it returns; the kernel lets go of it if the process dies). A stale lock
    it took over is reported as a warning line. Returns lock."""
    _HELD.append(lock)
    if lock.stale is not None:
        pid, started = lock.stale
        since = f" (started {started})" if started else ""
        print(f"{PROG}: warning: {lock.folder}: taking over the lock of pid {pid}{since}, which no longer runs",
              file=sys.stderr)
    return lock


class Created:
    """What a command creates (files, folders), removed again when the command fails: never what was there
    before it (an existing file it replaced stays, with its new content). Get one with `created()`."""

    def __init__(self):
        self.files: list[Path] = []
        self.dirs: list[Path] = []

    def mkdir(self, folder) -> Path:
        folder = Path(folder)
        for p in [folder, *folder.parents]:
            if p.exists():
                break
            self.dirs.append(p)
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def file(self, path) -> Path:
        """path, noted as this command's if it does not exist yet (call before writing it)."""
        path = Path(path)
        if not path.exists() and path not in self.files:
            self.files.append(path)
        return path

    def keep(self) -> None:
        """What was created so far stays whatever happens next (e.g. the PNGs once an mp4 of them fails)."""
        self.files, self.dirs = [], []

    def undo_files(self) -> None:
        for p in reversed(self.files):
            with contextlib.suppress(OSError):
                p.unlink()
        self.files = []

    def undo_dirs(self) -> None:
        for p in sorted(self.dirs, key=lambda d: len(d.parts), reverse=True):  # innermost first
            with contextlib.suppress(OSError):
                p.rmdir()  # only if empty: what another process put there stays
        self.dirs = []


_CREATED: list[Created] = []


def created() -> Created:
    """A Created tracker for the current command, undone by release_held(failed=True). Make the folder a
    lock lives in with it before taking the lock, so that the folder goes too."""
    c = Created()
    _CREATED.append(c)
    return c


def release_held(failed: bool = False) -> None:
    """End of a command: with `failed`, remove the files it created (created()) while it still holds its
    locks; then release every lock, remove the folders it created (now empty of lock files) and forget its
    run log."""
    made = list(_CREATED)
    _CREATED.clear()
    if failed:
        for c in made:
            c.undo_files()
    while _HELD:
        _HELD.pop().release()
    if failed:
        for c in made:
            c.undo_dirs()
    forget_run_log()


def _log_traceback(error: BaseException) -> Path | None:
    """Append error's traceback to the noted run log; its path, or None when there is none or it cannot be
    written (a read-only run)."""
    if not _RUN_LOG:
        return None
    path = _RUN_LOG[0]
    try:
        text = "".join(traceback.format_exception(error))
        with open(path, "a", encoding="utf-8") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} internal error, traceback:\n{text}")
        return path
    except OSError:
        return None


def _out_of_memory(error: BaseException) -> bool:
    return isinstance(error, MemoryError) or type(error).__name__ == "OutOfMemoryError"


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
    if _out_of_memory(error):  # the limits checked up front (gridnerf.resources) are estimates
        print(f"{PROG}: error: out of memory ({one_line(error)[:200]}); lower the sizes this command asks for "
              f"(train.batch_rays, render.chunk, field.resolution, --resolution, --frames)", file=sys.stderr)
        return EXIT_ERROR
    who = f" (rank {rank})" if rank is not None else ""
    logged = _log_traceback(error)
    where = f"the traceback is in {logged}; " if logged is not None else ""
    print(f"{PROG}: internal error{who}: {type(error).__name__}: {one_line(error)[:300]} (a bug: {where}re-run "
          f"with --debug to see the traceback here)", file=sys.stderr)
    return EXIT_INTERNAL


def run_command(args, rank: int | None = None) -> int:
    """args.func(args) (a parsed command) -> exit status, its failure reported by `report`."""
    failed = True
    try:
        rc = int(args.func(args) or 0)
        failed = rc not in (0, EXIT_INTERRUPTED)
        return rc
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - every failure is one line
        return report(e, getattr(args, "debug", False), rank)
    finally:
        release_held(failed)
