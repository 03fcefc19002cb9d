"""Writing outputs so that an interrupt, a full disk or a planted symlink loses nothing: every file is written to
a new temporary file in its target directory and renamed into place (a rename replaces a link, never writes
through it), a directory of outputs is built beside its target and swapped in whole, and a run holds a lock on
its output directory. Text printed from input goes through `printable`."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import sys
import tempfile
from typing import IO, Iterator, Optional, Union

from embrl.errors import InputError, RunError

# C0 and C1 controls and DEL: an ESC or BEL from a data file must not reach the terminal as a control sequence
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def printable(text: object, keep_newlines: bool = False) -> str:
    """`text` with control characters written as escapes (`\\x1b`) and lone surrogates as `\\udcxx`."""
    s = str(text).encode("utf-8", "backslashreplace").decode("utf-8")

    def esc(m: "re.Match") -> str:
        c = m.group(0)
        return c if keep_newlines and c == "\n" else c.encode("unicode_escape").decode("ascii")

    return _CONTROL.sub(esc, s)


def read_json(path: str, error: type = InputError, what: str = "JSON") -> object:
    """The value in a JSON file; one that is not UTF-8 JSON, or nests too deeply, is `error` naming the file."""
    with open(path, "rb") as f:
        raw = f.read()
    try:
        return json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise error(f"{path}: not {what} ({e})") from None


def warn(message: object) -> None:
    """One `warning: ...` line on stderr (never stdout, which may carry a command's JSON), escaped."""
    print(f"warning: {printable(message)}", file=sys.stderr)


def fsync_path(path: str) -> None:
    """A file's or directory's content (a directory: its entries) reaches the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w", encoding: Optional[str] = "utf-8", fsync: bool = True) -> Iterator[IO]:
    """A file object whose content replaces `path` only when the block completes. The temporary file is created
    with O_EXCL (it never follows a link), and the rename replaces whatever `path` was, a planted link included.
    fsync=False for files inside a staged directory that is synced and renamed in whole."""
    target_dir = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path) and not os.path.islink(path):
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file", path)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=target_dir)
    try:
        with os.fdopen(fd, mode, encoding=None if "b" in mode else encoding) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write(path: str, data: Union[str, bytes]) -> None:
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)


@contextlib.contextmanager
def staged_dir(out: str) -> Iterator[str]:
    """Yields a new empty directory beside `out`; when the block completes it replaces `out` whole (the previous
    `out` is moved aside and removed only after the new one is in place). An exception or an interrupt at any point
    leaves either the previous `out` or the complete new one, and nothing beside it. `out` itself may be a link the
    user made; nothing under it is followed."""
    out = os.path.realpath(out)
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    if os.path.exists(out) and not os.path.isdir(out):
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a directory", out)
    name = os.path.basename(out)
    tmp = tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent)
    old = None
    try:
        yield tmp
        if os.path.isdir(out):
            old = tempfile.mkdtemp(prefix=f".{name}.old-", dir=parent)
            os.replace(out, os.path.join(old, name))
        os.replace(tmp, out)
        fsync_path(parent)
    finally:
        # interrupted between the two renames: the previous output goes back
        if old and not os.path.exists(out) and os.path.isdir(os.path.join(old, name)):
            os.replace(os.path.join(old, name), out)
        shutil.rmtree(tmp, ignore_errors=True)  # rmtree unlinks links, never follows them
        if old:
            shutil.rmtree(old, ignore_errors=True)


def safe_join(root: str, *parts: str, what: str = "path") -> str:
    """root/parts..., refused (InputError naming `what`) when a part is absolute or climbs out with `..`."""
    for p in parts:
        if not isinstance(p, str) or not p or os.path.isabs(p) or ".." in re.split(r"[\\/]", p) or "\x00" in p:
            raise InputError(f"{what} {printable(p)!s} must be a relative path inside {root} (no '..', not absolute)")
    return os.path.join(root, *parts)


LOCK_NAME = ".embrl.lock"


class OutputLock:
    """An exclusive lock on a run's output directory (flock on `DIR/.embrl.lock`, holding the owner's pid): a
    second run into the same directory stops at once instead of interleaving its logs with the first's. Acquiring
    also proves the directory takes new files, so a read-only or unmakeable one fails before anything loads or
    trains. The lock goes with the process, so a killed run never leaves a stale one. `key` is the config key that
    named the directory (for the message)."""

    def __init__(self, directory: str, key: str = "logging.output_dir"):
        self.directory = directory
        self.key = key
        self.fd: Optional[int] = None

    def acquire(self) -> "OutputLock":
        os.makedirs(self.directory, exist_ok=True)
        path = os.path.join(self.directory, LOCK_NAME)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.read(fd, 32).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise RunError(f"{self.directory} is in use by another embrl run (pid {other}); "
                           f"wait for it or give this run another {self.key}") from None
        try:
            with tempfile.TemporaryFile(dir=self.directory):
                pass
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
