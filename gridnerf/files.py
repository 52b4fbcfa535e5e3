"""Files written so that nothing on disk is lost: atomic replacement (readers see the old file or the
complete new one), with the permissions a plain open() would give (the umask honoured); untrusted files
read only when they are regular files under a size limit (read_regular: a FIFO or /dev/zero never blocks or
fills memory); and DirLock, the advisory lock of a folder's one writer (FOLDER/.lock)."""
from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

_FILE_MODE = 0o666


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path: Path, write, size: int | None = None) -> None:
    """Call write(binary file) on a temporary file in path's folder, fsync it, then rename it over path:
    readers see the old file or the complete new one, never a truncated one. size: the bytes write()
    writes, if known, for the message of a full disk. A failure is an OSError naming path (never the
    temporary file, which is removed), on a full disk with the bytes needed and free."""
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.chmod(tmp, _FILE_MODE & ~_umask())  # mkstemp makes 0600: honour the umask like open() does
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None:
            raise _about(path, e, size) from None
        raise
    _fsync_dir(path.parent)


def _about(path: Path, e: OSError, size: int | None) -> OSError:
    """e as an OSError about path (not the temporary file); a full disk says how much was needed."""
    text = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        need = f"writing {size:,} bytes" if size is not None else "writing the file"
        text = f"{text} ({need}; {free:,} bytes free there)" if free is not None else f"{text} ({need})"
    return OSError(e.errno, text, str(path))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda f: f.write(data), size=len(data))


# --------------------------------------------------------------------------- reading untrusted files

class UnsafeFile(Exception):
    """A file that is not read: not a regular file (a FIFO, device, directory, socket) or over a size limit.
    str() is the reason, without the path (callers name the file in their own error type)."""


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "a special file")


def check_regular(path: Path, limit: int | None = None) -> int:
    """The size of path if it is a regular file (symlinks followed) of at most `limit` bytes; else
    UnsafeFile. Opens nothing, so it never blocks; FileNotFoundError / OSError pass through."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFile(f"is {_kind(st.st_mode)}, not a regular file")
    if limit is not None and st.st_size > limit:
        raise UnsafeFile(f"is {st.st_size:,} bytes, over the {_size(limit)} limit for this file")
    return st.st_size


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of path, which must be a regular file (symlinks followed) of at most `limit` bytes; else
    UnsafeFile. Opened without blocking (a FIFO is refused, not waited on) and read to limit + 1 bytes at
    most, so a file that grows while read is refused too. FileNotFoundError / OSError pass through."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UnsafeFile(f"is {_kind(st.st_mode)}, not a regular file")
        if st.st_size > limit:
            raise UnsafeFile(f"is {st.st_size:,} bytes, over the {_size(limit)} limit for this file")
        chunks, total = [], 0
        while total <= limit:
            chunk = os.read(fd, min(1 << 24, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:
            raise UnsafeFile(f"grew past the {_size(limit)} limit for this file while it was read")
        return b"".join(chunks)
    finally:
        os.close(fd)


def _size(n: int) -> str:
    for unit, div in (("GB", 1 << 30), ("MB", 1 << 20), ("KB", 1 << 10)):
        if n >= div and n % div == 0:
            return f"{n // div} {unit}"
    return f"{n:,} bytes"


# --------------------------------------------------------------------------- folder locks

LOCK_NAME = ".lock"


class LockHeld(Exception):
    """The folder is locked by a live process: pid (None if unknown) and when it started (a string)."""

    def __init__(self, folder: Path, pid: int | None, started: str | None):
        self.folder, self.pid, self.started = Path(folder), pid, started
        who = f"pid {pid}" if pid else "another process"
        super().__init__(f"{folder} is being written by {who}" + (f" (started {started})" if started else ""))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def _lock_info(text: str) -> tuple[int | None, str | None]:
    pid = started = None
    for line in text.splitlines():
        key, _, value = line.partition(" ")
        if key == "pid" and value.strip().isdigit():
            pid = int(value)
        elif key == "started":
            started = value.strip()
    return pid, started


class DirLock:
    """An advisory write lock on a folder: FOLDER/.lock holds 'pid N' and 'started TIME' of its holder.

    acquire() takes it without waiting (LockHeld when a live process holds it). It is an flock on the
    file, so the kernel lets go of it when the holder dies however it dies (SIGKILL included); the file
    such a holder leaves behind is a stale lock, taken over: `stale` then holds (pid, started) of the dead
    holder. release() (or the end of the process) removes the file. Without fcntl (Windows) the file is
    created exclusively and a stale one is recognised by its pid alone."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.fd: int | None = None
        self.stale: tuple[int | None, str | None] | None = None

    def acquire(self) -> "DirLock":
        info = f"pid {os.getpid()}\nstarted {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode()
        if fcntl is None:
            return self._acquire_exclusive(info)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), _FILE_MODE)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
                held = self._read(fd)
                os.close(fd)
                raise LockHeld(self.folder, *held) from None
            try:  # the previous holder may have removed the file we opened before we locked it
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = self._read(fd)
        if previous[0] is not None and previous[0] != os.getpid():
            self.stale = previous
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, info, 0)
        except OSError:
            os.close(fd)
            raise
        self.fd = fd
        return self

    def _acquire_exclusive(self, info: bytes) -> "DirLock":  # pragma: no cover - no fcntl (Windows)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, _FILE_MODE)
            except FileExistsError:
                pid, started = _lock_info(self.path.read_text(errors="replace"))
                if pid is not None and _alive(pid):
                    raise LockHeld(self.folder, pid, started) from None
                self.stale = (pid, started)
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
                continue
            os.write(fd, info)
            self.fd = fd
            return self
        raise LockHeld(self.folder, None, None)

    def holder(self) -> tuple[int | None, str | None] | None:
        """(pid, started) the lock file names when that process is alive (this one included), else None.
        Takes no lock (a probe holding even a shared one could make a concurrent acquire() fail) and
        removes nothing (a stale file stays for acquire() to take over). A hint for messages only:
        acquire() stays the authority."""
        try:
            text = self.path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return None
        pid, started = _lock_info(text)
        return (pid, started) if pid is not None and _alive(pid) else None

    @staticmethod
    def _read(fd: int) -> tuple[int | None, str | None]:
        try:
            return _lock_info(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
        except OSError:
            return None, None

    def release(self) -> None:
        """Remove the lock file (first, so that a process waiting on this very file retries on a new one),
        then let go of the lock. Idempotent."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if os.path.samestat(os.fstat(self.fd), os.stat(self.path)):
                os.unlink(self.path)
        with contextlib.suppress(OSError):
            os.close(self.fd)
        self.fd = None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def __enter__(self) -> "DirLock":
        return self if self.held else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
