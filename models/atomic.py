"""All the outputs of a call, written completely or not at all.

An :class:`OutputSet` stages every output of one call in a temporary file beside its destination
(``.NAME.spintrack-PID-TOKEN.tmp``; an output folder is staged as a temporary folder of that form
beside it) and renames them all into place only when the whole call succeeded (:meth:`OutputSet.commit`).
On an exception the staged files are removed and no destination changes (:meth:`OutputSet.discard`);
under :func:`handle_signals` a SIGINT, SIGTERM or SIGHUP removes them too, before the exception it
raises (:class:`Aborted`) unwinds the call. If one rename of the commit fails, the destinations already
renamed get their old contents back. A process killed outright (SIGKILL, a crash) leaves its staged
files; the next call that stages the same destination removes those whose process is gone
(:func:`remove_stale`), as well as the ``.NAME.XXXXXXXX.tmp`` files of earlier versions.

:func:`atomic_write` joins the innermost open set (the ``spintrack`` command opens one per call), so
every writer of the library takes part in its call's set without knowing it; outside a set it writes
its one file at once, the same way. Nothing here creates a missing folder: a destination whose folder
does not exist is an :class:`OutputPathError`.
"""
from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import signal
from pathlib import Path

TAG = "spintrack"
_STAGED = re.compile(r"^\.(?P<name>.+)\.spintrack-(?P<pid>\d+)-[0-9a-f]+\.tmp$")
_LEGACY = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")      # tempfile.mkstemp of versions before the sets
_ACTIVE: list = []                                                # open sets, innermost last
SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


class OutputPathError(ValueError):
    """A destination that cannot be written: its folder is missing, it is a folder, no file can be created
    there (``path: reason``)."""

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{self.path}: {reason}")


class OutputError(OSError):
    """Writing or renaming an output failed (a full disk, an I/O error): ``path: cannot write: reason``."""

    def __init__(self, path, exc: BaseException):
        self.path = str(path)
        self.reason = getattr(exc, "strerror", None) or str(exc)
        super().__init__(getattr(exc, "errno", None), f"{self.path}: cannot write: {self.reason}")

    def __str__(self) -> str:
        return f"{self.path}: cannot write: {self.reason}"


class Aborted(KeyboardInterrupt):
    """A signal stopped the call (:func:`handle_signals`); the staged outputs are already removed."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


def temp_name(name: str, token: str | None = None) -> str:
    """The staging name of destination ``name``: ``.NAME.spintrack-PID-TOKEN.tmp``."""
    return f".{name}.{TAG}-{os.getpid()}-{token or secrets.token_hex(4)}.tmp"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:          # another user's process, or no permission to ask: assume alive
        return True
    return True


def _remove(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            os.unlink(path)


def remove_stale(folder, name: str | None = None) -> list:
    """Remove what killed calls left in ``folder``: staged files and folders of destination ``name`` (of every
    destination when None) whose process no longer runs, and, for a given ``name``, the ``.NAME.XXXXXXXX.tmp``
    files of earlier versions. Returns the paths removed."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _STAGED.match(entry.name)
        if m is not None:
            if (name is None or m["name"] == name) and not _alive(int(m["pid"])):
                removed.append(Path(entry.path))
        elif name is not None and entry.is_file(follow_symlinks=False):
            m = _LEGACY.match(entry.name)
            if m is not None and m["name"] == name:
                removed.append(Path(entry.path))
    for path in removed:
        _remove(path)
    return removed


def _folder(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def _check_destination(dest: Path, folder_ok: bool = False) -> Path:
    folder = _folder(dest)
    if not folder.is_dir():
        raise OutputPathError(dest, f"the folder {folder} does not exist (spintrack creates no folders; "
                                    "create it first)")
    if dest.is_dir() and not folder_ok:
        raise OutputPathError(dest, "is a folder, not a file")
    if dest.exists() and folder_ok and not dest.is_dir():
        raise OutputPathError(dest, "exists and is not a folder")
    return folder


@contextlib.contextmanager
def _signals_blocked():
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class OutputSet:
    """The outputs of one call: staged, then committed together or discarded together.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> try:
    ...     with OutputSet() as outputs:
    ...         outputs.write_text(d / "a.txt", "a")
    ...         raise RuntimeError("the second output cannot be computed")
    ... except RuntimeError:
    ...     pass
    >>> sorted(p.name for p in d.iterdir())
    []
    >>> with OutputSet() as outputs:
    ...     outputs.write_text(d / "a.txt", "a")
    ...     outputs.write_text(d / "b.txt", "b")
    >>> sorted(p.name for p in d.iterdir())
    ['a.txt', 'b.txt']
    """

    def __init__(self):
        self._files = {}     # destination -> staged temporary file
        self._written = set()
        self._dirs = {}      # destination folder -> staging folder
        self.state = "open"
        self.signum = None   # the signal that discarded the set, if one did

    # ------------------------------------------------------------ staging
    def __enter__(self):
        _ACTIVE.append(self)
        return self

    def __exit__(self, exc_type, exc, tb):
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        if exc_type is not None:
            self.discard()
        elif self.state == "open":
            self.commit()
        return False

    def _inside_staged_folder(self, dest: Path) -> bool:
        here = os.path.abspath(dest)
        return any(here.startswith(os.path.abspath(s) + os.sep) for s in self._dirs.values())

    def reserve(self, path) -> Path:
        """Stage destination ``path`` now (an empty temporary file beside it) and return the temporary file:
        its folder must exist and take a new file; stale staged files of ``path`` are removed first. A
        destination never written by the time of the commit is left as it was."""
        self._check_open()
        dest = Path(path)
        key = os.path.abspath(dest)
        if key in self._files:
            return self._files[key][1]
        folder = _check_destination(dest)
        remove_stale(folder, dest.name)
        tmp = folder / temp_name(dest.name)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))   # the mode open() would give
        except OSError as exc:
            raise OutputPathError(dest, f"cannot create a file in {folder}: {exc.strerror or exc}") from None
        self._files[key] = (dest, tmp)
        return tmp

    def directory(self, path) -> Path:
        """Stage output folder ``path`` and return the folder to write into: a new staging folder beside it,
        renamed to ``path`` at the commit (merged into ``path`` file by file if ``path`` exists by then).
        ``path`` itself is created only then, and only if its parent folder exists."""
        self._check_open()
        dest = Path(path)
        key = os.path.abspath(dest)
        if key in self._dirs:
            return self._dirs[key]
        parent = _check_destination(dest, folder_ok=True)
        remove_stale(parent, dest.name)
        if dest.is_dir():
            remove_stale(dest)
        stage = parent / temp_name(dest.name)
        try:
            stage.mkdir()
        except OSError as exc:
            raise OutputPathError(dest, f"cannot create a folder in {parent}: {exc.strerror or exc}") from None
        self._dirs[key] = stage
        return stage

    @contextlib.contextmanager
    def open(self, path, mode: str = "w", encoding: str | None = "utf-8", newline: str | None = None):
        """Write destination ``path`` through its staged file (the handle is flushed and synced to disk on
        success; an error of the disk is an :class:`OutputError` naming ``path``). A file inside a staging
        folder of this set is written in place: the folder is the staging."""
        self._check_open()
        dest = Path(path)
        if "b" in mode:
            encoding = newline = None
        if self._inside_staged_folder(dest):
            target, key = dest, None
        else:
            target, key = self.reserve(dest), os.path.abspath(dest)
            self._written.discard(key)
        try:
            handle = open(target, mode, encoding=encoding, newline=newline)
        except OSError as exc:
            raise OutputError(dest, exc) from None
        try:
            with handle:
                yield handle
                try:
                    handle.flush()
                    os.fsync(handle.fileno())
                except OSError as exc:
                    raise OutputError(dest, exc) from None
        except OSError as exc:
            if isinstance(exc, OutputError):
                raise
            raise OutputError(dest, exc) from None
        if key is not None:
            self._written.add(key)

    def write_text(self, path, text: str) -> None:
        with self.open(path, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)

    # ------------------------------------------------------------ ending
    def _check_open(self):
        if self.signum is not None:
            # a signal discarded the set and its Aborted was swallowed on the way up (raised inside a
            # finaliser or a callback, where Python only prints it): the call is still being stopped
            raise Aborted(self.signum)
        if self.state != "open":
            raise RuntimeError(f"this set of outputs is {self.state}")

    def _plan(self):
        """``(renames, created folders)``: every (staged file, destination) of the commit, in order."""
        plan, make = [], []
        for key, (dest, tmp) in self._files.items():
            if key in self._written:
                plan.append((tmp, dest, False))
        for key, stage in self._dirs.items():
            dest = Path(key)
            if not dest.exists():
                plan.append((stage, dest, True))
                continue
            for root, dirs, files in os.walk(stage):
                rel = Path(root).relative_to(stage)
                for d in sorted(dirs):
                    if not (dest / rel / d).is_dir():
                        make.append(dest / rel / d)
                plan.extend((Path(root) / f, dest / rel / f, False) for f in sorted(files))
        return plan, make

    def commit(self) -> None:
        """Rename every written output into place (signals held back meanwhile). If a rename fails, the
        outputs already renamed get their old contents back (or disappear if they had none) and the error
        is an :class:`OutputError` naming the destination; the staged files are removed in either case."""
        self._check_open()
        with _signals_blocked():
            done, made, backups = [], [], []
            try:
                plan, make = self._plan()
                current = None
                for folder in make:
                    current = folder
                    folder.mkdir()
                    made.append(folder)
                for src, dest, whole in plan:
                    current = dest
                    backup = None
                    if not whole and dest.is_file():
                        backup = _folder(dest) / temp_name(dest.name)
                        try:
                            os.link(dest, backup)
                            backups.append(backup)
                        except OSError:
                            backup = None      # no hard links here: the old file cannot be restored
                    os.replace(src, dest)
                    done.append((dest, backup, whole))
            except OSError as exc:
                for dest, backup, whole in reversed(done):
                    with contextlib.suppress(OSError):
                        if backup is not None:
                            os.replace(backup, dest)
                        elif whole:
                            shutil.rmtree(dest, ignore_errors=True)
                        else:
                            os.unlink(dest)
                for folder in reversed(made):
                    with contextlib.suppress(OSError):
                        os.rmdir(folder)
                self.discard()
                for b in backups:
                    _remove(b)
                raise OutputError(current if current is not None else "output", exc) from None
            for b in backups:
                _remove(b)
            self.state = "committed"
            self._cleanup()

    def discard(self) -> None:
        """Remove every staged file and folder; no destination changes. Safe to call more than once, and
        from a signal handler."""
        if self.state == "open":
            self.state = "discarded"
        self._cleanup()

    def _cleanup(self):
        for _, tmp in list(self._files.values()):
            _remove(tmp)
        for stage in list(self._dirs.values()):
            _remove(stage)


def one_set():
    """A context for writes that belong together: the innermost open :class:`OutputSet` (the call's, which
    commits them with its other outputs), or outside one a new set committed when the block ends."""
    return contextlib.nullcontext(_ACTIVE[-1]) if _ACTIVE else OutputSet()


def discard_all(signum: int | None = None) -> None:
    """Discard every open set (what the signal handler does first, naming its signal: a set discarded by a
    signal raises :class:`Aborted` again if it is used afterwards)."""
    for outputs in list(_ACTIVE):
        if signum is not None and outputs.state == "open":
            outputs.signum = signum
        outputs.discard()


@contextlib.contextmanager
def handle_signals():
    """While open, SIGINT, SIGTERM and SIGHUP discard every open :class:`OutputSet` and raise
    :class:`Aborted` (a KeyboardInterrupt). Only in the main thread, and not for a signal the caller ignores
    (``nohup``); the previous handlers come back at the end."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        discard_all(signum)
        raise Aborted(signum)

    old = {}
    try:
        for s in SIGNALS:
            if signal.getsignal(s) is signal.SIG_IGN:     # ignored by the caller (nohup): stays ignored
                continue
            old[s] = signal.signal(s, handler)
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def atomic_write(path, mode: str = "w", encoding: str | None = "utf-8", newline: str | None = None,
                 alone: bool = False):
    """Open ``path`` for writing as an output of the innermost open :class:`OutputSet` (renamed into place
    with the others when the set commits), or, outside a set or with ``alone`` (a cache, not an output of
    the call), as a set of its own committed when the block ends.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
    >>> with atomic_write(p) as f:
    ...     _ = f.write("hello")
    >>> p.read_text()
    'hello'
    """
    if _ACTIVE and not alone:
        with _ACTIVE[-1].open(path, mode, encoding=encoding, newline=newline) as handle:
            yield handle
        return
    outputs = OutputSet()
    try:
        with outputs.open(path, mode, encoding=encoding, newline=newline) as handle:
            yield handle
    except BaseException:
        outputs.discard()
        raise
    outputs.commit()


def write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically; ``'-'`` writes standard output."""
    import sys

    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    with atomic_write(path, "w", encoding="utf-8", newline="\n") as handle:
        handle.write(text)
