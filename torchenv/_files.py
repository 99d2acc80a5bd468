"""The one way torchenv writes files: plan every output before any work, then publish each one atomically.

Every file the package writes goes through here: images and cube faces, JSON reports, baked lighting, demo
frames, ONNX models, the kernel library and the batch journal. So each guarantee holds by construction for
every command, current and future:

* **Planned first** (:class:`OutputPlan`): a command names every file it reads and writes, and the plan refuses,
  before anything is computed, an output that is an input (by path, through symbolic links, or as a hard link
  to one), two writers of one output, an output that exists without ``overwrite``, a directory, FIFO or other
  non-regular file where a file is expected (input or output: opening a FIFO would hang), an output whose
  directory is missing or not writable. Each refusal is a :class:`PlanError` naming the path the user gave.
* **Published atomically** (:func:`publish`, :func:`publish_all`): a file is written to a hidden temporary file
  beside its target, ``.NAME.tmp-PID-HOST-RANDOM.EXT`` (the real extension last, so that image writers pick the
  format), flushed to disk, and moved into place only once complete. Without ``overwrite`` the move is a hard
  link that fails if the target exists, so of several concurrent writers of one new path exactly one wins and
  the others get :class:`FileExistsError`; where a filesystem has no hard links the name is claimed with an
  exclusive create first (readers may then see an empty file for a moment). With ``overwrite`` the temporary
  file is renamed over the target. A set of files (six cube faces, a bake) is written to temporaries first and
  published in order; without ``overwrite``, if one target turns out to exist, the ones already published (if
  still ours) are removed again, so the set is all or nothing as far as a filesystem allows.
* **No debris**: a temporary file is removed on any failure, ``KeyboardInterrupt`` included. One left by a
  killed writer is removed by the next write of its target: those of a process of this host that no longer
  runs, and those whose writer cannot be checked (another host, an older naming without a pid) once older than
  an hour. A running writer's temporary file is never removed. Files in a directory of the writer's own that
  it removes whole (the batch journal) skip that scan (``clean=False``).

The bottom of the package: the standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import socket
import stat
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

__all__ = [
    "PathLike",
    "PlanError",
    "OutputPlan",
    "file_ids",
    "check_input_file",
    "publish",
    "publish_all",
    "write_bytes",
    "write_json",
    "check_target",
]

PathLike = str | os.PathLike

# A temporary file whose writer cannot be checked (another host) is stale after this long.
STALE_AGE_S = 3600.0
# os.link errors that mean "this filesystem has no hard links", not "the target exists".
_NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS}
# The part between ".NAME.tmp-" and the extension: "PID-HOST-RANDOM", or an older "RANDOM".
_TMP_TAIL = re.compile(r"(?:(?P<pid>\d+)-(?P<host>[0-9a-f]{8})-)?[0-9a-f]+")


class PlanError(ValueError):
    """A plan refused before any work: an output that is an input, two writers of one file, an existing output
    without overwrite, a path that is not a regular file, a missing or read-only directory. The command line
    reports it with exit status 2."""


# --------------------------------------------------------------------------------------------- planning


def file_ids(path: PathLike) -> list[object]:
    """Keys that identify ``path`` as a file: its resolved path, and its ``(device, inode)`` when it exists
    (hard links, case-insensitive filesystems)."""
    name = os.fspath(path)
    keys: list[object] = [os.path.normcase(os.path.realpath(name))]
    with contextlib.suppress(OSError):
        st = os.stat(name)
        keys.append((st.st_dev, st.st_ino))
    return keys


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def check_input_file(path: PathLike, what: str = "input") -> None:
    """Raise :class:`PlanError` unless ``path`` is an existing regular file (following links): a directory or a
    FIFO where a file is read would fail late, or hang."""
    name = os.fspath(path)
    try:
        st = os.stat(name)
    except FileNotFoundError:
        raise PlanError(f"{what} {name} does not exist") from None
    except OSError as e:
        raise PlanError(f"cannot read {what} {name}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise PlanError(f"{what} {name} is {_kind(st.st_mode)}, not a file")


def _check_output_path(name: str, overwrite: bool, make_dirs: bool) -> None:
    try:
        st = os.stat(name)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise PlanError(f"cannot write {name}: {e.strerror or e}") from None
    if st is None and os.path.islink(name):
        raise PlanError(f"output {name} is a dangling symbolic link; remove it or choose another output")
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise PlanError(f"output {name} is {_kind(st.st_mode)}, not a file; choose another output")
        if not overwrite:
            raise PlanError(f"refusing to overwrite {name} (pass --overwrite)")
    parent = os.path.dirname(os.path.abspath(name))
    probe = parent
    while not os.path.isdir(probe):  # the nearest existing ancestor must take new entries
        if os.path.lexists(probe) or not make_dirs:
            what = "is not a directory" if os.path.lexists(probe) else "does not exist"
            raise PlanError(f"cannot write {name}: its directory {_shown(probe, name)} {what}")
        probe = os.path.dirname(probe)
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PlanError(f"cannot write {name}: directory {_shown(probe, name)} is not writable")


def _what(owner: str, path: str) -> str:
    """How a refusal names an output: by the option that gave it (``--report FILE``), else as an output."""
    return f"{owner} {path}" if owner.startswith("--") else f"output {path}"


def _shown(directory: str, given: str) -> str:
    """``directory`` as the user would write it: relative when ``given`` was."""
    if os.path.isabs(given):
        return directory
    rel = os.path.relpath(directory)
    return "." if rel == "." else rel


@dataclass
class OutputPlan:
    """Every file a job reads and writes, checked as a whole before any work (:meth:`check`).

    ``owner`` names who reads or writes a file (an input of a directory job) so that a refusal can say which.
    Directories the job creates are named with :meth:`directory` (they may be missing; ``make_dirs`` allows
    the outputs' missing parents under them).

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp()
        >>> src = os.path.join(d, "sky.exr"); open(src, "wb").close()
        >>> plan = OutputPlan()
        >>> plan.read(src)
        >>> _ = plan.write(src)
        >>> plan.check()  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchenv._files.PlanError: output ... is the input ...: inputs are never overwritten; choose another output
    """

    overwrite: bool = False
    reads: list[tuple[str, str]] = field(default_factory=list)  # (path, owner)
    writes: list[tuple[str, str, bool]] = field(default_factory=list)  # (path, owner, overwrite)
    dirs: list[str] = field(default_factory=list)

    def read(self, path: PathLike, owner: str | None = None) -> None:
        """An input file (checked to be a regular file)."""
        self.reads.append((os.fspath(path), owner or os.fspath(path)))

    def write(self, path: PathLike, owner: str | None = None, *, overwrite: bool | None = None) -> str:
        """An output file; ``overwrite`` (default: the plan's) allows replacing an existing one."""
        name = os.fspath(path)
        self.writes.append((name, owner or name, self.overwrite if overwrite is None else overwrite))
        return name

    def directory(self, path: PathLike) -> None:
        """A directory the job creates if missing (:meth:`make_dirs`)."""
        self.dirs.append(os.fspath(path))

    def check(self) -> None:
        """Refuse the plan (:class:`PlanError`) if any output is an input, has two writers, exists without
        overwrite, or is not a writable regular-file path; and if any input is not a regular file."""
        inputs: dict[object, tuple[str, str]] = {}
        for path, owner in self.reads:
            check_input_file(path, "input" if owner == path else f"{owner} input")
            for key in file_ids(path):
                inputs.setdefault(key, (path, owner))
        for d in self.dirs:
            if os.path.lexists(d) and not os.path.isdir(d):
                raise PlanError(f"output directory {d} is a file; choose a directory")
            for key in file_ids(d):
                if key in inputs:
                    raise PlanError(f"output directory {d} is the input {inputs[key][0]}; choose another")
        written: dict[object, tuple[str, str]] = {}
        dirs = [os.path.realpath(d) for d in self.dirs]
        for path, owner, overwrite in self.writes:
            ids = file_ids(path)
            hit = next((inputs[k] for k in ids if k in inputs), None)
            if hit is not None:
                src, src_owner = hit
                whose = "" if src_owner == src else f" (of {src_owner})"
                raise PlanError(f"{_what(owner, path)} is the input {src}{whose}: inputs are never overwritten; "
                                "choose another output")
            key = ids[0]
            if key in written:
                other, first = written[key]
                if owner.startswith("--"):
                    raise PlanError(f"{_what(owner, path)} is the output {first} (of {other}); choose another")
                if other == owner:
                    raise PlanError(f"{owner} would write {path} twice" + ("" if first == path else f" (as {first})"))
                raise PlanError(f"{other} and {owner} would both be written to {path}"
                                + ("" if first == path else f" (as {first})")
                                + "; write them into separate directories, or rename one")
            written[key] = (owner, path)
            real = os.path.realpath(path)
            under = any(real.startswith(d.rstrip(os.sep) + os.sep) for d in dirs)
            _check_output_path(path, overwrite, make_dirs=under)

    def make_dirs(self) -> None:
        """Create the planned directories (after :meth:`check`, before the first write)."""
        for d in self.dirs:
            os.makedirs(d, exist_ok=True)


# --------------------------------------------------------------------------------------------- publishing


def _host_id() -> str:
    # Fixed width and hex, so the temporary name parses; a pid means something only on its own host.
    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def _temp_path(path: str) -> str:
    head, tail = os.path.split(path)
    stem, ext = os.path.splitext(tail)
    return os.path.join(head, f".{stem}.tmp-{os.getpid()}-{_host_id()}-{secrets.token_hex(4)}{ext}")


def _writer_gone(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would terminate the process there: no liveness check
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # EPERM: it runs, as another user
        return False
    return False


def _remove_stale_temps(path: str, dir_fd: int | None = None) -> None:
    """Remove the temporary files of ``path`` left by killed writers (never one whose writer still runs)."""
    head, tail = os.path.split(path)
    stem, ext = os.path.splitext(tail)
    prefix = f".{stem}.tmp-"
    host = _host_id()
    try:
        entries = list(os.scandir(dir_fd if dir_fd is not None else head or "."))
    except OSError:
        return  # the write itself reports a missing or unreadable directory
    for entry in entries:
        name = entry.name
        if not (name.startswith(prefix) and name.endswith(ext)):
            continue
        m = _TMP_TAIL.fullmatch(name[len(prefix) : len(name) - len(ext)])
        if m is None:
            continue
        with contextlib.suppress(OSError):  # cleaning up must never fail the write
            if m["pid"] is not None and m["host"] == host:
                stale = int(m["pid"]) != os.getpid() and _writer_gone(int(m["pid"]))
            else:
                stale = time.time() - entry.stat(follow_symlinks=False).st_mtime > STALE_AGE_S
            if stale:
                os.remove(entry.path if dir_fd is None else entry.name, dir_fd=dir_fd)


def _exists_error(path: str) -> FileExistsError:
    return FileExistsError(errno.EEXIST, "refusing to overwrite (pass overwrite=True)", path)


def _missing_dir_error(path: str) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, f"cannot write {path}: its directory "
                             f"{os.path.dirname(path) or '.'} does not exist", path)


def _link_new(tmp: str, path: str, dir_fd: int | None = None) -> None:
    """Move the finished ``tmp`` to ``path`` unless ``path`` exists, atomically (FileExistsError if it does)."""
    at = {"src_dir_fd": dir_fd, "dst_dir_fd": dir_fd}
    try:
        os.link(tmp, path, **at)  # fails if path exists, however many writers race for it
    except FileExistsError:
        raise _exists_error(path) from None
    except OSError as e:
        if e.errno not in _NO_HARD_LINKS:
            raise
        try:  # no hard links here: claim the name with an exclusive create, then rename over the claim
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666, dir_fd=dir_fd))
        except FileExistsError:
            raise _exists_error(path) from None
        os.replace(tmp, path, **at)
        return
    os.remove(tmp, dir_fd=dir_fd)


def _sync(path: str, dir_fd: int | None = None) -> None:
    fd = os.open(path, os.O_RDONLY, dir_fd=dir_fd)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_target(path: PathLike, overwrite: bool, dir_fd: int | None = None) -> None:
    """Fail fast, before the work of writing: an existing target without overwrite, a non-file target, or a
    missing directory (named as the caller gave it, never as the temporary file)."""
    path = os.fspath(path)
    try:
        st = os.stat(path, dir_fd=dir_fd, follow_symlinks=dir_fd is None)
    except FileNotFoundError:
        if dir_fd is None and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise _missing_dir_error(path) from None
        return
    if not (stat.S_ISREG(st.st_mode) or stat.S_ISLNK(st.st_mode)):  # a link is replaced, never written through
        raise IsADirectoryError(errno.EISDIR, f"cannot write {path}: it is {_kind(st.st_mode)}", path)
    if not overwrite:
        raise _exists_error(path)


def publish_all(items: Sequence[tuple[PathLike, Callable[[str], None]]], *, overwrite: bool = False,
                sync: bool = True, clean: bool = True, dir_fd: int | None = None) -> None:
    """Write a set of files all or nothing: ``items`` are ``(path, write)``, ``write(tmp)`` making the complete
    file at the temporary path ``tmp`` (same directory and extension as ``path``).

    Args:
        overwrite: replace existing targets (each atomically; the set is then not all or nothing). Without it an
            existing target raises :class:`FileExistsError` before anything is written, and one created
            meanwhile by a concurrent writer makes this call take back what it already published.
        sync: flush each file to disk before it is published (a power cut then leaves the old file or the new,
            never a torn one); off only for files that need survive no more than a killed process.
        clean: first remove the temporary files of killed writers in each target's directory.
        dir_fd: the paths are names in this open directory (``os.open(dir, O_DIRECTORY)``), which a checked
            directory keeps from being swapped under the writer (the kernel cache); ``write`` gets such a name.

    Raises:
        FileExistsError: a target exists and ``overwrite`` is False. FileNotFoundError: a target's directory is
        missing (named as given). IsADirectoryError: a target is a directory or another non-file. Whatever
        ``write`` raises (the temporary files are removed first).
    """
    names = [(os.fspath(p), w) for p, w in items]
    at = {"src_dir_fd": dir_fd, "dst_dir_fd": dir_fd}
    for path, _ in names:
        check_target(path, overwrite, dir_fd)
        if clean:
            _remove_stale_temps(path, dir_fd)
    tmps: list[str] = []
    published: list[tuple[str, int, int]] = []  # (path, st_dev, st_ino) of the files this call created
    try:
        for path, write in names:
            tmps.append(_temp_path(path))
            try:
                write(tmps[-1])
            except FileNotFoundError as e:  # the directory vanished meanwhile: name the caller's path
                if not os.path.isdir(os.path.dirname(os.path.abspath(path))):
                    raise _missing_dir_error(path) from e
                raise
            if sync:
                _sync(tmps[-1], dir_fd)
        for tmp, (path, _) in zip(tmps, names, strict=True):
            if overwrite:
                os.replace(tmp, path, **at)
                continue
            st = os.stat(tmp, dir_fd=dir_fd)
            _link_new(tmp, path, dir_fd)
            published.append((path, st.st_dev, st.st_ino))
    except BaseException:
        # All or nothing: take back the files already published, if they are still the ones written here.
        for path, dev, ino in published:
            with contextlib.suppress(OSError):
                st = os.stat(path, dir_fd=dir_fd, follow_symlinks=False)
                if (st.st_dev, st.st_ino) == (dev, ino):
                    os.remove(path, dir_fd=dir_fd)
        raise
    finally:
        for tmp in tmps:  # leftovers exist only after a failure
            with contextlib.suppress(OSError):  # never hide the error that got us here
                os.remove(tmp, dir_fd=dir_fd)


def publish(path: PathLike, write: Callable[[str], None], *, overwrite: bool = False, sync: bool = True,
            clean: bool = True, dir_fd: int | None = None) -> None:
    """Write one file atomically: ``write(tmp)`` makes it at a temporary path, then it is moved into place
    (:func:`publish_all` of one item: the same arguments and errors)."""
    publish_all([(path, write)], overwrite=overwrite, sync=sync, clean=clean, dir_fd=dir_fd)


def _bytes_writer(data: bytes, mode: int | None, dir_fd: int | None) -> Callable[[str], None]:
    def write(tmp: str) -> None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
        fd = os.open(tmp, flags, 0o666 if mode is None else mode, dir_fd=dir_fd)
        with os.fdopen(fd, "wb") as f:
            if mode is not None:  # exactly this mode, whatever the umask
                os.fchmod(f.fileno(), mode)
            f.write(data)

    return write


def write_bytes(path: PathLike, data: bytes, *, overwrite: bool = False, mode: int | None = None,
                sync: bool = True, clean: bool = True, dir_fd: int | None = None) -> None:
    """``data`` at ``path``, published atomically (:func:`publish`): with the umask's permissions, or exactly
    ``mode``; ``dir_fd`` as for :func:`publish_all`."""
    publish(path, _bytes_writer(data, mode, dir_fd), overwrite=overwrite, sync=sync, clean=clean, dir_fd=dir_fd)


def write_json(path: PathLike, obj: object, *, overwrite: bool = False, indent: int | None = 1,
               sync: bool = True, clean: bool = True) -> None:
    """``obj`` as JSON at ``path``, published atomically (:func:`publish`); the JSON is made before anything is
    written, so an object that cannot be encoded leaves no file.

    Example:
        >>> import tempfile, os, json
        >>> p = os.path.join(tempfile.mkdtemp(), "r.json")
        >>> write_json(p, {"ok": True})
        >>> json.load(open(p))
        {'ok': True}
        >>> write_json(p, {"ok": False})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileExistsError: [Errno 17] refusing to overwrite (pass overwrite=True): '...r.json'
    """
    data = json.dumps(obj, indent=indent).encode("utf-8")
    write_bytes(path, data, overwrite=overwrite, sync=sync, clean=clean)
