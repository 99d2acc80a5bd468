"""The native library: compile ``native.c`` on first use, verify the cached build, load it, or do without.

This module owns the *library*, not its use: :mod:`~torchenv._kernels.bindings` declares its entry points,
:mod:`~torchenv._kernels.ops` wraps them as torch operators and :mod:`~torchenv._kernels.dispatch` decides
when they run. Eager torch spends most of a direction lookup in its temporaries (some fifteen elementwise
passes over the pixels for one ``grid_sample``); ``native.c`` does the direction -> uv math and the filtering
in one pass per pixel, the bilinear conversions with each texel's taps computed on the fly, the area
conversions as precomputed sparse rows. The torch code stays the definition: it runs for autograd, CUDA,
float64, ONNX export and jit tracing, and the tests pin the kernels to it.

The kernels are compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) into
``$TORCHENV_CACHE`` (default ``~/.cache/torchenv``), a second or so once per machine. The whole build, every
flag set tried, is bounded by ``$TORCHENV_BUILD_TIMEOUT`` seconds (default 60, :data:`BUILD_TIMEOUT`); a
compiler still running then is killed with its children. Without a compiler, or when the build fails or runs out
of time, a warning says so and everything runs on the torch paths, only slower. ``TORCHENV_NATIVE=0`` is the
user's own choice of those paths and is silent; :func:`disabled` chooses them for a block of code in one thread.

Loading a library runs its code (its constructors run inside ``dlopen``), so only a library that no one but this
user (or root) can have written is loaded:

* The cache directory must be owned by this user and writable by no one else, and every directory above it owned
  by root or this user and writable by no one else unless sticky (``/tmp``): any other directory on the way
  lets someone else swap the entries below it. The path is walked from ``/`` one directory at a time with
  ``O_NOFOLLOW`` and each opened directory checked with ``fstat``; everything after works on the opened
  directory, not on its name. A cache directory shared with others (owned by another user, or group- or
  world-writable, like a shared ``1777`` cache) is not used itself: this user's builds go to its subdirectory
  ``<uid>``, created ``0700``. (A name in a shared directory can be swapped, but the subdirectory is held open
  and checked from then on, so a swap only makes the check fail.) Where none of this holds, one warning says
  why and the torch paths run.
* The library and its record are opened with ``O_NOFOLLOW`` (a symbolic link is never followed) and must be
  regular files owned by this user and writable by no one else; the library is hashed through that
  descriptor and loaded through it too (``/proc/self/fd/N``; elsewhere from a private copy of the bytes
  checked), so what is loaded is what was checked.
* Each cached library has its size and sha256 beside it (``native-*.so.sha256``). The record is an *integrity*
  check: a truncated or damaged library (a full disk, a killed copy), or one without its record, is built again
  instead of crashing the process (a truncated library is a SIGBUS, not an error). It is no proof of *origin*:
  whoever writes a library can write its record. The origin is proven by ownership (the checks above: only
  this user's own processes can have put either file there), and what was built by the name: the file name
  is a hash of the source, the compiler command, the CPU's features and the flags, so a library of another
  source, compiler command, CPU or flags has another name. Binding the same inputs into the record as well would
  prove nothing more (the same writer writes both).

Builds are compiled in a private temporary directory and published into the cache (library and record each
written beside its place, synced, then renamed), mode ``0644`` whatever the umask.

Threads come from the OpenMP runtime torch uses, so the kernels share torch's fork rules: forked
``DataLoader`` workers run one thread (and no parallel region at all); a forked child that raises its thread
count can hang in OpenMP, as torch's own kernels do there (use the ``spawn`` or ``forkserver`` start method).

May import: torch and the other ``torchenv._kernels`` modules below it (``bindings``).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import signal
import stat
import subprocess
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

from torchenv._files import write_bytes
from torchenv._kernels import _library_slot
from torchenv._kernels.bindings import Library, bind

__all__ = ["available", "disabled", "library", "BUILD_TIMEOUT"]

_SOURCE = Path(__file__).with_name("native.c")
_FLAGS = ["-O3", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared", "-std=c11"]
BUILD_TIMEOUT = 60.0
"""Seconds the whole build may take (all flag sets together) unless ``$TORCHENV_BUILD_TIMEOUT`` says otherwise."""

_lock = threading.Lock()
_lib: Library | None = None
_tried = False
_off = threading.local()  # .depth: nesting of disabled() in this thread

def _run(cmd: list[str], deadline: float, stdin: str = "") -> subprocess.CompletedProcess[str] | None:
    """Run ``cmd`` until ``deadline`` (``time.monotonic()``); ``None`` if it had to be killed then.

    It runs in its own session so that a hung compiler is killed with its children (``cc1``, ``as``, ``ld``),
    which killing the driver alone would leave running.
    """
    left = deadline - time.monotonic()
    if left <= 0:
        return None
    p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         errors="replace", start_new_session=True)  # a localised message is no reason to fail
    try:
        out, err = p.communicate(stdin, timeout=left)
    except BaseException as e:  # the deadline, or Ctrl-C (which the new session no longer passes on)
        with contextlib.suppress(OSError):
            if hasattr(os, "killpg"):
                os.killpg(p.pid, signal.SIGKILL)
            else:
                p.kill()
        p.wait()
        for f in (p.stdin, p.stdout, p.stderr):  # a child that left the group may still hold them: do not wait
            with contextlib.suppress(OSError):
                f.close()
        if isinstance(e, subprocess.TimeoutExpired):
            return None
        raise
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def _build_timeout() -> float:
    value = os.environ.get("TORCHENV_BUILD_TIMEOUT")
    if not value:
        return BUILD_TIMEOUT
    try:
        t = float(value)
    except ValueError:
        t = -1.0
    if not t > 0:  # also NaN
        warnings.warn(f"torchenv: TORCHENV_BUILD_TIMEOUT must be a positive number of seconds, got {value!r}; "
                      f"using {BUILD_TIMEOUT:g}", stacklevel=4)
        return BUILD_TIMEOUT
    return t


def _cpu_tag(cc: str, deadline: float) -> str:
    # -march=native code must not be loaded on another CPU sharing the cache directory: key it on the CPU's
    # feature flags, or where those cannot be read, on the ISA macros the compiler enables for this CPU.
    try:
        info = Path("/proc/cpuinfo").read_text()
        flags = next((ln for ln in info.splitlines() if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    if not flags:
        with contextlib.suppress(OSError):
            r = _run([cc, "-march=native", "-E", "-dM", "-"], deadline)
            flags = r.stdout if r is not None else ""
    return f"{platform.machine()}|{flags}"


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


_DIR = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
# O_NONBLOCK: a FIFO planted under a library's name must not block the open (no effect on regular files)
_FILE = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)


class _NotPrivate(Exception):
    """The cache cannot be made private to this user: the message says which directory and why."""


def _record(name: str) -> str:
    """The file beside a cached library that holds its size and sha256."""
    return name + ".sha256"


def _digest(data: bytes) -> str:
    return f"{len(data)} {hashlib.sha256(data).hexdigest()}"


def _writable(st: os.stat_result) -> str:
    who = " and ".join(w for w, bit in (("its group", 0o020), ("others", 0o002)) if st.st_mode & bit)
    return f"writable by {who} (mode {stat.S_IMODE(st.st_mode):o})"


def _foreign(st: os.stat_result) -> str | None:
    """Why a file or directory may hold what another user wrote (``None``: only this user, or root, can have)."""
    if st.st_uid != os.geteuid():
        return f"owned by uid {st.st_uid}"
    if st.st_mode & 0o022:
        return _writable(st)
    return None


def _swappable(st: os.stat_result) -> str | None:
    """Why another user could replace the entries of a directory above the cache (``None``: no one could)."""
    if st.st_uid not in (0, os.geteuid()):
        return f"owned by uid {st.st_uid}"
    if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:  # sticky: others cannot rename what is not theirs
        return _writable(st)
    return None


def _open_dir(name: str, parent: int) -> int:
    """Open (created ``0700`` if missing) the directory ``name`` in ``parent``, never through a symbolic link."""
    try:
        return os.open(name, _DIR, dir_fd=parent)
    except FileNotFoundError:
        with contextlib.suppress(FileExistsError):  # another first use created it meanwhile
            os.mkdir(name, 0o700, dir_fd=parent)
        return os.open(name, _DIR, dir_fd=parent)


def _private_dir(cache: Path) -> tuple[int, Path]:
    """A descriptor of the directory this user's builds live in, and its path: ``cache`` itself where it is
    private, else its subdirectory ``<uid>``; a :class:`_NotPrivate` where neither can be trusted.

    Symbolic links in the configured path are resolved first (a link is judged by the directories it leads
    through); the resolved path is then walked with ``O_NOFOLLOW``, so a link planted after that is refused,
    not followed.
    """
    path = Path(os.path.realpath(cache))
    fd = os.open(path.anchor, _DIR)
    try:
        for i, name in enumerate(path.parts[1:], 1):
            why = _swappable(os.fstat(fd))
            if why is not None:
                raise _NotPrivate(f"{Path(*path.parts[:i])} is {why}")
            sub = _open_dir(name, fd)
            os.close(fd)
            fd = sub
        if _foreign(os.fstat(fd)) is None:
            return fd, path
        sub = _open_dir(str(os.geteuid()), fd)
        os.close(fd)
        fd = sub
        why = _foreign(os.fstat(fd))
        if why is not None:
            raise _NotPrivate(f"{path} is shared, and its per-user directory {path / str(os.geteuid())} is {why}")
        return fd, path / str(os.geteuid())
    except BaseException:
        os.close(fd)
        raise


def _read(fd: int) -> bytes:
    with os.fdopen(os.dup(fd), "rb") as f:
        f.seek(0)
        return f.read()


def _open_checked(folder: int, name: str) -> int | None:
    """A descriptor of the library ``name`` in ``folder`` if it and its record are this user's own regular files
    and the library is the complete file its record describes; ``None`` otherwise (built again then).

    Loading a truncated library is a SIGBUS, not an error that could be caught, so it is checked first.
    """
    try:
        fd = os.open(name, _FILE, dir_fd=folder)  # a symbolic link: ELOOP
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or _foreign(st) is not None:
            raise OSError(name)
        rfd = os.open(_record(name), _FILE, dir_fd=folder)
        try:
            rst = os.fstat(rfd)
            if not stat.S_ISREG(rst.st_mode) or _foreign(rst) is not None:
                raise OSError(_record(name))
            want = _read(rfd).decode("ascii", "replace").strip()
        finally:
            os.close(rfd)
        if want.split(" ")[0] != str(st.st_size) or _digest(_read(fd)) != want:  # the cheap test first
            raise OSError(name)
        return fd
    except OSError:
        os.close(fd)
        return None


def _publish(folder: int, name: str, data: bytes) -> None:
    """The built library and its record into the cache. The record first: a library seen without its own
    record is only built again."""
    # Through the package's one file writer, in the checked directory's descriptor (no path to swap), at mode
    # 0644 whatever the umask (the loader refuses files that others may write).
    write_bytes(_record(name), _digest(data).encode(), overwrite=True, mode=0o644, dir_fd=folder)
    write_bytes(name, data, overwrite=True, mode=0o644, dir_fd=folder)


def _compile(cc: str, folder: int, name: str, deadline: float, budget: float) -> bool:
    """Compile ``native.c`` and publish it as ``name`` in ``folder`` by ``deadline`` (``budget`` seconds after
    the build began). The compiler writes into a private temporary directory, never into the cache."""
    with tempfile.TemporaryDirectory(prefix="torchenv-build-") as tmpdir:
        tmp = os.path.join(tmpdir, "native.so")
        # Some compilers or CPUs have no -march=native; without OpenMP, Python threads split the work.
        # 512-bit vectors where the CPU has them (the direction math gains ~20%); elsewhere the flag is inert
        # or unknown, and the next set is tried.
        err = ""
        for extra in (["-march=native", "-mprefer-vector-width=512", "-fopenmp"], ["-march=native", "-fopenmp"],
                      ["-fopenmp"], ["-march=native"], []):
            r = _run([cc, *_FLAGS, *extra, "-o", tmp, str(_SOURCE), "-lm"], deadline)
            if r is None:
                warnings.warn(f"torchenv: compiling {_SOURCE.name} with {cc} did not finish in the "
                              f"{budget:g} s allowed ($TORCHENV_BUILD_TIMEOUT); the CPU fast paths fall back to "
                              "torch (slower)", stacklevel=4)
                return False
            if r.returncode == 0:
                try:
                    with open(tmp, "rb") as f:
                        data = f.read()
                    _publish(folder, name, data)
                except OSError as e:  # a full disk, a read-only cache
                    err = repr(e)
                    break
                return True
            err = r.stderr[-2000:]
    warnings.warn(f"torchenv: compiling {_SOURCE.name} failed, the CPU fast paths fall back to torch "
                  f"(slower):\n{err}", stacklevel=4)
    return False


def _dlopen(fd: int, path: Path) -> ctypes.CDLL:
    """Load the library open on ``fd``: through the descriptor where the system names it (Linux), else from a
    private copy of its bytes; never by its name in the cache, which could be swapped after the check."""
    proc = f"/proc/self/fd/{fd}"
    if os.path.exists(proc):
        return ctypes.CDLL(proc)
    with tempfile.TemporaryDirectory(prefix="torchenv-load-") as tmpdir:
        copy = os.path.join(tmpdir, path.name)
        with open(copy, "wb") as f:
            f.write(_read(fd))
        return ctypes.CDLL(copy)  # mapped now: the copy may go


def _fresh(cc: str, folder: int, name: str, deadline: float, budget: float) -> int | None:
    """Build ``name`` into ``folder`` and open it as :func:`_open_checked` does; ``None`` where the build failed
    (it said why)."""
    if not _compile(cc, folder, name, deadline, budget):
        return None
    fd = _open_checked(folder, name)
    if fd is None:  # only this user's processes write here: one of them replaced it with something unfinished
        raise OSError(f"the library just built as {name} did not pass its checks")
    return fd


def _load_checked(cc: str, folder: int, name: str, path: Path, deadline: float, budget: float) -> ctypes.CDLL | None:
    """Load ``name`` from ``folder`` once it passes :func:`_open_checked`, building it first where it does not
    (missing, truncated, damaged, unrecorded or not this user's); ``None`` where the build failed."""
    fd = _open_checked(folder, name)
    if fd is None and (fd := _fresh(cc, folder, name, deadline, budget)) is None:
        return None
    try:
        return _dlopen(fd, path)
    except OSError:  # intact but not loadable (not for this loader): build it again, once
        pass
    finally:
        os.close(fd)
    if (fd := _fresh(cc, folder, name, deadline, budget)) is None:
        return None
    try:
        return _dlopen(fd, path)
    finally:
        os.close(fd)


def _name(cc: str, deadline: float) -> str:
    """The cache's file name for the library ``cc`` builds on this CPU: a hash of everything the build depends on
    (the source, the compiler command, the CPU's features, the flags), so that another build has another name."""
    key = hashlib.sha256(_SOURCE.read_bytes() + cc.encode() + _cpu_tag(cc, deadline).encode()
                         + " ".join(_FLAGS).encode())
    return f"native-{key.hexdigest()[:16]}.so"


def _build() -> Library | None:
    if os.open not in os.supports_dir_fd or not hasattr(os, "O_NOFOLLOW"):
        warnings.warn("torchenv: this platform cannot check who wrote a cached library (no O_NOFOLLOW or dir_fd); "
                      "the CPU fast paths fall back to torch (slower)", stacklevel=3)
        return None
    budget = _build_timeout()
    deadline = time.monotonic() + budget
    cc = _compiler()
    if cc is None:
        warnings.warn("torchenv: no C compiler found; the CPU fast paths fall back to torch (slower)", stacklevel=3)
        return None
    name = _name(cc, deadline)
    cache = os.environ.get("TORCHENV_CACHE") or Path.home() / ".cache" / "torchenv"
    try:
        folder, where = _private_dir(Path(cache))
    except _NotPrivate as e:
        warnings.warn(f"torchenv: the kernel cache is not private to this user ({e}), so no library is built or "
                      "loaded there; set TORCHENV_CACHE to a directory of your own. The CPU fast paths fall back "
                      "to torch (slower)", stacklevel=3)
        return None
    try:
        dll = _load_checked(cc, folder, name, where / name, deadline, budget)
    finally:
        os.close(folder)
    if dll is None:
        return None
    lib = bind(dll)  # every entry point declared, or an AttributeError: the torch paths then
    lib.path = str(where / name)  # the name in the cache, not the descriptor it was loaded through
    return lib


def _load() -> Library | None:
    global _lib, _tried
    if not _tried:
        with _lock:
            if not _tried:
                if os.environ.get("TORCHENV_NATIVE", "1") != "0":
                    try:
                        _lib = _build()
                    except Exception as e:  # no home or cache directory, unloadable library: stay on torch
                        warnings.warn(f"torchenv: native kernels unavailable ({e!r}); using torch", stacklevel=2)
                _tried = True
    return _lib


def library() -> Library | None:
    """The loaded kernels (built on first use), or ``None`` where they cannot be built or ``TORCHENV_NATIVE=0``."""
    return _load()


_library_slot.LOADER[:] = [library]  # for _first_use, the first use inside a traced graph


def available() -> bool:
    """Whether the native kernels are in use (built, loaded and not :func:`disabled` in this thread).

    Under ``torch.compile`` the answer is part of the compiled code's guards: a model compiled outside a
    :func:`disabled` block and called inside it is compiled again, on the torch path.
    """
    if getattr(_off, "depth", 0) != 0:
        return False
    if _tried:  # two globals: all that torch.compile traces (and guards on) once the library was looked for
        return _lib is not None
    if torch.compiler.is_compiling():  # the first use is in a graph being traced, and a build cannot be traced
        from torchenv._kernels import _first_use  # (only then: importing it imports Dynamo, seconds)

        return _first_use.loaded()
    return _load() is not None


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the torch paths only, in this thread, inside the block (to compare them, or to rule the kernels out)."""
    _off.depth = getattr(_off, "depth", 0) + 1
    try:
        yield
    finally:
        _off.depth -= 1
