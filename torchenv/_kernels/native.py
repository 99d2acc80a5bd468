"""The native library: compile ``native.c`` on first use, verify the cached build, load it, or do without.

This module owns the *library*, not its use: :mod:`~torchenv._kernels.bindings` declares its entry points,
:mod:`~torchenv._kernels.ops` wraps them as torch operators and :mod:`~torchenv._kernels.dispatch` decides
when they run. Eager torch spends most of a direction lookup in its temporaries (some fifteen elementwise
passes over the pixels for one ``grid_sample``); ``native.c`` does the direction -> uv math and the filtering
in one pass per pixel, the bilinear conversions with each texel's taps computed on the fly, the area
conversions as precomputed sparse rows. The torch code stays the definition: it runs for autograd, CUDA,
float64, ONNX export and jit tracing, and the tests pin the kernels to it.

The kernels are compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) into
``$TORCHENV_CACHE`` (default ``~/.cache/torchenv``), a second or so once per machine. Each cached library has
its size and sha256 beside it (``native-*.so.sha256``) and is checked before it is loaded: a truncated or
damaged one (a full disk, a killed copy), or one without that record, is built again instead of crashing the
process. The whole build, every flag set tried, is bounded by ``$TORCHENV_BUILD_TIMEOUT`` seconds (default 60,
:data:`BUILD_TIMEOUT`); a compiler still running then is killed with its children. Without a compiler, or when
the build fails or runs out of time, a warning says so and everything runs on the torch paths, only slower.
``TORCHENV_NATIVE=0`` is the user's own choice of those paths and is silent; :func:`disabled` chooses them
for a block of code in one thread.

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
import subprocess
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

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


def _record(lib: Path) -> Path:
    """The file beside a cached library that holds its size and sha256."""
    return lib.with_name(lib.name + ".sha256")


def _digest(path: Path) -> str:
    data = path.read_bytes()
    return f"{len(data)} {hashlib.sha256(data).hexdigest()}"


def _intact(lib: Path) -> bool:
    """Whether ``lib`` is the complete file its build recorded: loading a truncated library is a SIGBUS, not an
    error that could be caught, so it is checked first (a missing or unreadable record counts as damage)."""
    try:
        want = _record(lib).read_text().strip()
        size = lib.stat().st_size
    except OSError:
        return False
    if want.split(" ")[0] != str(size):  # the cheap test first
        return False
    try:
        return _digest(lib) == want
    except OSError:
        return False


def _write_atomic(path: Path, data: str) -> None:
    # not mkstemp: its 0600 would hide the record from the other users of a shared cache (the umask applies)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _compile(cc: str, lib: Path, deadline: float, budget: float) -> bool:
    """Compile ``native.c`` into ``lib`` by ``deadline`` (``budget`` seconds after the build began), with its
    record (each written beside its place, synced, then renamed: a concurrent first use never reads half a file).
    """
    lib.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    try:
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
                        os.fsync(f.fileno())
                    # the record first: a library seen without its own record is only built again
                    _write_atomic(_record(lib), _digest(Path(tmp)))
                    os.replace(tmp, lib)
                except OSError as e:  # a full disk, a read-only cache
                    err = repr(e)
                    break
                return True
            err = r.stderr[-2000:]
        warnings.warn(f"torchenv: compiling {_SOURCE.name} failed, the CPU fast paths fall back to torch "
                      f"(slower):\n{err}", stacklevel=4)
        return False
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _build() -> Library | None:
    budget = _build_timeout()
    deadline = time.monotonic() + budget
    cc = _compiler()
    if cc is None:
        warnings.warn("torchenv: no C compiler found; the CPU fast paths fall back to torch (slower)", stacklevel=3)
        return None
    src = _SOURCE.read_bytes()
    key = hashlib.sha256(src + cc.encode() + _cpu_tag(cc, deadline).encode() + " ".join(_FLAGS).encode())
    cache = os.environ.get("TORCHENV_CACHE") or Path.home() / ".cache" / "torchenv"
    lib = Path(cache) / f"native-{key.hexdigest()[:16]}.so"
    if not _intact(lib) and not _compile(cc, lib, deadline, budget):  # missing, truncated, damaged or unrecorded
        return None
    try:
        dll = ctypes.CDLL(str(lib))
    except OSError:  # intact but not loadable (removed meanwhile, or not for this loader): build it again, once
        if not _compile(cc, lib, deadline, budget):
            return None
        dll = ctypes.CDLL(str(lib))
    return bind(dll)  # every entry point declared, or an AttributeError: the torch paths then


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
