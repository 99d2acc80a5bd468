"""Native CPU kernels: the float32 fast paths of sampling and conversion when no gradient is needed.

Eager torch spends most of a direction lookup in its temporaries: some fifteen elementwise passes over the
pixels (two ``atan2``, the validity tests, the grid) for one ``grid_sample``. ``native.c`` does the direction
-> uv math and the bilinear (or trilinear) filtering of the padded textures in one pass per pixel, and the
conversions as a gather of precomputed taps. The torch code stays the definition: it runs for autograd, CUDA,
float64, ONNX export and graph capture, and the tests pin the kernels to it.

The kernels are compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) into
``$TORCHENV_CACHE`` (default ``~/.cache/torchenv``), a second or so once per machine; the work is split over
``torch.get_num_threads()`` threads (``ctypes`` releases the GIL). Each cached library has its size and sha256
beside it (``native-*.so.sha256``) and is checked before it is loaded: a truncated or damaged one (a full disk,
a killed copy), or one without that record, is built again instead of crashing the process. The whole build,
every flag set tried, is bounded by ``$TORCHENV_BUILD_TIMEOUT`` seconds (default 60, :data:`BUILD_TIMEOUT`); a
compiler still running then is killed with its children. Without a compiler, or when the build fails or runs
out of time, a warning says so and everything runs on the torch paths, only slower. ``TORCHENV_NATIVE=0`` is
the user's own choice of those paths and is silent.

Threads come from the OpenMP runtime torch uses, so the kernels share torch's fork rules: forked
``DataLoader`` workers run one thread (and no parallel region at all); a forked child that raises its thread
count can hang in OpenMP, as torch's own kernels do there (use the ``spawn`` or ``forkserver`` start method).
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
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from torch import Tensor

from torchenv._runtime import capturing_graph

__all__ = ["available", "disabled", "usable", "radial", "equirect", "taps", "csr"]

_SOURCE = Path(__file__).with_name("native.c")
_FLAGS = ["-O3", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared", "-std=c11"]
_MIN_PARALLEL = 32768  # pixels below which one thread is faster than handing work out
BUILD_TIMEOUT = 60.0
"""Seconds the whole build may take (all flag sets together) unless ``$TORCHENV_BUILD_TIMEOUT`` says otherwise."""

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_off = threading.local()  # .depth: nesting of disabled() in this thread
_pool: tuple[int, int, ThreadPoolExecutor] | None = None  # (pid, workers, pool)

_i64, _i32, _f64, _f32, _p = ctypes.c_int64, ctypes.c_int, ctypes.c_double, ctypes.c_float, ctypes.c_void_p
_SIGNATURES = {
    "te_radial_f32": [_p, _i64, _i32, _i64, _i64, _p, _i32, _p, _i64, _p, _i64, _i64, _f64, _f64, _i32, _p, _i64,
                      _i64, _i64, _i64, _i64, _i32],
    "te_equirect_f32": [_p, _i64, _i64, _i32, _i32, _i32, _p, _i64, _p, _i64, _i32, _p, _i64, _i64, _f32, _i32,
                        _i64, _i64, _i64, _i32],
    "te_csr_f32": [_p, _i64, _i32, _i64, _p, _p, _p, _p, _i64, _p, _i64, _i64, _i64, _i64, _i32],
    "te_taps_f32": [_p, _i64, _i32, _i64, _i64, _p, _p, _p, _p, _p, _i64, _i64, _i64, _i64, _i64, _i32],
    "te_gather_f32": [_p, _i64, _i32, _i64, _p, _p, _p, _i32, _p, _i64, _i64, _i64, _i64, _i64, _i32],
}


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


def _build() -> ctypes.CDLL | None:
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
    for name, args in _SIGNATURES.items():
        fn = getattr(dll, name)
        fn.argtypes, fn.restype = args, None
    dll.te_openmp.restype = ctypes.c_int
    dll.openmp = bool(dll.te_openmp())
    return dll


def _load() -> ctypes.CDLL | None:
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


def available() -> bool:
    """Whether the native kernels are in use (built, loaded and not :func:`disabled` in this thread)."""
    return getattr(_off, "depth", 0) == 0 and _load() is not None


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the torch paths only, in this thread, inside the block (to compare them, or to rule the kernels out)."""
    _off.depth = getattr(_off, "depth", 0) + 1
    try:
        yield
    finally:
        _off.depth -= 1


def usable(*tensors: Tensor) -> bool:
    """The fast path applies: native kernels available, float32 CPU tensors, no autograd graph to record."""

    if not tensors or capturing_graph():
        return False
    grad = torch.is_grad_enabled()
    for t in tensors:
        if t.device.type != "cpu" or t.dtype != torch.float32 or (grad and t.requires_grad):
            return False
        if isinstance(t, torch._subclasses.FakeTensor):
            return False
    return available()  # last: CUDA-only or autograd-only work never builds the kernels


def _parallel(fn: Callable[[int, int, int], None], total: int, grain: int = _MIN_PARALLEL) -> None:
    """Run ``fn(q0, q1, threads)`` over ``[0, total)`` on ``torch.get_num_threads()`` threads.

    With OpenMP the kernel splits the range itself, on the runtime torch uses; otherwise the range is split
    over a small pool of Python threads (``ctypes`` releases the GIL).
    """
    global _pool
    k = min(torch.get_num_threads(), max(1, total // grain))
    if k <= 1 or _lib.openmp:
        fn(0, total, k)
        return
    with _lock:
        if _pool is None or _pool[0] != os.getpid() or _pool[1] < k - 1:  # a forked child has no threads: new pool
            if _pool is not None and _pool[0] == os.getpid():
                _pool[2].shutdown(wait=False)
            _pool = (os.getpid(), k - 1, ThreadPoolExecutor(k - 1, thread_name_prefix="torchenv"))
    cuts = [total * i // k for i in range(k + 1)]
    futures = [_pool[2].submit(fn, cuts[i], cuts[i + 1], 1) for i in range(1, k)]
    fn(cuts[0], cuts[1], 1)
    for f in futures:
        f.result()


def _batch_stride(t: Tensor, batch: int) -> int:
    return 0 if t.shape[0] == 1 and batch > 1 else t.stride(0)


def _rows_contiguous(t: Tensor) -> Tensor:
    """``t`` with every dimension but the batch contiguous (a broadcast batch stays a view)."""
    if t[:1].is_contiguous():
        return t
    return t.contiguous()


_MODES = {"nearest": 0, "bilinear": 1, "linear-mipmap-nearest": 2, "linear-mipmap-linear": 3}


def radial(tex: Tensor, table: Tensor, dirs: Tensor, mode: str, lod: Tensor | float, bias: float) -> Tensor:
    """Look up a padded equirect atlas along directions (the kernel behind :func:`torchenv.core.sampling._radial`).

    Args:
        tex: ``(B or 1, C, AH, AW)`` float32 atlas; ``table``: ``(L, 4)`` ``(x0, y0, w, h)`` of its levels.
        dirs: ``(B or 1, h, w, 3)`` float32 directions.
        mode: one of ``nearest``, ``bilinear``, ``linear-mipmap-nearest``, ``linear-mipmap-linear``.
        lod: a float or a ``(B or 1, h or 1, w or 1)`` float32 level, before ``bias`` and clamping.

    Returns:
        ``(B, C, h, w)`` float32.
    """
    lib = _load()
    b = max(tex.shape[0], dirs.shape[0])
    c, ah, aw = tex.shape[1:]
    h, w = dirs.shape[1:3]
    n = h * w
    tex, dirs = _rows_contiguous(tex), _rows_contiguous(dirs)
    out = tex.new_empty(b, c, h, w)
    tab = table.detach().to(torch.float32).contiguous()
    lod_t = None
    lbs = lps = 0
    if isinstance(lod, Tensor):
        lod_t = lod.detach().to(torch.float32)
        if lod_t.shape[-2:] == (1, 1):  # one level per map
            lod_t = lod_t.reshape(-1).contiguous()
            lbs = 0 if lod_t.shape[0] == 1 else 1
        else:
            lod_t = _rows_contiguous(lod_t)
            lbs, lps = _batch_stride(lod_t, b), 1
    tbs, dbs = _batch_stride(tex, b), _batch_stride(dirs, b)
    scalar = 0.0 if isinstance(lod, Tensor) else float(lod)

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_radial_f32(tex.data_ptr(), tbs, c, ah, aw, tab.data_ptr(), tab.shape[0], dirs.data_ptr(), dbs,
                          lod_t.data_ptr() if lod_t is not None else None, lbs, lps, scalar, float(bias),
                          _MODES[mode], out.data_ptr(), c * n, n, n, q0, q1, nt)

    _parallel(run, b * n)
    return out


def equirect(tex: Tensor, dirs: Tensor, nearest: bool, rot: Tensor | None = None, out: Tensor | None = None,
             alpha: float = 1.0, add: bool = False) -> Tensor:
    """Look up an (unpadded) equirect map ``(B or 1, C, H, W)`` along ``(B or 1, h, w, 3)`` directions.

    Level 0, nearest or bilinear: :func:`radial` without the padded copy (the kernel reads the wrapped columns
    and the rows across the poles where they are). ``rot``: optional ``(B or 1, 3, 3)`` applied to the
    directions first; ``out``: a contiguous ``(B, C, h, w)`` float32 tensor to write ``alpha *`` the lookup into
    (or, with ``add``, to accumulate it into).
    """
    lib = _load()
    b = max(tex.shape[0], dirs.shape[0], rot.shape[0] if rot is not None else 1)
    c, th, tw = tex.shape[1:]
    h, w = dirs.shape[1:3]
    n = h * w
    if tex.stride(-1) != 1 or tex.stride(-2) != tw:
        tex = tex.contiguous()
    dirs = _rows_contiguous(dirs)
    if out is None:
        out = tex.new_empty(b, c, h, w)
    if not out.is_contiguous() or out.shape != (b, c, h, w):
        raise ValueError(f"out must be a contiguous ({b}, {c}, {h}, {w}) tensor, got {tuple(out.shape)}")
    if rot is not None:
        rot = rot.detach().to(torch.float32).reshape(-1, 9).contiguous()
    tbs, cs, dbs = _batch_stride(tex, b), tex.stride(1), _batch_stride(dirs, b)

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_equirect_f32(tex.data_ptr(), tbs, cs, c, th, tw, dirs.data_ptr(), dbs,
                            rot.data_ptr() if rot is not None else None, 9 if rot is not None and rot.shape[0] > 1
                            else 0, int(nearest), out.data_ptr(), c * n, n, alpha, int(add), n, q0, q1, nt)

    _parallel(run, b * n)
    return out


def _source(tex: Tensor, out: Tensor) -> tuple[Tensor, int, int, int]:
    """A conversion's source ``(B, C, H, W)`` or ``(B, 6, C, S, S)`` with each map contiguous, and its number
    of maps (that of ``out``), of channels, and map stride (0 when one map serves the batch)."""
    tex = _rows_contiguous(tex)
    b = out.shape[0]
    return tex, b, tex.shape[1] if tex.dim() == 4 else tex.shape[2], _batch_stride(tex, b)


def taps(tex: Tensor, channel_stride: int, row: int, base: Tensor, fx: Tensor, fy: Tensor, pos: Tensor | None,
         pix: Tensor, off: Tensor, w: Tensor, out: Tensor, map_stride: int, out_channel_stride: int) -> None:
    """Bilinear mixes of precomputed taps into ``out`` (``te_taps_f32`` then ``te_gather_f32`` in ``native.c``).

    ``out[b, c, pos[p]]`` mixes the texels ``base[p] + {0, 1, row, row + 1}`` with weights ``fx, fy``; then the
    pixels ``pix`` whose taps are not neighbours get ``sum_k w[g, k] tex[b, c, off[g, k]]``. ``out`` is written
    through ``map_stride`` and ``out_channel_stride`` (elements) from its first element.
    """
    lib = _load()
    tex, b, c, tbs = _source(tex, out)
    n = base.shape[0]
    m, k = off.shape

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_taps_f32(tex.data_ptr(), tbs, c, channel_stride, row, base.data_ptr(), fx.data_ptr(),
                        fy.data_ptr(), pos.data_ptr() if pos is not None else None, out.data_ptr(), map_stride,
                        out_channel_stride, n, q0, q1, nt)

    def run_general(q0: int, q1: int, nt: int) -> None:
        lib.te_gather_f32(tex.data_ptr(), tbs, c, channel_stride, pix.data_ptr(), off.data_ptr(), w.data_ptr(), k,
                          out.data_ptr(), map_stride, out_channel_stride, m, q0, q1, nt)

    _parallel(run, b * n)
    if m:
        _parallel(run_general, b * m)


def csr(tex: Tensor, channel_stride: int, table: tuple[Tensor, Tensor, Tensor], pos: Tensor | None, out: Tensor,
        map_stride: int, out_channel_stride: int) -> None:
    """``out[b, c, pos[r]] = sum_k w[k] tex[b, c, col[k]]`` over the rows ``r`` of an int32 CSR matrix
    ``table = (rowptr, col, w)`` (``te_csr_f32`` in ``native.c``)."""
    lib = _load()
    rowptr, col, w = table
    tex, b, c, tbs = _source(tex, out)
    rows = rowptr.shape[0] - 1

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_csr_f32(tex.data_ptr(), tbs, c, channel_stride, rowptr.data_ptr(), col.data_ptr(), w.data_ptr(),
                       pos.data_ptr() if pos is not None else None, rows, out.data_ptr(), map_stride,
                       out_channel_stride, q0, q1, nt)

    # rows are ~50-100 taps: hand out rows, not pixels, in the usual chunks
    _parallel(run, b * rows, grain=_MIN_PARALLEL // 64)
