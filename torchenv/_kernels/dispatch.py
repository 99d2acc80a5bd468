"""The one decision "fused CPU kernel or torch path", and the kernel that serves each lookup.

:func:`use_kernel` owns every condition; the functions below it are the only callers of the kernel operators
(:mod:`~torchenv._kernels.ops`), one per kind of lookup, each answering ``None`` where the torch path must:

============================  ================================================  ==========================
lookup                        caller                                            operator
============================  ================================================  ==========================
equirect map, level 0         ``core.sampling`` (``radial_sample``)             ``torchenv::equirect_sample``
padded atlas / pyramid        ``core.sampling`` (mip modes, a held atlas)       ``torchenv::atlas_sample``
rotation of equirect maps     ``augment.rotation`` (``rotate_equirect``)        ``torchenv::equirect_rotate``
conversion, bilinear          ``core.conversion``                               ``torchenv::cube_to_equirect``,
                                                                                ``torchenv::equirect_to_cube``
conversion, area rows         ``core.conversion``                               ``torchenv::convert_rows``
conversion between formats    ``core.projection`` (``convert``, both modes)     ``torchenv::convert_rows``
============================  ================================================  ==========================

May import: torch and the ``torchenv._kernels`` modules below it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from torchenv._kernels import native, ops

__all__ = ["use_kernel", "TABLE_BUDGET", "sample_equirect", "rotate_equirect", "convert_bilinear", "convert"]

TABLE_BUDGET = 256 << 20
"""Bytes of precomputed tables a kernel may keep cached (the callers' default budget); beyond, torch answers.
The bilinear conversions keep none: their kernels compute every texel's taps on the fly."""
_INT32 = 2**31


def use_kernel(*tensors: Tensor | float | None, extent: int = 0, table_bytes: int = 0,
               budget: int = TABLE_BUDGET) -> bool:
    """Whether the fused CPU kernel takes this lookup rather than the torch path (the definition).

    All of these must hold:

    * the kernels are built and loaded, not turned off by ``TORCHENV_NATIVE=0`` nor :func:`native.disabled`
      in this thread;
    * no jit trace nor ONNX export is being made: those take the torch definition (``torch.compile`` and
      ``torch.export`` do take the kernels, as custom operators);
    * every tensor the lookup reads (``tensors``; numbers and ``None`` are skipped) is a float32 CPU tensor,
      and none needs a gradient: the kernels have no autograd formula;
    * ``extent``, the largest number of elements the kernel addresses with its int32 offsets (one channel
      plane of a map, or one whole map for the conversions), fits int32;
    * ``table_bytes``, the precomputed tables the kernel would keep cached, fit ``budget`` (the caller's cache
      budget: :data:`TABLE_BUDGET` unless it has its own).
    """
    if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
        return False
    if extent >= _INT32 or table_bytes > budget:
        return False
    read = [t for t in tensors if isinstance(t, Tensor)]
    if not read:
        return False
    grad = torch.is_grad_enabled()
    for t in read:
        if t.device.type != "cpu" or t.dtype != torch.float32 or (grad and t.requires_grad):
            return False
    return native.available()  # last: CUDA-only or autograd-only work never builds the kernels


def sample_equirect(levels: Sequence[Tensor], dirs: Tensor, mode: str, lod: Tensor | float, bias: float,
                    atlas: Callable[[], Any], atlas_ready: bool = False) -> Tensor | None:
    """The kernel's lookup of an equirect map or pyramid ``levels`` along ``dirs``, or ``None``.

    ``atlas()`` gives the padded atlas (``.tex``, ``.table``) of ``levels``. Level-0 modes read the unpadded
    map (no padded copy to make) unless the atlas is held already (``atlas_ready``: a little faster still);
    the mip modes read the atlas, made only once the other conditions hold.
    """
    tex0, lod_t = levels[0], lod if isinstance(lod, Tensor) else None
    if mode in ("nearest", "bilinear") and not atlas_ready:
        if not use_kernel(tex0, dirs, extent=tex0[0, 0].numel()):
            return None
        return ops.equirect_sample(tex0, dirs, mode)
    if not use_kernel(*levels, dirs, lod_t):
        return None
    a = atlas()
    if not use_kernel(a.tex, dirs, lod_t, extent=a.tex[0, 0].numel()):
        return None
    return ops.atlas_sample(a.tex, a.table, dirs, mode, lod_t, 0.0 if lod_t is not None else float(lod), bias)


def rotate_equirect(tex: Tensor, rot: Tensor, strata: str, key: Sequence[int], mode: str) -> Tensor | None:
    """The kernel's ``tex (B, C, H, W)`` looked up along ``rot^T d`` for ``rot (B or 1, 3, 3)``, averaged over
    the directions ``d`` ``(K, H, W, 3)`` in each output texel, the registered table ``strata`` of the sizes
    ``key`` (:mod:`~torchenv._kernels.tables`), or ``None``."""
    if not use_kernel(tex, rot, extent=tex[0, 0].numel()):
        return None
    return ops.equirect_rotate(tex, rot.transpose(1, 2), mode, strata, list(key))


def _numel(shape: Sequence[int]) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


def sh_eval(coeffs: Tensor, dirs: Tensor) -> Tensor | None:
    """The kernel's evaluation of order <= 2 SH expansions ``coeffs (B or 1, C, K)``, normalisation folded in
    (:func:`ops.sh_eval`), at ``dirs (B or 1, h, w, 3)``; or ``None``."""
    if coeffs.shape[-1] not in ops.SH_MONOMIALS or not use_kernel(coeffs, dirs):
        return None
    return ops.sh_eval(coeffs, dirs)


def convert_bilinear(src: Tensor, to: str, size: int) -> Tensor | None:
    """The kernel's bilinear conversion of the maps ``src`` to ``to``: ``"equirect"`` of height ``size`` from
    cube maps ``(B, 6, C, S, S)``, or ``"cube"`` of face size ``size`` from equirect maps ``(B, C, H, 2H)``; or
    ``None``. Each output texel's taps are computed where they are used: no table is built, nothing allocated
    but the output, so a one-shot conversion costs what a repeated one does, at any size."""
    c = src.shape[2] if to == "equirect" else src.shape[1]
    shape = (c, size, 2 * size) if to == "equirect" else (6, c, size, size)
    if not use_kernel(src, extent=max(src[0].numel(), _numel(shape))):
        return None
    return ops.cube_to_equirect(src, size) if to == "equirect" else ops.equirect_to_cube(src, size)


def convert(src: Tensor, table: str, key: Sequence[int], shape: Sequence[int], table_bytes: int = 0,
            budget: int = TABLE_BUDGET) -> Tensor | None:
    """The kernel's area conversion of the maps ``src`` through the registered sparse rows ``table`` of the sizes
    ``key`` (:mod:`~torchenv._kernels.tables`) into ``(B, *shape)``, or ``None``. ``table_bytes``, ``budget``:
    as in :func:`use_kernel`."""
    if not use_kernel(src, extent=max(src[0].numel(), _numel(shape)), table_bytes=table_bytes, budget=budget):
        return None
    return ops.convert_rows(src, table, list(key), list(shape))
