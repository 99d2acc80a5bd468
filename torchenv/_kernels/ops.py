"""The native kernels as torch operators: ``torchenv::equirect_sample``, ``atlas_sample``, ``equirect_rotate``,
``cube_to_equirect``, ``equirect_to_cube`` (bilinear conversions), ``convert_rows`` (area conversions) and
``sh_eval`` (SH expansions of order <= 2, the diffuse irradiance).

Each is a ``torch.library.custom_op`` with a fake implementation (the output's shape and dtype, with the
same argument checks), so ``torch.compile`` and ``torch.export`` trace a call as one node instead of stepping
into ``ctypes`` (a graph break), and the compiled model or exported program runs the kernel. The real
implementation checks its tensors, lays them out for the C code and calls it through
:mod:`~torchenv._kernels.bindings` (named, checked arguments), split over ``torch.get_num_threads()``
threads.

Gradients: none of these has an autograd formula. :mod:`~torchenv._kernels.dispatch` sends every lookup that
needs a gradient to the torch path, which is the definition and is differentiable, so the operators only see
tensors that need none (called directly on tensors that require grad, ``backward`` raises). ONNX export and
jit tracing never reach them either: they take the torch definition. ``native.disabled()`` and
``TORCHENV_NATIVE=0`` act through the dispatch too; an operator called directly runs its kernel (or, where the
library could not be built, raises).

May import: torch and the ``torchenv._kernels`` modules below it (``native``, ``bindings``, ``tables``).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from torchenv._kernels import native, tables
from torchenv._kernels.bindings import Library

__all__ = ["MODES", "equirect_sample", "atlas_sample", "equirect_rotate", "cube_to_equirect", "equirect_to_cube",
           "convert_rows", "sh_eval"]

MODES = {"nearest": 0, "bilinear": 1, "linear-mipmap-nearest": 2, "linear-mipmap-linear": 3}
"""The filter of each lookup mode, as ``te_radial_f32`` numbers it."""

_MIN_PARALLEL = 32768  # pixels below which one thread is faster than handing work out
_lock = threading.Lock()
_pool: tuple[int, int, ThreadPoolExecutor] | None = None  # (pid, workers, pool)


def _library() -> Library:
    lib = native.library()
    if lib is None:
        raise RuntimeError("torchenv: the native kernels are not available (no compiler, a failed build, or "
                           "TORCHENV_NATIVE=0); the torch paths answer instead")
    return lib


def _parallel(lib: Library, fn: Callable[[int, int, int], None], total: int, grain: int = _MIN_PARALLEL) -> None:
    """Run ``fn(q0, q1, threads)`` over ``[0, total)`` on ``torch.get_num_threads()`` threads.

    With OpenMP the kernel splits the range itself, on the runtime torch uses; otherwise the range is split
    over a small pool of Python threads (``ctypes`` releases the GIL).
    """
    global _pool
    k = min(torch.get_num_threads(), max(1, total // grain))
    if k <= 1 or lib.openmp:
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


_HUGE_OUTPUT = 1 << 20  # floats (4 MiB) from which an output asks for huge pages


def _output(like: Tensor, shape: tuple[int, ...]) -> Tensor:
    """A new output of ``shape`` for a kernel; a large one backed by transparent huge pages where the system
    offers them (``te_advise_huge``: its first writes then fault in 2 MiB pages, not 4 KiB ones). Outputs below
    glibc's largest mmap threshold (32 MiB) may lie in the heap, whose advised range then keeps the hint for
    later allocations there: at most a few MiB more resident, no other effect."""
    out = like.new_empty(shape)
    if out.numel() >= _HUGE_OUTPUT:
        _library().te_advise_huge(out=out, count=out.numel())
    return out


# --------------------------------------------------------------------------------------------- checks


def _require(ok: bool, op: str, what: str) -> None:
    if not ok:
        raise ValueError(f"torchenv::{op}: {what}")


def _float32(op: str, **tensors: Tensor | None) -> None:
    for name, t in tensors.items():
        if t is not None:
            _require(t.dtype == torch.float32, op, f"{name} must be float32, got {t.dtype}")


def _batch(op: str, *batches: int) -> int:
    """The broadcast batch of ``batches`` (each 1 or the largest)."""
    b = batches[0]
    for x in batches[1:]:
        b = torch.sym_max(b, x)
    _require(all(x == 1 or x == b for x in batches), op, f"batches {list(batches)} do not broadcast")
    return b


def _directions(op: str, dirs: Tensor) -> None:
    _require(dirs.dim() == 4 and dirs.shape[-1] == 3, op, f"dirs must be (B, h, w, 3), got {tuple(dirs.shape)}")


def _mode(op: str, mode: str, allowed: tuple[str, ...]) -> None:
    _require(mode in allowed, op, f"mode must be one of {allowed}, got {mode!r}")


def _maps_dense(t: Tensor) -> Tensor:
    """``t`` with every dimension but the batch contiguous (a broadcast batch stays a view)."""
    return t if t[:1].is_contiguous() else t.contiguous()


def _batch_stride(t: Tensor, batch: int) -> int:
    return 0 if t.shape[0] == 1 and batch > 1 else t.stride(0)


# --------------------------------------------------------------------------------------------- lookups


def _equirect_shape(tex: Tensor, dirs: Tensor, mode: str) -> tuple[int, ...]:
    op = "equirect_sample"
    _float32(op, tex=tex, dirs=dirs)
    _require(tex.dim() == 4, op, f"tex must be (B, C, H, W), got {tuple(tex.shape)}")
    _directions(op, dirs)
    _mode(op, mode, ("nearest", "bilinear"))
    return (_batch(op, tex.shape[0], dirs.shape[0]), tex.shape[1], dirs.shape[1], dirs.shape[2])


def _equirect(tex: Tensor, dirs: Tensor, nearest: bool, rot: Tensor | None, out: Tensor, alpha: float,
              add: bool) -> None:
    """``te_equirect_f32``: ``out (=, or += with add) alpha *`` the lookup of ``tex`` along ``rot @ dirs``."""
    lib = _library()
    b, c, h, w = out.shape
    n = h * w
    if tex.stride(-1) != 1 or tex.stride(-2) != tex.shape[-1]:
        tex = tex.contiguous()
    dirs = _maps_dense(dirs)
    if rot is not None:
        rot = rot.reshape(-1, 9).contiguous()

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_equirect_f32(tex=tex, tbs=_batch_stride(tex, b), cs=tex.stride(1), channels=c, h=tex.shape[-2],
                            w=tex.shape[-1], dirs=dirs, dbs=_batch_stride(dirs, b), rot=rot,
                            rbs=9 if rot is not None and rot.shape[0] > 1 else 0, nearest=int(nearest), out=out,
                            obs=c * n, ocs=n, alpha=float(alpha), add=int(add), n=n, q0=q0, q1=q1, nt=nt)

    _parallel(lib, run, b * n)


@torch.library.custom_op("torchenv::equirect_sample", mutates_args=(), device_types="cpu")
def equirect_sample(tex: Tensor, dirs: Tensor, mode: str) -> Tensor:
    """Level-0 lookup of an unpadded equirect map ``(B or 1, C, H, W)`` along ``(B or 1, h, w, 3)``
    directions, ``nearest`` or ``bilinear``: ``(B, C, h, w)`` (``te_equirect_f32``; it reads the wrapped
    columns and the rows across the poles where they are, with no padded copy)."""
    out = _output(tex, _equirect_shape(tex, dirs, mode))
    _equirect(tex, dirs, mode == "nearest", None, out, 1.0, False)
    return out


@equirect_sample.register_fake
def _(tex: Tensor, dirs: Tensor, mode: str) -> Tensor:
    return tex.new_empty(_equirect_shape(tex, dirs, mode))


def _rotate_shape(tex: Tensor, rot: Tensor, mode: str) -> tuple[int, ...]:
    op = "equirect_rotate"
    _float32(op, tex=tex, rot=rot)
    _require(tex.dim() == 4, op, f"tex must be (B, C, H, W), got {tuple(tex.shape)}")
    _require(rot.dim() == 3 and tuple(rot.shape[1:]) == (3, 3), op, f"rot must be (B, 3, 3), got {tuple(rot.shape)}")
    _mode(op, mode, ("nearest", "bilinear"))
    return (_batch(op, tex.shape[0], rot.shape[0]), *tex.shape[1:])


@torch.library.custom_op("torchenv::equirect_rotate", mutates_args=(), device_types="cpu")
def equirect_rotate(tex: Tensor, rot: Tensor, mode: str, strata: str, key: list[int]) -> Tensor:
    """Rotation of equirect maps ``tex (B, C, H, W)``: the mean over ``k`` of the lookups along ``rot @ d[k]``,
    ``rot (B or 1, 3, 3)``, where ``d = tables.get(strata, key)`` ``(K, H, W, 3)`` are directions in each
    output texel (its centre, or the strata of an area estimate): ``(B, C, H, W)`` (``te_equirect_f32``)."""
    op = "equirect_rotate"
    out = _output(tex, _rotate_shape(tex, rot, mode))
    dirs = tables.get(strata, key)
    _require(isinstance(dirs, Tensor) and dirs.dtype == torch.float32 and dirs.dim() == 4
             and tuple(dirs.shape[1:]) == (*tex.shape[-2:], 3), op,
             f"the strata {strata!r} {list(key)} must be float32 (K, {tex.shape[-2]}, {tex.shape[-1]}, 3)")
    k = dirs.shape[0]
    for s in range(k):
        _equirect(tex, dirs[s : s + 1], mode == "nearest", rot, out, 1.0 / k, s > 0)
    return out


@equirect_rotate.register_fake
def _(tex: Tensor, rot: Tensor, mode: str, strata: str, key: list[int]) -> Tensor:
    return tex.new_empty(_rotate_shape(tex, rot, mode))


def _atlas_shape(atlas: Tensor, table: Tensor, dirs: Tensor, mode: str, lod: Tensor | None) -> tuple[int, ...]:
    op = "atlas_sample"
    _float32(op, atlas=atlas, table=table, dirs=dirs, lod=lod)
    _require(atlas.dim() == 4, op, f"atlas must be (B, C, AH, AW), got {tuple(atlas.shape)}")
    _require(table.dim() == 2 and table.shape[1] == 4 and table.shape[0] >= 1, op,
             f"table must be (L, 4), got {tuple(table.shape)}")
    _directions(op, dirs)
    _mode(op, mode, tuple(MODES))
    b = _batch(op, atlas.shape[0], dirs.shape[0])
    if lod is not None:
        _require(lod.dim() == 3 and (tuple(lod.shape[1:]) in ((1, 1), tuple(dirs.shape[1:3]))), op,
                 f"lod must be (B, 1, 1) or (B, h, w), got {tuple(lod.shape)}")
        b = _batch(op, b, lod.shape[0])
    return (b, atlas.shape[1], dirs.shape[1], dirs.shape[2])


@torch.library.custom_op("torchenv::atlas_sample", mutates_args=(), device_types="cpu")
def atlas_sample(atlas: Tensor, table: Tensor, dirs: Tensor, mode: str, lod: Tensor | None, lod_value: float,
                 bias: float) -> Tensor:
    """Lookup of a padded equirect atlas ``(B or 1, C, AH, AW)`` whose levels are ``table (L, 4)`` ``(x0, y0, w,
    h)`` along ``(B or 1, h, w, 3)`` directions, in any of :data:`MODES`: ``(B, C, h, w)`` (``te_radial_f32``).

    The level is ``lod`` (``(B or 1, 1, 1)`` per map or ``(B or 1, h, w)`` per pixel) or, where it is ``None``,
    ``lod_value``; ``bias`` is added, NaN gives level 0, then the level is clamped to the pyramid.
    """
    lib = _library()
    out = _output(atlas, _atlas_shape(atlas, table, dirs, mode, lod))
    b, c, h, w = out.shape
    n = h * w
    atlas, dirs, table = _maps_dense(atlas), _maps_dense(dirs), table.contiguous()
    lbs = lps = 0
    if lod is not None:
        if tuple(lod.shape[1:]) == (1, 1):  # one level per map
            lod = lod.reshape(-1).contiguous()
            lbs = 0 if lod.shape[0] == 1 else 1
        else:
            lod = _maps_dense(lod)
            lbs, lps = _batch_stride(lod, b), 1

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_radial_f32(tex=atlas, tbs=_batch_stride(atlas, b), channels=c, ah=atlas.shape[-2], aw=atlas.shape[-1],
                          table=table, levels=table.shape[0], dirs=dirs, dbs=_batch_stride(dirs, b), lod=lod,
                          lbs=lbs, lps=lps, lod_scalar=float(lod_value), bias=float(bias), mode=MODES[mode], out=out,
                          obs=c * n, ocs=n, n=n, q0=q0, q1=q1, nt=nt)

    _parallel(lib, run, b * n)
    return out


@atlas_sample.register_fake
def _(atlas: Tensor, table: Tensor, dirs: Tensor, mode: str, lod: Tensor | None, lod_value: float,
      bias: float) -> Tensor:
    return atlas.new_empty(_atlas_shape(atlas, table, dirs, mode, lod))


# --------------------------------------------------------------------------------------------- conversions


def _fused_shape(op: str, src: Tensor, size: int, to_equirect: bool) -> tuple[int, ...]:
    _float32(op, src=src)
    _require(size >= 1, op, f"the output size must be >= 1, got {size}")
    if to_equirect:
        _require(src.dim() == 5 and src.shape[1] == 6 and src.shape[-1] == src.shape[-2] and src.shape[-1] >= 1,
                 op, f"cube must be (B, 6, C, S, S), got {tuple(src.shape)}")
        return (src.shape[0], src.shape[2], size, 2 * size)
    _require(src.dim() == 4 and src.shape[-1] == 2 * src.shape[-2] and src.shape[-2] >= 1, op,
             f"equi must be (B, C, H, 2H), got {tuple(src.shape)}")
    return (src.shape[0], 6, src.shape[1], size, size)


def _rows_dense(t: Tensor) -> Tensor:
    """``t`` with its last two dimensions row-major (any other strides kept: a broadcast batch, a face stride)."""
    return t if t.stride(-1) == 1 and t.stride(-2) == t.shape[-1] else t.contiguous()


@torch.library.custom_op("torchenv::cube_to_equirect", mutates_args=(), device_types="cpu")
def cube_to_equirect(cube: Tensor, height: int) -> Tensor:
    """Bilinear conversion of cube maps ``(B, 6, C, S, S)`` to equirect maps ``(B, C, height, 2 height)``, each
    texel's taps found on the fly (``te_c2e_f32``): nothing is built or allocated but the output."""
    op = "cube_to_equirect"
    lib = _library()
    out = _output(cube, _fused_shape(op, cube, height, True))
    cube = _rows_dense(cube)
    b, c = out.shape[:2]
    n = 2 * height * height

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_c2e_f32(cube=cube, tbs=_batch_stride(cube, b), fs=cube.stride(1), cs=cube.stride(2), channels=c,
                       size=cube.shape[-1], height=height, out=out, obs=c * n, ocs=n, q0=q0, q1=q1, nt=nt)

    _parallel(lib, run, b * n)
    return out


@cube_to_equirect.register_fake
def _(cube: Tensor, height: int) -> Tensor:
    return cube.new_empty(_fused_shape("cube_to_equirect", cube, height, True))


@torch.library.custom_op("torchenv::equirect_to_cube", mutates_args=(), device_types="cpu")
def equirect_to_cube(equi: Tensor, face_size: int) -> Tensor:
    """Bilinear conversion of equirect maps ``(B, C, H, 2H)`` to cube maps ``(B, 6, C, face_size, face_size)``,
    each texel's taps found on the fly (``te_e2c_f32``): nothing is built or allocated but the output."""
    op = "equirect_to_cube"
    lib = _library()
    out = _output(equi, _fused_shape(op, equi, face_size, False))
    equi = _rows_dense(equi)
    b, _, c, s, _ = out.shape

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_e2c_f32(equi=equi, tbs=_batch_stride(equi, b), cs=equi.stride(1), channels=c, height=equi.shape[-2],
                       width=equi.shape[-1], size=s, out=out, obs=6 * c * s * s, ofs=c * s * s, ocs=s * s, q0=q0,
                       q1=q1, nt=nt)

    _parallel(lib, run, b * 6 * s * s)
    return out


@equirect_to_cube.register_fake
def _(equi: Tensor, face_size: int) -> Tensor:
    return equi.new_empty(_fused_shape("equirect_to_cube", equi, face_size, False))


def _convert_shape(op: str, src: Tensor, shape: list[int]) -> tuple[int, ...]:
    _float32(op, src=src)
    _require(src.dim() in (4, 5), op, f"src must be (B, C, H, W) or (B, 6, C, S, S), got {tuple(src.shape)}")
    return (src.shape[0], *shape)


def _table(op: str, kind: type, src: Tensor, name: str, key: list[int], shape: list[int]):
    t = tables.get(name, key)
    _require(isinstance(t, kind), op, f"table {name!r} is a {type(t).__name__}, not a {kind.__name__}")
    _require(tuple(src.shape[1:]) == t.src_shape, op,
             f"src maps are {tuple(src.shape[1:])}, table {name!r} {list(key)} reads {t.src_shape}")
    _require(tuple(shape) == t.out_shape, op, f"shape {list(shape)} is not the table's output {t.out_shape}")
    return t


@torch.library.custom_op("torchenv::convert_rows", mutates_args=(), device_types="cpu")
def convert_rows(src: Tensor, table: str, key: list[int], shape: list[int]) -> Tensor:
    """Area conversion of ``src`` maps through the :class:`~torchenv._kernels.tables.RowTable` ``table`` of
    the sizes ``key``: ``(B, *shape)``, each output texel a weighted sum of source texels (``te_csr_f32``)."""
    op = "convert_rows"
    lib = _library()
    out = _output(src, _convert_shape(op, src, shape))
    t = _table(op, tables.RowTable, src, table, key, shape)
    src = _maps_dense(src)
    b, rows = out.shape[0], t.pos.shape[0]

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_csr_f32(tex=src, tbs=_batch_stride(src, b), channels=t.channels, cs=t.src_channel_stride,
                       rowptr=t.rowptr, col=t.col, w=t.w, pos=t.pos, rows=rows, out=out, obs=out[0].numel(),
                       ocs=t.out_channel_stride, q0=q0, q1=q1, nt=nt)

    # rows are ~50-100 taps: hand out rows, not pixels, in the usual chunks
    _parallel(lib, run, b * rows, grain=_MIN_PARALLEL // 64)
    return out


@convert_rows.register_fake
def _(src: Tensor, table: str, key: list[int], shape: list[int]) -> Tensor:
    return src.new_empty(_convert_shape("convert_rows", src, shape))


# --------------------------------------------------------------------------------------------- spherical harmonics

SH_MONOMIALS = (1, 4, 9)
"""Coefficient counts ``te_sh2_f32`` takes: orders 0, 1 and 2."""


def _sh_shape(coeffs: Tensor, dirs: Tensor) -> tuple[int, ...]:
    op = "sh_eval"
    _float32(op, coeffs=coeffs, dirs=dirs)
    _require(coeffs.dim() == 3 and coeffs.shape[-1] in SH_MONOMIALS, op,
             f"coeffs must be (B, C, K) with K in {SH_MONOMIALS}, got {tuple(coeffs.shape)}")
    _directions(op, dirs)
    return (_batch(op, coeffs.shape[0], dirs.shape[0]), coeffs.shape[1], dirs.shape[1], dirs.shape[2])


@torch.library.custom_op("torchenv::sh_eval", mutates_args=(), device_types="cpu")
def sh_eval(coeffs: Tensor, dirs: Tensor) -> Tensor:
    """``(B, C, h, w)``: ``sum_k coeffs[b, c, k] m_k(d / |d|)`` over the monomials ``m = (1, z, y, x, xz, yz, yy,
    xy, xx - zz)`` (the first ``K``: the SH basis of order <= 2 with its normalisation folded into the
    coefficients, :mod:`torchenv.light.sh`), at ``(B or 1, h, w, 3)`` directions of any length; zero and
    non-finite ones evaluate as +Y (``te_sh2_f32``)."""
    out = _output(coeffs, _sh_shape(coeffs, dirs))
    b, c, h, w = out.shape
    n = h * w
    if n == 0 or b == 0:
        return out
    lib = _library()
    coeffs = coeffs.contiguous()
    dirs = _maps_dense(dirs)

    def run(q0: int, q1: int, nt: int) -> None:
        lib.te_sh2_f32(coef=coeffs, cbs=_batch_stride(coeffs, b), channels=c, nk=coeffs.shape[-1], dirs=dirs,
                       dbs=_batch_stride(dirs, b), out=out, obs=c * n, ocs=n, n=n, q0=q0, q1=q1, nt=nt)

    _parallel(lib, run, b * n)
    return out


@sh_eval.register_fake
def _(coeffs: Tensor, dirs: Tensor) -> Tensor:
    return coeffs.new_empty(_sh_shape(coeffs, dirs))
