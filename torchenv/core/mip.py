r"""Mip pyramids of environment maps: pole-aware equirect pyramids and cube-map mip chains.

Level ``k`` of an equirect map ``(B, C, H, 2H)`` is ``(B, C, h_k, 2 h_k)``, ``h_k = ceil(H / 2^k)`` (``H / 2^k``
while ``H`` halves exactly). A 2x2 box chain is wrong for a radial map: a texel near a pole covers a thin sliver of
the sphere, so the box keeps far too much detail there (and the footprint is a wedge, not a disc).
:func:`pole_aware_pyramid` makes level ``k`` the map filtered by one isotropic kernel of constant angular size, a
spherical Gaussian (von Mises-Fisher)

.. math::

    K_k(c, d) = \exp\big(\kappa_k (c \cdot d - 1)\big) \approx \exp(-\gamma^2 / 2 \sigma_k^2), \qquad
    \sigma_k = s \, 2^k \, \pi / H, \quad \kappa_k \approx 1 / \sigma_k^2,

(``gamma`` the angle between ``c`` and ``d``, ``s = sigma`` in level-``k`` texels, 0.5 by default: about
``2^k`` level-0 texels wide at the equator, the same on the whole sphere), applied with solid-angle weights
``omega(d)`` and sampled at the level's texel centres ``c``:
``L_k(c) = sum_d K_k(c, d) omega(d) L_0(d) / sum_d K_k(c, d) omega(d)``.
:func:`torchenv.testing.reference.brute_force_level` evaluates exactly that, in float64, over every texel (the
reference of the tests and the benchmark).

How the fast path gets it in ``O(log W)`` per texel (row FFTs; no loop over the sphere):

* **The kernel factorises exactly in latitude-longitude.** With colatitudes ``t_c, t_d`` and
  ``dphi = phi_d - phi_c``, ``c . d - 1 = (cos(t_d - t_c) - 1) + sin t_c sin t_d (cos dphi - 1)``, so
  ``K = exp(kappa (cos(t_d - t_c) - 1)) * exp(kappa sin t_c sin t_d (cos dphi - 1))``: a weight per row pair
  times a von Mises kernel along the row whose width grows as ``1 / sin`` toward the poles and covers the whole
  row there. The row kernel is periodic, so near a pole it reaches the texels across the pole (longitude + 180
  degrees) with exactly their true weight; no mirrored rows are needed.
* **Rows are filtered in the Fourier domain** (``rfft`` of each row, a real per-row transfer function, the
  stride-2 decimation as a spectrum fold, ``irfft``): every width, up to the full row, costs the same.
  While a graph is captured (ONNX or ``torch.export``, ``torch.compile``, jit tracing) the same arithmetic
  runs in real matmuls, the DFTs of the half rows by cos / sin tables, since the ONNX exporter has no
  complex tensors; the tables are built in float64 numpy, so no cache ever holds the tracer's tensors.
* **Away from the poles the pair weight is separable** (``sin t_d ~ sin t_c``): a banded vertical pass (a
  block-banded ``matmul``; each source row weighted by the pair factor, its solid angle and the mass of its
  row kernel, so a map constant along rows comes out exact), then one row kernel of concentration
  ``kappa sin^2 t_c`` per output row. What is left is the spread of the row widths across the taps, relative
  size ~ ``sigma / colatitude``: the first 4 rows at each pole (and every row of levels of <= 16 rows) use
  the exact per-pair weights instead.
* **Levels are built recursively**, level ``k`` from level ``k-1`` with an increment ``kappa_inc`` chosen so
  that the composition matches ``K_k`` (exactly in the first spherical harmonic: ``A(kappa_inc) =
  A(kappa_k) / A(kappa_{k-1})`` with ``A(kappa) = coth kappa - 1 / kappa``, i.e. ``sigma_inc^2 ~ sigma_k^2 -
  sigma_{k-1}^2``). Level 1 is exact up to the separable bulk; coarser levels differ from the one-pass
  kernel by the resampling of the intermediate level, which ``sigma = 0.5`` keeps small (see the benchmark).
  Levels of <= 8 rows are one dense step from the last level of >= 64 rows (or from level 0).
* **Odd heights** have no stride 2: a level of ``h_{k-1}`` odd rows goes to ``ceil(h_{k-1} / 2)`` rows by the
  same kernel sampled at the new texel centres (:func:`_resample_step`): the rows' von Mises kernels as Fourier
  series, their spectra folded onto the output's columns, the same exact pole rows and separable bulk.

:func:`naive_pyramid` (2x2 average chain) and :func:`sin_weighted_pyramid` (rows weighted by ``sin`` of the
colatitude, no horizontal widening, as OpenImageIO's ``maketx --envlatl``) are the baselines.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_cube, check_equirect, compute_dtype
from torchenv.core.finite import check_finite

__all__ = [
    "pole_aware_pyramid",
    "PoleAwareMipPyramid",
    "level_heights",
    "naive_pyramid",
    "sin_weighted_pyramid",
    "cube_mip_chain",
    "CubeMipChain",
    "level_kappa",
]

_TAIL = 4.5  # vertical taps reach 4.5 sigma: the dropped tail weighs < 1e-5
_POLE_ROWS = 4  # rows per pole (at least) with exact per-pair weights: the bulk error ~ sigma / colatitude
_BLOCK = 16  # output rows per block of the banded vertical matmul
_DENSE = 8  # levels of at most this many rows: one dense step from the last level of >= _DENSE_SRC rows
_DENSE_SRC = 64
_SMALL = 16  # levels of at most this many rows are computed exactly, row pair by row pair

# --------------------------------------------------------------------------------------------- kernel sizes


def _one_minus_a(kappa: float) -> float:
    """``1 - A(kappa)`` with ``A = coth kappa - 1 / kappa`` (the vMF mean cosine), without cancellation."""
    if kappa > 20:
        return 1.0 / kappa - 2.0 * math.exp(-2.0 * kappa)
    if kappa < 1e-4:
        return 1.0 - kappa / 3.0
    return 1.0 - 1.0 / math.tanh(kappa) + 1.0 / kappa


def _kappa_from_one_minus_a(b: float) -> float:
    """Inverse of :func:`_one_minus_a` (bisection on ``log kappa``; ``b`` in ``(0, 1)``)."""
    lo, hi = math.log(1e-8), math.log(1e16)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _one_minus_a(math.exp(mid)) > b:  # decreasing in kappa
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def level_kappa(height: int, k: int, sigma: float = 0.5) -> float:
    """Concentration ``kappa_k = 1 / sigma_k^2`` (rad^-2) of level ``k`` of a map of ``height`` rows.

    ``sigma_k = sigma * 2^k * pi / height``: ``sigma`` level-``k`` texels. Level 0 is the map itself
    (``kappa = inf``).
    """
    if k == 0:
        return math.inf
    return 1.0 / (sigma * (2**k) * math.pi / height) ** 2


def _kappa_step(height: int, j: int, k: int, sigma: float) -> float:
    """``kappa_inc`` that takes level ``j`` to level ``k > j`` (first-harmonic match of the composition)."""
    b_k = _one_minus_a(level_kappa(height, k, sigma))
    if j == 0:
        return level_kappa(height, k, sigma)
    b_j = _one_minus_a(level_kappa(height, j, sigma))
    return _kappa_from_one_minus_a((b_k - b_j) / (1.0 - b_j))


# --------------------------------------------------------------------------------------------- constants


def _graph_mode() -> bool:
    """Whether a graph is being captured (``torch.export`` / ONNX export, ``torch.compile``, jit tracing).

    The one switch of this module: then the rows are filtered by real DFT matmuls (:func:`_step_graph`, no
    complex tensors, which the ONNX exporter cannot translate) instead of the FFTs, and the device caches
    (:func:`_device_cache`) store nothing (the tracer's tensors are fake or symbolic: a cache must never hold
    them).
    """
    return capturing_graph()


def _device_cache(maxsize: int) -> Callable:
    """The package's :func:`~torchenv._runtime.constant_cache` for the device tables made from the numpy ones,
    with this module's switch :func:`_graph_mode` as its "graph captured" predicate (looked up at each call).

    The numpy tables themselves (``*_cpu``) are plain ``constant_cache`` entries: they hold no tensors.
    """
    return constant_cache(maxsize, capturing=lambda: _graph_mode())


def _to_tensors(device: torch.device, dtype: torch.dtype) -> Callable[[np.ndarray | None], Tensor | None]:
    """Converter of float64 / complex128 numpy tables to tensors of the computation's ``dtype`` on ``device``.

    Cast in numpy first: an exported graph then stores each table once, in its final dtype.
    """
    wide = dtype == torch.float64

    def conv(a: np.ndarray | None) -> Tensor | None:
        if a is None:
            return None
        if np.iscomplexobj(a):
            target = np.complex128 if wide else np.complex64
        else:
            target = np.float64 if wide else np.float32
        return torch.as_tensor(np.ascontiguousarray(a, dtype=target), device=device)

    return conv


def _i0e(x: np.ndarray) -> np.ndarray:
    """``I_0(x) exp(-|x|)``, as ``torch.special.i0e`` (numpy has no scaled Bessel; ``np.i0`` overflows past ~700)."""
    x = np.abs(x)  # even; negative only on the padding rows of the last block
    small = np.minimum(x, 700.0)
    out = np.i0(small) * np.exp(-small)
    big = np.maximum(x, 700.0)
    # Asymptotic series: at x >= 700 its 6th term is below 1e-17, so 7 terms reach float64 precision.
    term, total = np.ones_like(big), np.ones_like(big)
    for k in range(1, 8):
        term = term * ((2 * k - 1) ** 2 / (8.0 * k * big))
        total = total + term
    return np.where(x > 700.0, total / np.sqrt(2.0 * math.pi * big), out)


def _solid_angle(height: int) -> np.ndarray:
    """Texel solid angle per row, as :func:`torchenv.core.geometry.equirect_texel_solid_angle` (float64 numpy)."""
    edges = np.cos(np.arange(height + 1, dtype=np.float64) * (math.pi / height))
    return (edges[:-1] - edges[1:]) * (2.0 * math.pi / (2 * height))


def _dirs(height: int) -> np.ndarray:
    """Texel-centre directions ``(height * 2 height, 3)``, as :func:`torchenv.core.geometry.equirect_dirs`."""
    lon = (np.arange(2 * height, dtype=np.float64) + 0.5) / (2 * height) * (2.0 * math.pi)
    colat = (np.arange(height, dtype=np.float64) + 0.5) / height * math.pi
    s, c = np.sin(colat)[:, None], np.cos(colat)[:, None]
    d = np.stack(np.broadcast_arrays(s * np.cos(lon), c, s * np.sin(lon)), -1)
    return d.reshape(-1, 3)


# --------------------------------------------------------------------------------------------- one level


@dataclass
class _Plan:
    """Tables that take a level of ``hp`` rows to the next one (see the module docstring).

    Float64 / complex128 numpy arrays in the host plan (:func:`_plan_cpu`), tensors in the device plan.
    """

    pole: int  # rows per pole with exact weights; == h_out when every row is exact
    exact_src: int  # source rows the exact north rows read (the south ones mirror them)
    w_exact: Any  # (pole, exact_src, nf) per-pair weights times transfer functions (normalised)
    block: int  # output rows per matmul block (0: no bulk rows)
    taps: int  # half the number of vertical taps
    a_main: Any  # (nb, block, 2 block) vertical weights within a block
    a_up: Any  # (nb, q, taps - 1): the first q rows of a block read the previous block's last rows
    a_dn: Any  # (nb, q, taps - 1): the last q rows of a block read the next block's first rows
    c1: Any  # (h_out, h_out + 1) complex fold coefficients (see _step)
    c2: Any  # (h_out, h_out + 1)
    a_full: Any = None  # host only: (nb, block, 2 block + 2 taps - 2), of which a_main, a_up and a_dn are parts


def _row_transfer(kappa_h: np.ndarray, w_in: int) -> tuple[np.ndarray, np.ndarray]:
    """Real transfer functions ``(..., W_in/2 + 1)`` of von Mises row kernels, and their unnormalised sums.

    The kernel of concentration ``kappa_h`` sampled at offsets ``(m - 1/2) 2pi / W_in`` (the output centre
    sits half a source texel off the source centres); its DFT is ``exp(-i pi n / W_in)`` times a real
    function of ``n``, which is returned (the common phase is applied once, after the fold).
    """
    m = np.arange(w_in, dtype=np.float64)
    half = np.sin((m - 0.5) * (math.pi / w_in))  # sin(dphi / 2); cos dphi - 1 = -2 sin^2(dphi / 2)
    q = np.exp(-2.0 * kappa_h[..., None] * half * half)
    spec = np.fft.rfft(q, axis=-1)
    n = np.arange(spec.shape[-1], dtype=np.float64)
    real = (spec * np.exp(1j * math.pi * n / w_in)).real
    return real, q.sum(-1)


@constant_cache(maxsize=64)
def _plan_cpu(hp: int, kappa: float) -> _Plan:
    """Float64 numpy tables for one step, cached per (rows, kappa); made tensors by :func:`_plan`.

    Numpy, not torch: no tracer sees them, so the cache holds real values however it was first filled.
    """
    h, w_in = hp // 2, 2 * hp
    src_theta = (np.arange(hp, dtype=np.float64) + 0.5) * (math.pi / hp)
    out_theta = (np.arange(h, dtype=np.float64) + 0.5) * (math.pi / h)
    omega = _solid_angle(hp)
    taps = max(1, math.ceil(_TAIL / math.sqrt(kappa) / (math.pi / hp) + 0.5))
    phase = 0.5 * np.exp(1j * math.pi * np.arange(h + 1, dtype=np.float64) / w_in)
    c1, c2 = np.tile(phase, (h, 1)), np.tile(-1j * phase, (h, 1))  # exact rows: R = 1

    def vertical(ti: np.ndarray, tr: np.ndarray) -> np.ndarray:
        s = np.sin(0.5 * (tr - ti))
        return np.exp(-2.0 * kappa * s * s)  # exp(kappa (cos(tr - ti) - 1))

    # Small levels: every row exact, reading every source row. Else a few rows per pole.
    pole = h if h <= _SMALL else max(_POLE_ROWS, math.ceil((taps - 1) / 2))
    if 2 * pole >= h:
        pole = h
    exact_src = hp if pole == h else min(hp, 2 * pole + taps)
    ti = out_theta[:pole, None]
    tr = src_theta[None, :exact_src]
    a = vertical(ti, tr) * omega[:exact_src]
    real, qsum = _row_transfer(kappa * np.sin(ti) * np.sin(tr), w_in)  # (pole, src, nf), (pole, src)
    w_exact = a[..., None] * real / (a * qsum).sum(-1)[:, None, None]
    if pole == h:
        return _Plan(pole, exact_src, w_exact, 0, taps, None, None, None, c1, c2)
    # Separable bulk: output row i = b block + l reads block-local source rows 2l - taps + 1 ... 2l + taps.
    block = min(_BLOCK, h)
    nb = -(-h // block)
    p = taps - 1
    l = np.arange(block, dtype=np.float64).reshape(1, -1, 1)
    s = np.arange(-p, 2 * block + p, dtype=np.float64).reshape(1, 1, -1)
    b0 = np.arange(nb, dtype=np.float64).reshape(-1, 1, 1)
    glob = 2 * block * b0 + s
    valid = (s >= 2 * l - p) & (s <= 2 * l + taps) & (glob >= 0) & (glob < hp)
    ti = (block * b0 + l + 0.5) * (math.pi / h)
    tr = (glob + 0.5) * (math.pi / hp)
    # Each pair also weighs the mass of its row kernel, ~ i0e(kappa sin t_c sin t_d) (the exact path's qsum): so
    # the bulk is exact for maps that are constant along rows, and only the row widths are approximated.
    mass = _i0e(kappa * np.sin(ti) * np.maximum(np.sin(tr), 0.0))
    a = np.where(valid, vertical(ti, tr) * mass * omega[np.clip(glob, 0, hp - 1).astype(np.int64)], 0.0)
    a = a / np.maximum(a.sum(-1, keepdims=True), 1e-300)
    q = math.ceil(p / 2)  # rows of a block that reach into a neighbouring block
    real, qsum = _row_transfer(kappa * np.sin(out_theta[pole : h - pole]) ** 2, w_in)
    r = real / qsum[:, None]  # (bulk rows, W_out + 1), r[:, 0] = 1
    c1[pole : h - pole] = phase * r[:, : h + 1]
    c2[pole : h - pole] = -1j * phase * r[:, h:][:, ::-1]
    return _Plan(pole, exact_src, w_exact, block, taps, a[..., p : p + 2 * block], a[:, :q, :p],
                 a[:, block - q :, p + 2 * block :], c1, c2, a)


@_device_cache(maxsize=64)
def _plan(hp: int, kappa: float, device: torch.device, dtype: torch.dtype) -> _Plan:
    p = _plan_cpu(hp, kappa)
    mv = _to_tensors(device, dtype)
    return _Plan(p.pole, p.exact_src, mv(p.w_exact), p.block, p.taps, mv(p.a_main), mv(p.a_up), mv(p.a_dn),
                 mv(p.c1), mv(p.c2))


def _vertical_bulk(x: Tensor, plan: _Plan, h: int) -> Tensor:
    """Banded, solid-angle-weighted vertical pass ``(N, hp, W) -> (N, h, W)`` as block matmuls."""
    nbc, hp, w = x.shape
    block = plan.block
    nb = -(-h // block)
    if nb * 2 * block != hp:  # rows not a multiple of the block (odd-sized maps only): pad
        x = F.pad(x, (0, 0, 0, nb * 2 * block - hp))
    xv = x.view(nbc, nb, 2 * block, w)
    out = torch.matmul(plan.a_main, xv)  # (N, nb, block, W)
    p = plan.taps - 1
    if nb > 1 and p > 0:
        # Taps that cross into the neighbouring blocks (the first and last q rows of each block); in place is
        # fine for autograd: matmul's backward does not need its output.
        q = plan.a_up.shape[1]
        out[:, 1:, :q] += torch.matmul(plan.a_up[1:], xv[:, :-1, 2 * block - p :])
        out[:, :-1, block - q :] += torch.matmul(plan.a_dn[:-1], xv[:, 1:, :p])
    return out.view(nbc, nb * block, w)[:, :h]


def _exact_rows(x: Tensor, w: Tensor) -> Tensor:
    """Spectra ``(N, rows, nf)`` of exact rows: ``sum_r w[i, r, n] rfft(x[:, r])[n]``."""
    spec = torch.view_as_real(torch.fft.rfft(x, dim=-1))  # (N, src, nf, 2)
    return torch.view_as_complex((spec.unsqueeze(1) * w.unsqueeze(0).unsqueeze(-1)).sum(2).contiguous())


def _step(x: Tensor, kappa: float) -> Tensor:
    """One level: ``(N, hp, 2 hp) -> (N, hp / 2, hp)`` filtered by the vMF of concentration ``kappa``."""
    if _graph_mode():
        return _step_graph(x, kappa)
    hp = int(x.shape[1])  # the cache keys must be ints (not the size tensors of a jit trace)
    h = hp // 2
    plan = _plan(hp, kappa, x.device, x.dtype)
    if plan.pole == h:
        spec = _exact_rows(x, plan.w_exact)
    else:
        spec = torch.fft.rfft(_vertical_bulk(x, plan, h), dim=-1)  # (N, h, nf); rows by the pole: replaced
        s, pole = plan.exact_src, plan.pole
        spec[:, :pole] = _exact_rows(x[:, :s], plan.w_exact)
        spec[:, h - pole :] = _exact_rows(x[:, hp - s :].flip(1), plan.w_exact).flip(1)
    # Stride-2 decimation as a spectrum fold, output centres half a source texel to the right, with the bulk's
    # real transfer functions R (1 for the exact rows) folded in: G[n] = c1[n] S[n] + c2[n] conj(S[W_out - n]).
    return torch.fft.irfft(spec[..., : h + 1] * plan.c1 + spec[..., h:].flip(-1).conj() * plan.c2, n=hp, dim=-1)


# --------------------------------------------------------------------------------------------- one level, real


@dataclass
class _GraphPlan:
    """Real tables of :func:`_step_graph` (numpy in the host plan, tensors in the device plan).

    A row's spectra ``X`` are ``(..., c, n, e)``: ``c`` real / imaginary part, ``n = 0 ... h`` the frequency,
    ``e`` the even / odd samples; the weights below give ``G``'s real and imaginary parts (axis ``o``).
    """

    pole: int
    exact_src: int
    dft: Any  # (2 (h + 1), hp): rows [cos; -sin] of the length-hp DFT at frequencies 0 ... h
    idft: Any  # (2 (h + 1), hp): the inverse real DFT of length hp from those frequencies
    k_north: Any  # (pole, o, exact_src, c, n, e): the exact north rows from source rows 0 ... exact_src - 1
    k_south: Any  # the same for the south rows, from source rows hp - exact_src ... hp - 1 in order
    vertical: Any  # (h - 2 pole, hp) or None: the bulk's vertical pass
    k_bulk: Any  # (h - 2 pole, o, c, n, e) or None


def _real_coefficients(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``G = p E + q O`` (complex, ``(..., n)``) as real weights ``(..., o, c, n, e)`` of the spectra ``X``."""
    # X[c, e] = Re E, Im E, Re O, Im O for (c, e) = (0, 0), (1, 0), (0, 1), (1, 1).
    re = np.stack([np.stack([p.real, q.real], -1), np.stack([-p.imag, -q.imag], -1)], -3)
    im = np.stack([np.stack([p.imag, q.imag], -1), np.stack([p.real, q.real], -1)], -3)
    return np.stack([re, im], -4)


@constant_cache(maxsize=16)
def _graph_plan_cpu(hp: int, kappa: float) -> _GraphPlan:
    """Float64 numpy tables of :func:`_step_graph` for one step (see its docstring for the algebra)."""
    plan = _plan_cpu(hp, kappa)
    h, pole = hp // 2, plan.pole
    n = np.arange(h + 1)
    # Angles from exact integer products mod hp: the tables are as accurate for W = 1024 as for W = 8.
    ang = (np.outer(n, np.arange(hp)) % hp) * (2.0 * math.pi / hp)  # (n, m)
    dft = np.concatenate([np.cos(ang), -np.sin(ang)], 0)
    alpha = np.where((n == 0) | (n == h), 1.0, 2.0)[:, None] / hp
    sin = np.sin(ang)
    sin[[0, h]] = 0.0  # irfft ignores the imaginary parts at DC and Nyquist
    idft = np.concatenate([alpha * np.cos(ang), -alpha * sin], 0)
    wn = np.exp(-1j * math.pi * n / hp)  # the odd samples sit one source texel (of 2 hp) after the even ones
    c1, c2 = plan.c1[:pole, None], plan.c2[:pole, None]  # (pole, 1, h + 1)
    w = plan.w_exact[..., : h + 1]
    wf = plan.w_exact[..., h:][..., ::-1]  # w[..., hp - n]
    k_north = np.moveaxis(_real_coefficients(c1 * w + c2 * wf, (c1 * w - c2 * wf) * wn), 1, 2)
    k_south = k_north[::-1, :, ::-1]  # output row h - 1 - i reads source row hp - 1 - r with (i, r)'s weights
    vertical = k_bulk = None
    if pole < h:
        b1, b2 = plan.c1[pole : h - pole], plan.c2[pole : h - pole]
        k_bulk = _real_coefficients(b1 + b2, (b1 - b2) * wn)
        # The bulk's block weights as one (bulk rows, hp) matrix: a single matmul, instead of the block
        # products and their in-place border updates (a dozen ONNX nodes per level).
        a, block, p = plan.a_full, plan.block, plan.taps - 1
        nb, _, span = a.shape
        out_row = np.broadcast_to(block * np.arange(nb)[:, None, None] + np.arange(block)[None, :, None], a.shape)
        src_row = np.broadcast_to(2 * block * np.arange(nb)[:, None, None] + np.arange(span) - p, a.shape)
        keep = (out_row >= pole) & (out_row < h - pole) & (src_row >= 0) & (src_row < hp)
        vertical = np.zeros((h - 2 * pole, hp))
        np.add.at(vertical, (out_row[keep] - pole, src_row[keep]), a[keep])
    return _GraphPlan(pole, plan.exact_src, dft, idft, k_north, k_south, vertical, k_bulk)


@_device_cache(maxsize=16)
def _graph_plan(hp: int, kappa: float, device: torch.device, dtype: torch.dtype) -> _GraphPlan:
    g = _graph_plan_cpu(hp, kappa)
    mv = _to_tensors(device, dtype)
    return _GraphPlan(g.pole, g.exact_src, mv(g.dft), mv(g.idft), mv(g.k_north), mv(g.k_south), mv(g.vertical),
                      mv(g.k_bulk))


def _step_graph(x: Tensor, kappa: float) -> Tensor:
    """:func:`_step` in real arithmetic, for captured graphs: DFTs as matmuls with cos / sin tables.

    With ``E``, ``O`` the length-``hp`` DFTs of a row's even and odd samples, the row's DFT (length ``2 hp``)
    is ``S[n] = E[n] + w^n O[n]`` and ``conj(S[hp - n]) = E[n] - w^n O[n]`` (``w = exp(-i pi / hp)``), so
    the fold ``G = c1 S + c2 conj(S[hp - n])`` becomes ``G = (c1 + c2) E + (c1 - c2) w^n O`` for ``n <= h``,
    and the exact rows' sums over source rows go into the same per-row weights: half the work of a full
    length-``2 hp`` DFT, no flips, and a few ONNX nodes per level. The tables are ``O(hp^2)`` and so is the
    work per row (``hp = 512``: 1 MB per table).
    """
    nbc, hp = x.shape[0], int(x.shape[1])
    h = hp // 2
    g = _graph_plan(hp, kappa, x.device, x.dtype)

    def spectra(rows: Tensor) -> Tensor:  # (N, r, 2 hp) -> (N, r, c, n, e)
        r = rows.shape[1]
        return torch.matmul(g.dft, rows.reshape(nbc, r, hp, 2)).view(nbc, r, 2, h + 1, 2)

    def exact(rows: Tensor, k: Tensor) -> Tensor:  # -> (N, pole, o, n)
        return (spectra(rows)[:, None, None] * k).sum((3, 4, 6))

    if g.pole == h:
        spec = exact(x, g.k_north)
    else:
        s = g.exact_src
        bulk = (spectra(torch.matmul(g.vertical, x))[:, :, None] * g.k_bulk).sum((3, 5))
        spec = torch.cat([exact(x[:, :s], g.k_north), bulk, exact(x[:, hp - s :], g.k_south)], 1)
    return torch.matmul(spec.reshape(nbc, h, 2 * (h + 1)), g.idft)


# --------------------------------------------------------------------------------------------- any output size


@dataclass
class _ResamplePlan:
    """Tables of :func:`_resample_step`, a level of ``hp`` rows to one of any ``h`` rows (``ceil(hp / 2)`` for
    odd ``hp``): float64 numpy in the host plan, tensors in the device plan.

    The fold takes frequency ``n = rho + t W_out`` (``|n| <= N``) of a row to output frequency ``rho = 0 ... h``:
    ``idx`` / ``sign`` read it from the row's ``rfft`` (``sign = -1``: the conjugate of bin ``W_in - n``).
    """

    pole: int  # rows per pole with exact per-pair weights; == h when every row is exact
    exact_src: int  # source rows the exact north rows read (the south ones mirror them)
    idx: Any  # (h + 1, T) int64: rfft bin of each folded frequency (0 where padding)
    sign: Any  # (h + 1, T): +1, or -1 for a conjugated bin
    ex_re: Any  # (h + 1, exact_src 2 T, pole): exact rows' pair weights times kernel spectra times fold phases,
    ex_im: Any  # as the matrices of G_re and G_im (see _resample_step)
    v_idx: Any  # (h - 2 pole, V) int64 or None: source rows of the bulk's vertical pass
    v_w: Any  # (h - 2 pole, V): their weights (0 where padding)
    b_re: Any  # (h - 2 pole, h + 1, T): the bulk rows' kernel spectra times fold phases
    b_im: Any
    norm: Any  # (h, 2 h): each output texel's kernel mass, sum_d K omega (a constant map stays constant)


def _vm_spectrum(kappa_h: np.ndarray, n_max: int) -> np.ndarray:
    """Fourier coefficients ``Q_n``, ``n = 0 ... n_max``, of ``q(phi) = exp(kappa_h (cos phi - 1))`` (``(..., n_max
    + 1)``; ``e^-k I_n(k)``), by the DFT of ``q`` at ``M >= 2 n_max + 2`` points: the aliased terms
    ``Q_{M - n}`` are below ``Q_{n_max}``, which :func:`_resample_plan_cpu` takes negligible."""
    m = 1 << max(3, math.ceil(math.log2(2 * n_max + 2)))
    half = np.sin(np.arange(m, dtype=np.float64) * (math.pi / m))  # sin(phi / 2)
    q = np.exp(-2.0 * kappa_h[..., None] * half * half)
    return np.fft.rfft(q, axis=-1).real[..., : n_max + 1] / m


@constant_cache(maxsize=16)
def _resample_plan_cpu(hp: int, h: int, kappa: float) -> _ResamplePlan:
    """Float64 numpy tables of one step from ``hp`` to ``h`` rows (see :func:`_resample_step`)."""
    w_in, w_out = 2 * hp, 2 * h
    src_theta = (np.arange(hp, dtype=np.float64) + 0.5) * (math.pi / hp)
    out_theta = (np.arange(h, dtype=np.float64) + 0.5) * (math.pi / h)
    omega = _solid_angle(hp)
    reach = _TAIL / math.sqrt(kappa)  # vertical reach, radians
    # Q_n ~ exp(-n^2 / 2 kappa'): below 1e-17 of Q_0 past sqrt(80 kappa') (kappa' <= kappa).
    n_max = math.ceil(math.sqrt(80.0 * kappa)) + 2
    t_lo, t_hi = -((n_max + h) // w_out) - 1, n_max // w_out + 1
    rho = np.arange(h + 1)[:, None]
    n = rho + np.arange(t_lo, t_hi + 1)[None, :] * w_out  # (h + 1, T)
    keep = np.abs(n) <= n_max
    cols = keep.any(0)
    n, keep = n[:, cols], keep[:, cols]
    m = np.mod(n, w_in)
    conj = m > hp
    idx = np.where(keep, np.where(conj, w_in - m, m), 0)
    sign = np.where(conj, -1.0, 1.0)
    # Source centres sit half a source texel right of the DFT's sample points, output centres half an output texel.
    phase = np.exp(1j * math.pi * n * (1.0 / w_out - 1.0 / w_in)) * keep
    absn = np.where(keep, np.abs(n), 0)

    def vertical(ti: np.ndarray, tr: np.ndarray) -> np.ndarray:
        s = np.sin(0.5 * (tr - ti))
        return np.exp(-2.0 * kappa * s * s)  # exp(kappa (cos(tr - ti) - 1))

    def ones_spectrum(spec: np.ndarray) -> np.ndarray:
        """Folded spectra ``(..., h + 1)`` of a constant row of ones: only bins ``n = 0 mod W_in`` are non-zero."""
        at_zero = keep & (m == 0)
        return w_in * (spec[..., absn] * phase * at_zero).sum(-1)

    taps = math.ceil(reach / (math.pi / hp)) + 1
    pole = h if h <= _SMALL else max(_POLE_ROWS, math.ceil(taps / 2))
    if 2 * pole >= h:
        pole = h
    exact_src = hp if pole == h else min(hp, math.ceil((out_theta[pole - 1] + reach) / (math.pi / hp)) + 1)
    ti, tr = out_theta[:pole, None], src_theta[None, :exact_src]
    a = vertical(ti, tr) * omega[:exact_src]  # (pole, src)
    spec = _vm_spectrum(kappa * np.sin(ti) * np.sin(tr), n_max)  # (pole, src, n_max + 1)
    w = a[..., None, None] * spec[..., absn] * phase  # (pole, src, h + 1, T)
    norm = np.zeros((h, w_out))
    norm_spec = ones_spectrum(a[..., None] * spec).sum(1)  # (pole, h + 1)
    norm[:pole] = np.fft.irfft(norm_spec, n=w_out, axis=-1) * w_out
    norm[h - pole :] = norm[:pole][::-1]
    # Real matrices of the complex products: G = sum (X_re + i X_im) (w_re + i w_im) over source rows and folds,
    # as [X_re | X_im] @ [w_re; -w_im] and [X_re | X_im] @ [w_im; w_re], one matmul per frequency.
    def layout(arr: np.ndarray) -> np.ndarray:  # (pole, src, h + 1, 2 T) -> (h + 1, src 2 T, pole)
        return np.ascontiguousarray(arr.transpose(2, 1, 3, 0).reshape(h + 1, -1, pole))

    ex_re = layout(np.concatenate([w.real, -w.imag], -1))
    ex_im = layout(np.concatenate([w.imag, w.real], -1))
    if pole == h:
        return _ResamplePlan(pole, exact_src, idx, sign, ex_re, ex_im, None, None, None, None, norm)
    # Separable bulk (as in _plan_cpu): a vertical pass weighted by the pairs' row-kernel masses, then one row
    # kernel of concentration kappa sin^2 t_c per output row.
    ti = out_theta[pole : h - pole, None]
    first = np.clip(np.floor((ti[:, 0] - reach) / (math.pi / hp) - 0.5).astype(np.int64), 0, hp - 1)
    v_idx = first[:, None] + np.arange(2 * taps + 2)[None, :]
    valid = (v_idx < hp) & (np.abs(src_theta[np.minimum(v_idx, hp - 1)] - ti) <= reach)
    v_idx = np.minimum(v_idx, hp - 1)
    tr = src_theta[v_idx]
    b = np.where(valid, vertical(ti, tr) * omega[v_idx] * _i0e(kappa * np.sin(ti) * np.sin(tr)), 0.0)
    b = b / b.sum(-1, keepdims=True)
    spec = _vm_spectrum(kappa * np.sin(ti[:, 0]) ** 2, n_max)  # (bulk, n_max + 1)
    c = spec[:, absn] * phase  # (bulk, h + 1, T)
    norm[pole : h - pole] = np.fft.irfft(ones_spectrum(spec), n=w_out, axis=-1) * w_out
    return _ResamplePlan(pole, exact_src, idx, sign, ex_re, ex_im, v_idx, b, c.real, c.imag, norm)


@_device_cache(maxsize=16)
def _resample_plan(hp: int, h: int, kappa: float, device: torch.device, dtype: torch.dtype) -> _ResamplePlan:
    p = _resample_plan_cpu(hp, h, kappa)
    mv = _to_tensors(device, dtype)

    def ints(a: np.ndarray | None) -> Tensor | None:
        return None if a is None else torch.as_tensor(np.ascontiguousarray(a, dtype=np.int64), device=device)

    return _ResamplePlan(p.pole, p.exact_src, ints(p.idx), mv(p.sign), mv(p.ex_re), mv(p.ex_im), ints(p.v_idx),
                         mv(p.v_w), mv(p.b_re), mv(p.b_im), mv(p.norm))


@constant_cache(maxsize=16)
def _real_dft_cpu(hp: int, h: int) -> tuple[np.ndarray, ...]:
    """Real DFT tables for captured graphs (no complex tensors in ONNX): ``rfft`` of rows of ``2 hp`` as
    ``x @ cos, x @ sin`` ``(2 hp, hp + 1)``, and ``W_out irfft`` to ``2 h`` columns as ``F_re @ a + F_im @ b``
    ``(h + 1, 2 h)``."""
    w_in, w_out = 2 * hp, 2 * h
    ang = (np.outer(np.arange(w_in), np.arange(hp + 1)) % w_in) * (2.0 * math.pi / w_in)
    ang2 = (np.outer(np.arange(h + 1), np.arange(w_out)) % w_out) * (2.0 * math.pi / w_out)
    alpha = np.where((np.arange(h + 1) == 0) | (np.arange(h + 1) == h), 1.0, 2.0)[:, None]
    b = -alpha * np.sin(ang2)
    b[[0, h]] = 0.0  # irfft ignores the imaginary parts at DC and Nyquist
    return np.cos(ang), -np.sin(ang), alpha * np.cos(ang2), b


@_device_cache(maxsize=16)
def _real_dft(hp: int, h: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, ...]:
    mv = _to_tensors(device, dtype)
    return tuple(mv(a) for a in _real_dft_cpu(hp, h))


def _resample_step(x: Tensor, h: int, kappa: float) -> Tensor:
    r"""One level ``(N, hp, 2 hp) -> (N, h, 2 h)`` for any ``h``: the vMF of concentration ``kappa`` sampled at
    the texel centres of an ``h``-row map (levels of odd maps, ``h = ceil(hp / 2)``, where no stride 2 exists).

    Each row pair ``(i, r)`` (output row, source row) convolves source row ``r`` with the von Mises row kernel
    ``q(phi) = exp(kappa sin t_i sin t_r (cos phi - 1))`` and evaluates it at the output longitudes: with ``Q_n``
    its Fourier coefficients and ``X`` the row's DFT, ``S(phi_j) = sum_n Q_n X_n e^{i n phi_j}`` (``X`` periodic
    in ``n``, the half-texel centre offsets as phases), sampled at ``2 h`` points by folding ``n`` modulo ``2 h``
    (``|n| <= N``, where ``Q_n`` is below ``1e-17 Q_0``). The pole rows take exact per-pair weights and the rest
    the separable bulk of :func:`_step` (one vertical pass, one row kernel per row). Each texel is divided by
    its own kernel mass (the same sum of a map of ones, in float64): a constant map stays constant.
    """
    nbc, hp = x.shape[0], int(x.shape[1])
    graph = _graph_mode()
    p = _resample_plan(hp, h, kappa, x.device, x.dtype)
    taps = p.idx.shape[1]
    if graph:
        fc, fs, ic, is_ = _real_dft(hp, h, x.device, x.dtype)

    def spectra(rows: Tensor) -> tuple[Tensor, Tensor]:  # (N, r, 2 hp) -> rfft real, imaginary (N, r, hp + 1)
        if graph:
            return rows @ fc, rows @ fs
        s = torch.fft.rfft(rows, dim=-1)
        return s.real, s.imag

    def folded(re: Tensor, im: Tensor, k: int) -> tuple[Tensor, Tensor]:  # fold column k: (N, r, h + 1)
        i = p.idx[:, k]
        return re[..., i], im[..., i] * p.sign[:, k]

    def exact(rows: Tensor) -> tuple[Tensor, Tensor]:  # (N, exact_src, 2 hp) -> (N, pole, h + 1) twice
        re, im = spectra(rows)
        # Every folded bin of every source row, [re | im] (N, src, h + 1, 2 T), as (h + 1, N, src 2 T).
        x_all = torch.cat([re[..., p.idx], im[..., p.idx] * p.sign], -1).permute(2, 0, 1, 3).reshape(
            h + 1, nbc, -1)
        return (torch.bmm(x_all, p.ex_re).permute(1, 2, 0), torch.bmm(x_all, p.ex_im).permute(1, 2, 0))

    if p.pole == h:
        f_re, f_im = exact(x)
    else:
        s = p.exact_src
        n_re, n_im = exact(x[:, :s])
        s_re, s_im = exact(x[:, hp - s :].flip(1))
        y = None
        for v in range(p.v_idx.shape[1]):  # the banded vertical pass, one tap at a time
            t = x[:, p.v_idx[:, v]] * p.v_w[:, v, None]
            y = t if y is None else y + t
        re, im = spectra(y)
        b_re = b_im = None
        for k in range(taps):
            gr, gi = folded(re, im, k)
            cr, ci = p.b_re[..., k], p.b_im[..., k]  # (bulk, h + 1)
            a, b = gr * cr - gi * ci, gi * cr + gr * ci
            b_re, b_im = (a, b) if b_re is None else (b_re + a, b_im + b)
        f_re = torch.cat([n_re, b_re, s_re.flip(1)], 1)
        f_im = torch.cat([n_im, b_im, s_im.flip(1)], 1)
    if graph:
        out = f_re @ ic + f_im @ is_
    else:
        out = torch.fft.irfft(torch.complex(f_re, f_im), n=2 * h, dim=-1) * (2 * h)
    return out / p.norm


# --------------------------------------------------------------------------------------------- small levels


@constant_cache(maxsize=32)
def _dense_cpu(h_src: int, h_out: int, kappa: float) -> np.ndarray:
    """``(N_src, N_out)`` float64 numpy matrix of the discrete vMF from every source texel to every output centre."""
    src = _dirs(h_src)
    omega = np.repeat(_solid_angle(h_src), 2 * h_src)
    dst = _dirs(h_out)
    w = np.exp(kappa * (dst @ src.T - 1.0)) * omega
    return np.ascontiguousarray((w / w.sum(-1, keepdims=True)).T)


@_device_cache(maxsize=32)
def _dense(h_src: int, h_out: int, kappa: float, device: torch.device, dtype: torch.dtype) -> Tensor:
    return _to_tensors(device, dtype)(_dense_cpu(h_src, h_out, kappa))


# --------------------------------------------------------------------------------------------- pyramids


def level_heights(height: int) -> list[int]:
    """Rows of the levels of :func:`pole_aware_pyramid`: ``ceil(H / 2^k)`` down to 1.

    Example:
        >>> level_heights(256)[:3], level_heights(97)
        ([256, 128, 64], [97, 49, 25, 13, 7, 4, 2, 1])
    """
    out = [height]
    while out[-1] > 1:
        out.append((out[-1] + 1) // 2)
    return out


def _level_count(height: int, levels: int | None, exact_halving: bool = True) -> int:
    """Levels while the height halves exactly (down to 1 x 2 for a power of two), or with ``exact_halving=False``
    all :func:`level_heights`."""
    if exact_halving:
        n, h = 1, height
        while h % 2 == 0:
            h //= 2
            n += 1
    else:
        n = len(level_heights(height))
    if levels is None:
        return n
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ValueError(f"levels must be None or an int >= 1, got {levels!r}")
    if levels > n:
        how = "heights halving exactly" if exact_halving else "heights ceil(H / 2^k) down to 1"
        raise ValueError(f"a map of height {height} has at most {n} levels ({how}), got levels={levels}")
    return levels


def _filtered_levels(tex: Tensor, height: int, levels: int | None, name: str, why: str,
                     exact_halving: bool = True) -> int:
    """The checked level count; a map that will be filtered (more than level 0) must be finite (policy: finite)."""
    n = _level_count(height, levels, exact_halving)
    if n > 1:
        check_finite(tex, name, why)
    return n


def pole_aware_pyramid(equi: Tensor, levels: int | None = None, sigma: float = 0.5) -> list[Tensor]:
    r"""Mip pyramid of an equirect map in which every level is an isotropic filter of constant angular size.

    Level ``k`` is ``L_k(c) = sum_d K_k(c, d) omega(d) L_0(d) / sum_d K_k(c, d) omega(d)`` with the spherical
    Gaussian ``K_k(c, d) = exp(kappa_k (c . d - 1))``, ``kappa_k = 1 / sigma_k^2``,
    ``sigma_k = sigma 2^k pi / H`` (see the module docstring for the factorisation that makes it fast).
    Near the poles the row footprint widens as ``1 / sin(colatitude)`` up to the full row, and the kernel
    reaches across the pole.

    Texels must be finite: the row filters would spread a NaN or inf over whole rows of every level, so a map
    with any raises :class:`~torchenv.core.finite.NonFiniteError` naming how many; replace them first with
    :func:`torchenv.core.finite.fix_nonfinite` (the mean of the finite neighbours, as ``maketx --fixnan`` does).
    The pyramid exports to ONNX at every size (see the module docstring); the check is skipped there.

    Args:
        equi: ``(B, C, H, 2H)`` map, any channels; float16/bfloat16 are filtered in float32.
        levels: number of levels including level 0 (the input itself); ``None``: all, down to ``(1, 2)``.
        sigma: kernel standard deviation in level-``k`` texels (at every level).

    Returns:
        list of ``(B, C, h_k, 2 h_k)`` tensors, ``h_k = ceil(H / 2^k)`` (:func:`level_heights`), finest first,
        in the dtype of ``equi``. Any ``H``: the kernel is ``K_k`` at every level, sampled at the level's texel
        centres; where a height is odd (no stride 2) the step is :func:`_resample_step`, so levels of, say,
        ``H = 255`` are as filtered as those of ``H = 256``.

    Raises:
        NonFiniteError: ``equi`` has NaN or inf texels (and more than one level is asked for).

    Example:
        >>> [t.shape[-2:] for t in pole_aware_pyramid(torch.rand(1, 3, 8, 16))]
        [torch.Size([8, 16]), torch.Size([4, 8]), torch.Size([2, 4]), torch.Size([1, 2])]
    """
    equi = check_equirect(equi, "equi")
    if not (isinstance(sigma, int | float) and 0.05 <= sigma <= 8):
        raise ValueError(f"sigma must be a number in [0.05, 8] (level-k texels), got {sigma!r}")
    n = _filtered_levels(equi, equi.shape[-2], levels, "equi", "the pyramid's filters would spread them",
                         exact_halving=False)
    b, c = equi.shape[:2]
    height = int(equi.shape[-2])  # a Python int under jit tracing too: it sizes the tables
    heights = level_heights(height)
    if b == 0:  # an empty batch: empty levels
        return [equi.new_zeros(0, c, hk, 2 * hk) for hk in heights[:n]]
    x = equi.to(compute_dtype(equi)).reshape(b * c, height, 2 * height)
    sigma = float(sigma)
    out, base, j = [equi], x, 0
    for k in range(1, n):
        hk = heights[k]
        if hk <= _DENSE:
            # Small levels in one dense step from a level of <= 64 rows: no recursion error where every texel
            # is a large part of the sphere. Each output sums thousands of texels: in float64, so that a
            # constant stays constant to the output's rounding whatever order the BLAS sums in (float32 sums
            # drifted by 2e-5 on one CPU).
            m = _dense(int(base.shape[-2]), hk, _kappa_step(height, j, k, sigma), x.device, torch.float64)
            x = (base.reshape(b * c, -1).to(torch.float64) @ m).to(x.dtype).view(b * c, hk, 2 * hk)
        elif heights[k - 1] % 2 == 0:
            x = _step(x, _kappa_step(height, k - 1, k, sigma))
        else:  # an odd level: no stride 2, the kernel sampled at the centres of ceil(h / 2) rows
            x = _resample_step(x, hk, _kappa_step(height, k - 1, k, sigma))
        if hk >= _DENSE_SRC:
            base, j = x, k
        out.append(x.view(b, c, hk, 2 * hk).to(equi.dtype))
    return out


class PoleAwareMipPyramid(nn.Module):
    """Module form of :func:`pole_aware_pyramid`: ``forward(equi (B, C, H, 2H)) -> list`` of levels.

    Example:
        >>> levels = PoleAwareMipPyramid()(torch.rand(2, 3, 16, 32))
        >>> len(levels), levels[-1].shape
        (5, torch.Size([2, 3, 1, 2]))
    """

    def __init__(self, levels: int | None = None, sigma: float = 0.5) -> None:
        super().__init__()
        self.levels = levels
        self.sigma = float(sigma)

    def forward(self, equi: Tensor) -> list[Tensor]:
        return pole_aware_pyramid(equi, self.levels, self.sigma)


def naive_pyramid(equi: Tensor, levels: int | None = None) -> list[Tensor]:
    """Baseline: the 2x2 average chain (``F.avg_pool2d``), blind to the sphere.

    A map with NaN or inf texels raises :class:`~torchenv.core.finite.NonFiniteError`, as every pyramid does.

    Example:
        >>> naive_pyramid(torch.ones(1, 1, 4, 8))[2]
        tensor([[[[1., 1.]]]])
    """
    equi = check_equirect(equi, "equi")
    n = _filtered_levels(equi, equi.shape[-2], levels, "equi", "every coarser level would average them in")
    x = equi.to(compute_dtype(equi))
    out = [equi]
    for _ in range(1, n):
        x = F.avg_pool2d(x, 2)
        out.append(x.to(equi.dtype))
    return out


def sin_weighted_pyramid(equi: Tensor, levels: int | None = None) -> list[Tensor]:
    """Baseline: 2x2 averages with the two rows weighted by ``sin`` of their colatitude (``maketx --envlatl``).

    OpenImageIO's lat-long texture maker weights rows by their solid angle but keeps a 2-texel horizontal
    filter, so polar rows stay as detailed as equatorial ones (checked against ``maketx`` in the benchmark).
    A map with NaN or inf texels raises :class:`~torchenv.core.finite.NonFiniteError`.

    Example:
        >>> sin_weighted_pyramid(torch.ones(1, 1, 4, 8))[1].shape
        torch.Size([1, 1, 2, 4])
    """
    equi = check_equirect(equi, "equi")
    n = _filtered_levels(equi, equi.shape[-2], levels, "equi", "every coarser level would average them in")
    x = equi.to(compute_dtype(equi))
    out = [equi]
    for _ in range(1, n):
        h = x.shape[-2]
        s = torch.sin((torch.arange(h, device=x.device, dtype=x.dtype) + 0.5) * (math.pi / h)).view(-1, 1)
        x = F.avg_pool2d(x * s, 2) / F.avg_pool2d(s.view(1, 1, h, 1), (2, 1)).view(-1, 1)
        out.append(x.to(equi.dtype))
    return out


# --------------------------------------------------------------------------------------------- cube maps


def cube_mip_chain(cube: Tensor, levels: int | None = None) -> list[Tensor]:
    """Mip chain of a cube map ``(B, 6, C, S, S)``: each level the 2x2 mean of the previous, face by face.

    Plain averaging is correct enough for cube faces, unlike equirect maps: a face texel's solid angle varies
    smoothly across the face (by at most 3 sqrt(3) ~ 5.2x from centre to corner, against up to ``H``x along an
    equirect column), so the four texels of a 2x2 block differ by less than ``6 / S`` in relative solid angle
    (about ``4.3 / S`` for large ``S``: 1.7% at ``S = 256``; 0 at ``S = 2``), and a texel's footprint is never
    more than sqrt(2)x longer one way than the other, so the box is a near-isotropic footprint everywhere; there
    is no pole. Filtering across face edges is left to the seamless lookup
    (:func:`torchenv.core.sampling.cube_sample`).

    Args:
        cube: ``(B, 6, C, S, S)``; float16/bfloat16 are averaged in float32.
        levels: number of levels including level 0; ``None``: while ``S`` halves exactly (down to 1x1).

    Returns:
        list of ``(B, 6, C, S / 2^k, S / 2^k)``, finest first, in the dtype of ``cube``.

    Raises:
        NonFiniteError: ``cube`` has NaN or inf texels (and more than one level is asked for).

    Example:
        >>> [t.shape[-1] for t in cube_mip_chain(torch.rand(1, 6, 3, 8, 8))]
        [8, 4, 2, 1]
    """
    cube = check_cube(cube, "cube")
    n = _filtered_levels(cube, cube.shape[-1], levels, "cube", "every coarser level would average them in")
    b, _, c, s, _ = cube.shape
    x = cube.to(compute_dtype(cube)).reshape(b * 6, c, s, s)
    out = [cube]
    for _ in range(1, n):
        x = F.avg_pool2d(x, 2)
        out.append(x.view(b, 6, c, *x.shape[-2:]).to(cube.dtype))
    return out


class CubeMipChain(nn.Module):
    """Module form of :func:`cube_mip_chain`: ``forward(cube (B, 6, C, S, S)) -> list`` of levels."""

    def __init__(self, levels: int | None = None) -> None:
        super().__init__()
        self.levels = levels

    def forward(self, cube: Tensor) -> list[Tensor]:
        return cube_mip_chain(cube, self.levels)
