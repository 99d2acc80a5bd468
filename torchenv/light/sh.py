r"""Real spherical harmonics: projection of equirect maps and evaluation along directions.

**Basis** (the one statement; ``docs/conventions.md`` repeats it). Real, orthonormal on the unit sphere
(``integral Y_k Y_k' dw = delta_kk'``), **polar axis +Y** (our up axis), **azimuth the map longitude**
``phi = atan2(z, x)`` (from +X towards +Z, ``u = phi / 2pi``), colatitude ``theta = acos(y)``; index
``k = l*l + l + m`` for ``0 <= l <= order``, ``-l <= m <= l``; **no Condon-Shortley phase**:

.. math::

    Y_{l,m} = \sqrt2 N_{l|m|} P_l^{|m|}(\cos\theta) \cos(m\phi)  \; (m > 0), \quad
    Y_{l,0} = N_{l0} P_l(\cos\theta), \quad
    Y_{l,m} = \sqrt2 N_{l|m|} P_l^{|m|}(\cos\theta) \sin(|m|\phi) \; (m < 0),

with :math:`N_{lm} = \sqrt{(2l+1)/(4\pi) \, (l-m)!/(l+m)!}` and :math:`P_l^m` the associated Legendre functions
*without* the ``(-1)^m`` factor. In Cartesian form, for unit ``(x, y, z)`` (``x = sin(theta) cos(phi)``,
``z = sin(theta) sin(phi)``), for ``l <= 2``:

====  ======  ==========================================================
 k    (l, m)  Y_k
====  ======  ==========================================================
 0    (0, 0)  ``0.28209479177387814``                 = 1 / (2 sqrt(pi))
 1    (1,-1)  ``0.4886025119029199 * z``              = sqrt(3 / (4 pi)) z
 2    (1, 0)  ``0.4886025119029199 * y``
 3    (1, 1)  ``0.4886025119029199 * x``
 4    (2,-2)  ``1.0925484305920792 * x * z``          = sqrt(15 / (4 pi)) x z
 5    (2,-1)  ``1.0925484305920792 * y * z``
 6    (2, 0)  ``0.31539156525252005 * (3 y^2 - 1)``   = sqrt(5 / (16 pi)) (3 y^2 - 1)
 7    (2, 1)  ``1.0925484305920792 * x * y``
 8    (2, 2)  ``0.5462742152960396 * (x^2 - z^2)``    = sqrt(15 / (16 pi)) (x^2 - z^2)
====  ======  ==========================================================

This is the usual graphics table (Sloan's "Stupid SH tricks", z up, no phase) read with
``(X, Y, Z)_z-up = (x, z, y)``: the same formulas with its ``Z`` our ``y``. Coefficients from a right-handed
z-up world mapped to ours as ``(X, Y, Z) = (x, -z, y)`` keep their values except those with ``m < 0``
(``sin(|m| phi)``, odd in ``z``), which change sign.

Higher orders use the stable recurrence of the normalised associated Legendre functions in ``y`` and of
``(x + i z)^m = sin^m(theta) e^{i m phi}`` (polynomials in ``x, y, z``: no trigonometry per direction).

**Projection** :math:`c_k = \int L(\omega) Y_k(\omega) d\omega`. The texel values are taken to be **point samples
of the radiance at the texel centres** (as :func:`~torchenv.core.sampling.radial_sample` reads them), and the
integral is the quadrature that is exact for band-limited maps: in longitude the texel-centre sum (the trapezoid
rule of a periodic function, exact for trigonometric degree ``< W``), in colatitude **Fejer's first rule** on the
row centres ``cos(theta_i)`` (they are the Chebyshev nodes; its weights are positive, sum to 2 and integrate
polynomials in ``cos(theta)`` of degree ``< H`` exactly). So ``c_k`` of ``Y_l`` is exact whenever the map samples a
radiance of degree ``<= H - 1 - l``: ``sh_eval(sh_project(L))`` returns ``L`` to rounding for ``L`` of degree
``<= order`` once ``H >= 2 order + 1``. (The texel solid angles ``geometry.equirect_texel_solid_angle`` as
weights would be exact for a radiance constant over each texel, but leave an ``O(1 / H^2)`` error on point
samples, about 2e-5 of a unit coefficient at H = 512 for orders up to 8; Fejer's row weights differ from them
by ``O(1 / H^2)`` and remove it.)
The cost is two matrix products: a ``(W, 2 order + 1)`` table over the columns and a ``(H, order + 1)`` table
per azimuthal frequency over the rows.

Values: any finite texels, negative ones included (an SH-reconstructed map dips below zero; the projection is
linear). NaN/inf texels are refused with :class:`~torchenv.core.finite.NonFiniteError` (a projection mixes every
texel into every coefficient). Zero-length and non-finite directions evaluate as +Y (the package rule,
``docs/conventions.md``), with zero gradient.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchenv._kernels import dispatch
from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_dirs, check_equirect, check_float, check_memory, compute_dtype
from torchenv.core.finite import check_finite
from torchenv.core.geometry import unit_planes

__all__ = ["sh_count", "sh_index", "sh_basis", "sh_project", "sh_eval", "check_order"]

_SQRT2 = math.sqrt(2.0)
_Y00 = 0.5 / math.sqrt(math.pi)
# Directions per evaluation chunk (eager CPU only): a chunk's planes stay in cache, and the buffers are reused
# instead of whole-image temporaries, each of which would be allocated and faulted in afresh.
_CHUNK = 1 << 15


def check_order(order: object) -> int:
    """An SH order: a Python int ``>= 0`` (bools refused)."""
    if isinstance(order, bool) or not isinstance(order, int) or order < 0:
        raise ValueError(f"order must be an int >= 0, got {order!r}")
    return order


def sh_count(order: int) -> int:
    """Number of coefficients of an order: ``(order + 1) ** 2``."""
    return (check_order(order) + 1) ** 2


def sh_index(l: int, m: int) -> int:  # noqa: E741
    """Coefficient index ``l * l + l + m`` of band ``l``, ``-l <= m <= l``."""
    if isinstance(l, bool) or isinstance(m, bool) or not isinstance(l, int) or not isinstance(m, int) \
            or l < 0 or abs(m) > l:
        raise ValueError(f"need ints l >= 0 and -l <= m <= l, got l={l!r}, m={m!r}")
    return l * l + l + m


def _order_of(k: int, name: str) -> int:
    order = math.isqrt(k) - 1
    if k < 1 or (order + 1) ** 2 != k:
        raise ValueError(f"{name} must have (order + 1)**2 coefficients in its last dimension, got {k}")
    return order


def _recurrence(order: int) -> list[tuple[int, int, float, float]]:
    """``(l, m, a, b)`` of ``p_lm = a (y p_{l-1,m} - b p_{l-2,m})`` for ``l >= m + 2``: normalised Legendre."""
    out = []
    for m in range(order + 1):
        for l in range(m + 2, order + 1):  # noqa: E741
            a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
            b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
            out.append((l, m, a, b))
    return out


def _pmm(order: int) -> list[float]:
    """``p_mm`` (the constant ``N_mm (2m - 1)!!`` without ``sin^m``), computed as a stable product."""
    p = [1.0 / math.sqrt(4.0 * math.pi)]
    for m in range(1, order + 1):
        p.append(p[-1] * math.sqrt((2 * m + 1) / (2 * m)))
    return p


def _legendre(y: Tensor, order: int) -> dict[tuple[int, int], Tensor | float]:
    """Normalised ``p_lm(y)`` (``Y_lm = sqrt2 p_l|m| sin^|m| trig`` for ``m != 0``, ``p_l0`` for ``m = 0``)."""
    pmm = _pmm(order)
    p: dict[tuple[int, int], Tensor | float] = {}
    rec = {(l, m): (a, b) for l, m, a, b in _recurrence(order)}  # noqa: E741
    for m in range(order + 1):
        p[(m, m)] = pmm[m]
        if m + 1 <= order:
            p[(m + 1, m)] = y * (math.sqrt(2 * m + 3) * pmm[m])
        for l in range(m + 2, order + 1):  # noqa: E741
            a, b = rec[(l, m)]
            p2 = p[(l - 2, m)]
            p2 = p2 * (-a * b) if isinstance(p2, Tensor) else torch.full_like(y, p2 * (-a * b))
            p[(l, m)] = torch.addcmul(p2, y, p[(l - 1, m)], value=a)
    return p


def _basis_planes(x: Tensor, y: Tensor, z: Tensor, order: int) -> list[Tensor]:
    """The ``(order + 1)**2`` basis functions at unit ``(x, y, z)`` planes, in index order (general orders)."""
    k = (order + 1) ** 2
    planes: list[Tensor | None] = [None] * k
    p = _legendre(y, order)
    one = torch.ones_like(y)
    c, s = one, torch.zeros_like(y)
    for m in range(order + 1):
        if m == 1:
            c, s = x, z
        elif m > 1:
            c, s = x * c - z * s, torch.addcmul(x * s, z, c)
        for l in range(m, order + 1):  # noqa: E741
            plm = p[(l, m)]
            if m == 0:
                planes[l * l + l] = one * plm if isinstance(plm, float) else plm
            else:
                planes[l * l + l + m] = c * (_SQRT2 * plm) if isinstance(plm, float) else c * plm * _SQRT2
                planes[l * l + l - m] = s * (_SQRT2 * plm) if isinstance(plm, float) else s * plm * _SQRT2
    return planes  # type: ignore[return-value]


# Order <= 2 at a direction: raw monomials, with the constants folded into the coefficients (_FOLD) so that each
# plane costs one multiply; y^2 stands for 3 y^2 - 1, whose -1 goes to the constant term.
_C1 = math.sqrt(3.0 / (4.0 * math.pi))
_C2 = math.sqrt(15.0 / (4.0 * math.pi))
_C20 = math.sqrt(5.0 / (16.0 * math.pi))
_C22 = math.sqrt(15.0 / (16.0 * math.pi))


@constant_cache(maxsize=32)
def _fold_matrix(order: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(K, K)`` M with ``sum_k c_k Y_k = sum_j (c @ M)_j plane_j`` for the monomial planes of order <= 2."""
    scale = [_Y00, _C1, _C1, _C1, _C2, _C2, 3.0 * _C20, _C2, _C22][: (order + 1) ** 2]
    m = torch.eye(len(scale), dtype=torch.float64) * torch.tensor(scale, dtype=torch.float64)  # no aten::diag in ONNX
    if order >= 2:
        m[6, 0] = -_C20
    return m.to(device=device, dtype=dtype)


def _monomial_planes(x: Tensor, y: Tensor, z: Tensor, order: int) -> list[Tensor]:
    planes = [torch.ones_like(y)]
    if order >= 1:
        planes += [z, y, x]
    if order >= 2:
        planes += [x * z, y * z, y * y, x * y, torch.addcmul(x * x, z, z, value=-1.0)]
    return planes


def _contract(coeffs: Tensor, planes: Tensor, out: Tensor | None = None) -> Tensor:
    """``coeffs (B|1, C, K) @ planes (B|1, K, p)`` as 2-D matrix products.

    Batched products of one matrix each go through ``at::parallel_for`` over the batch, which on a busy
    machine waits milliseconds for a second thread; one ``mm`` per batch (usually one) does not.
    """
    if capturing_graph():  # one broadcasting MatMul, no branches on (symbolic) batch sizes
        return torch.matmul(coeffs, planes)
    bc, c, k = coeffs.shape
    bp = planes.shape[0]
    if bp == 1:  # coefficient batches stacked into the rows of one product
        if out is None:
            return torch.mm(coeffs.reshape(bc * c, k), planes[0]).reshape(bc, c, -1)
        torch.mm(coeffs.reshape(bc * c, k), planes[0], out=out.view(bc * c, -1))
        return out
    if out is None:
        return torch.stack([torch.mm(coeffs[0 if bc == 1 else j], planes[j]) for j in range(bp)])
    for j in range(bp):
        torch.mm(coeffs[0 if bc == 1 else j], planes[j], out=out[j])
    return out


def _eval_chunk(coeffs: Tensor, d: Tensor, order: int, dtype: torch.dtype) -> Tensor:
    """``(B, C, p)`` of folded ``coeffs (B|1, C, K)`` at directions ``d (B|1, p, 3)`` (the general path)."""
    (x, y, z), _ = unit_planes(d.to(dtype))
    planes = _monomial_planes(x, y, z, order) if order <= 2 else _basis_planes(x, y, z, order)
    return _contract(coeffs, torch.stack(planes, 1))


# Squared lengths for which x / |x| is safe and accurate in float32 without unit_planes' rescaling.
_S_LO, _S_HI = 2.0**-100, 2.0**100


class _Workspace:
    """Buffers of one chunk size, allocated once per call: large temporaries allocated afresh for every chunk
    are mapped and faulted in each time, which costs more than the arithmetic."""

    def __init__(self, bd: int, k: int, p: int, dtype: torch.dtype, device: torch.device) -> None:
        self.s = torch.empty(bd, p, dtype=dtype, device=device)
        self.planes = torch.empty(bd, k, p, dtype=dtype, device=device)
        self.planes[:, 0].fill_(1.0)
        self.unit = self.planes[:, 1:4] if k >= 4 else torch.empty(bd, 3, p, dtype=dtype, device=device)


def _lean_chunk(coeffs: Tensor, d: Tensor, order: int, ws: _Workspace, dest: Tensor) -> bool:
    """The CPU fast path without autograd: writes ``dest (B, C, p)``, or returns False untouched.

    When every direction of the chunk is finite with a squared length in ``[2^-100, 2^100]`` (one min/max),
    ``d / |d|`` needs none of :func:`unit_planes`' guards (its ``where`` passes cost more than the rest of an
    order-2 evaluation). Equal to the general path to rounding. The components are read strided, where they lie.
    """
    x, y, z = d.unbind(-1)
    s = torch.mul(x, x, out=ws.s).addcmul_(y, y).addcmul_(z, z)
    lo, hi = torch.aminmax(s)
    if not (float(lo) >= _S_LO and float(hi) <= _S_HI):  # NaN fails too
        return False
    torch.rsqrt(s, out=s)
    zs, ys, xs = ws.unit.unbind(1)  # planes 1, 2, 3 of an order >= 1 basis: z, y, x
    torch.mul(z, s, out=zs)
    torch.mul(y, s, out=ys)
    torch.mul(x, s, out=xs)
    buf = ws.planes
    if order == 2:
        torch.mul(xs, zs, out=buf[:, 4])
        torch.mul(ys, zs, out=buf[:, 5])
        torch.mul(ys, ys, out=buf[:, 6])
        torch.mul(xs, ys, out=buf[:, 7])
        torch.mul(xs, xs, out=buf[:, 8]).addcmul_(zs, zs, value=-1.0)
    elif order > 2:
        torch.stack(_basis_planes(xs, ys, zs, order), 1, out=buf)
    _contract(coeffs, buf, dest)
    return True


def sh_basis(dirs: Tensor, order: int = 2) -> Tensor:
    """The real SH basis (see the module docstring) at directions.

    Args:
        dirs: ``(..., 3)`` floating directions of any length; zero-length and non-finite ones count as +Y.
        order: highest band ``l``.

    Returns:
        ``(..., (order + 1)**2)`` values in index order ``l*l + l + m``, in the dtype of ``dirs`` (half types
        computed in float32).

    Example:
        >>> sh_basis(torch.tensor([[0.0, 2.0, 0.0]]), order=1)
        tensor([[0.2821, 0.0000, 0.4886, 0.0000]])
    """
    dirs = check_float(dirs, "dirs")
    order = check_order(order)
    if dirs.shape[-1:] != (3,):
        raise ValueError(f"dirs must be (..., 3), got shape {tuple(dirs.shape)}")
    (x, y, z), _ = unit_planes(dirs)
    return torch.stack(_basis_planes(x, y, z, order), -1).to(dirs.dtype)


def sh_eval(coeffs: Tensor, dirs: Tensor) -> Tensor:
    r"""Evaluate SH expansions along directions: :math:`f(d) = \sum_k c_k Y_k(d / |d|)`.

    The order is read from the coefficient count. Orders <= 2 evaluate the raw monomials (``x, y, z, xz, ...``)
    with the normalisation constants folded into the coefficients (one multiply per basis function and pixel)
    and one matrix product, or, for float32 CPU tensors without autograd, in one pass of the fused kernel
    (``torchenv::sh_eval``); higher orders use the Legendre recurrence. On the CPU the pixels run in chunks
    that stay in cache (without autograd, into preallocated buffers, and directions of ordinary length skip
    the guards of :func:`~torchenv.core.geometry.unit_planes`: same values to rounding); exported graphs and
    GPUs take one pass.

    Args:
        coeffs: ``(B, C, (order + 1)**2)``, e.g. from :func:`sh_project`.
        dirs: ``(B, h, w, 3)`` directions of any length (need not be normalised); a batch of 1 on either side
            broadcasts. Zero-length and non-finite directions evaluate as +Y, with zero gradient.

    Returns:
        ``(B, C, h, w)`` in the dtype of ``coeffs`` (half types computed in float32).

    Example:
        >>> c = torch.zeros(1, 1, 9)
        >>> c[0, 0, 0] = 2 * math.sqrt(math.pi)   # the constant 1
        >>> sh_eval(c, torch.randn(1, 2, 3, 3)).round(decimals=5)
        tensor([[[[1., 1., 1.],
                  [1., 1., 1.]]]])
    """
    coeffs = check_float(coeffs, "coeffs")
    if coeffs.dim() != 3 or coeffs.shape[1] < 1:
        raise ValueError(f"coeffs must be (B, C, (order + 1)**2) with C >= 1, got shape {tuple(coeffs.shape)}")
    order = _order_of(coeffs.shape[-1], "coeffs")
    check_dirs(dirs, coeffs.shape[0], coeffs.device)
    dtype = compute_dtype(coeffs)
    bd, h, w, _ = dirs.shape
    c = coeffs.to(dtype)
    if order <= 2:
        c = c @ _fold_matrix(order, c.device, dtype)
    n = h * w
    d = dirs.reshape(bd, n, 3).to(dtype)
    if capturing_graph():
        out = _eval_chunk(c, d, order, dtype)
        return out.reshape(out.shape[0], coeffs.shape[1], h, w).to(coeffs.dtype)
    b = coeffs.shape[0] if bd == 1 else bd
    if b == 0 or n == 0:
        return coeffs.new_zeros(b, coeffs.shape[1], h, w)
    if order <= 2:  # the fused CPU kernel where the dispatch takes it (float32, no gradient)
        fused = dispatch.sh_eval(c, dirs)
        if fused is not None:
            return fused.to(coeffs.dtype)
    grad = torch.is_grad_enabled() and (c.requires_grad or d.requires_grad)
    # Chunks on the CPU only (GPUs gain nothing from them); in autograd the chunks are concatenated, otherwise
    # each is copied into its slice of the output while it is still in cache.
    step = n if d.device.type != "cpu" else max(1, _CHUNK // max(1, bd))
    if grad or d.device.type != "cpu":
        if n <= step:
            out = _eval_chunk(c, d, order, dtype)
        else:
            out = torch.cat([_eval_chunk(c, d[:, i:i + step], order, dtype) for i in range(0, n, step)], -1)
    else:
        out = torch.empty(b, c.shape[1], n, dtype=dtype, device=c.device)
        ws = None
        for i in range(0, n, step):
            di, dest = d[:, i:i + step], out[:, :, i:i + step]
            if ws is None or ws.s.shape[-1] != di.shape[1]:
                ws = _Workspace(bd, c.shape[-1], di.shape[1], dtype, d.device)
            if _lean_chunk(c, di, order, ws, dest):
                continue
            dest.copy_(_eval_chunk(c, di, order, dtype))
    return out.reshape(b, coeffs.shape[1], h, w).to(coeffs.dtype)


# ------------------------------------------------------------------------------------------------ projection


def fejer_weights(n: int) -> Tensor:
    """Fejer's first rule on ``[-1, 1]`` at ``cos((i + 0.5) pi / n)`` (float64 ``(n,)``, positive, sum 2).

    ``w_i = (2 / n) (1 - 2 sum_{j=1}^{n // 2} cos(2 j theta_i) / (4 j^2 - 1))``, exact for polynomials of degree
    ``< n`` (Waldvogel 2006).
    """
    theta = (torch.arange(n, dtype=torch.float64) + 0.5) * (math.pi / n)
    acc = torch.zeros(n, dtype=torch.float64)
    js = torch.arange(1, n // 2 + 1, dtype=torch.float64)
    for lo in range(0, js.numel(), 256):  # bounded (n, 256) blocks: n can be in the thousands
        j = js[lo:lo + 256]
        acc += (torch.cos(2.0 * theta[:, None] * j) / (4.0 * j * j - 1.0)).sum(1)
    return (2.0 / n) * (1.0 - 2.0 * acc)


@constant_cache(maxsize=32)
def _lon_table(width: int, order: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(W, 2 order + 1)``: column ``m + order`` holds ``(2pi / W) sin(|m| phi_j)`` (m < 0), 1, ``cos(m phi_j)``."""
    phi = (torch.arange(width, dtype=torch.float64) + 0.5) * (2.0 * math.pi / width)
    cols = [torch.sin(-m * phi) for m in range(-order, 0)] + [torch.ones_like(phi)]
    cols += [torch.cos(m * phi) for m in range(1, order + 1)]
    return (torch.stack(cols, 1) * (2.0 * math.pi / width)).to(device=device, dtype=dtype)


@constant_cache(maxsize=32)
def _lat_table(height: int, order: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(2 order + 1, H, order + 1)``: ``[m + order, i, l]`` = Fejer weight times the polar part of ``Y_lm``."""
    theta = (torch.arange(height, dtype=torch.float64) + 0.5) * (math.pi / height)
    y, s = torch.cos(theta), torch.sin(theta)
    w = fejer_weights(height)
    p = _legendre(y, order)
    t = torch.zeros(2 * order + 1, height, order + 1, dtype=torch.float64)
    for (l, m), v in p.items():  # noqa: E741
        col = w * (s ** m) * v * (_SQRT2 if m else 1.0)
        t[order + m, :, l] = col
        if m:
            t[order - m, :, l] = col
    return t.to(device=device, dtype=dtype)


@constant_cache(maxsize=32)
def _gather_index(order: int, device: torch.device) -> Tensor:
    """Index of coefficient ``l*l + l + m`` in the flattened ``(2 order + 1, order + 1)`` result."""
    idx = [(m + order) * (order + 1) + l for l in range(order + 1) for m in range(-l, l + 1)]  # noqa: E741
    return torch.tensor(idx, dtype=torch.int64, device=device)


def sh_project(equi: Tensor, order: int = 2) -> Tensor:
    r"""SH coefficients of an equirect map: :math:`c_k = \int L(\omega) Y_k(\omega) d\omega`.

    Texels are point samples at the texel centres; the quadrature (centre sum in longitude, Fejer's first rule
    in colatitude) is exact for maps of band-limited radiance, see the module docstring.

    Args:
        equi: ``(B, C, H, 2H)`` finite map (negative values allowed).
        order: highest band, an int ``>= 0`` (``(order + 1)**2`` coefficients). Any order runs; the result is
            exact for radiance of degree ``<= H - 1 - order`` (so ``H >= 2 order + 1`` for a map of degree
            ``order``); beyond that, frequencies above the map's sampling alias.

    Returns:
        ``(B, C, (order + 1)**2)`` in the dtype of ``equi`` (half types computed in float32).

    Raises:
        NonFiniteError: the map holds NaN or inf texels.

    Example:
        >>> c = sh_project(torch.ones(1, 3, 8, 16), order=1)   # L = 1: c_0 = sqrt(4 pi), the rest 0
        >>> torch.allclose(c[..., 0], torch.tensor(2 * math.sqrt(math.pi))), c[..., 1:].abs().max() < 1e-6
        (True, tensor(True))
    """
    equi = check_equirect(equi)
    order = check_order(order)
    b, c, h, w = equi.shape
    itemsize = 8 if equi.dtype == torch.float64 else 4
    check_memory(((2 * order + 1) * (h * (order + 1) + w) + b * c * h * (2 * order + 1)) * itemsize,
                 f"SH projection of order {order}", equi.device)
    check_finite(equi, "equirect map", "an SH projection mixes every texel into every coefficient")
    dtype = compute_dtype(equi)
    f = equi.to(dtype).reshape(b * c * h, w) @ _lon_table(w, order, equi.device, dtype)  # (BCH, 2N+1)
    f = f.reshape(b * c, h, 2 * order + 1)
    lat = _lat_table(h, order, equi.device, dtype)  # (2N+1, H, N+1)
    # One 2-D product per azimuthal frequency (see _contract on batched products): (BC, 2N+1, N+1).
    g = torch.stack([torch.mm(f[:, :, j], lat[j]) for j in range(2 * order + 1)], 1)
    g = g.reshape(b * c, (2 * order + 1) * (order + 1))
    return g.index_select(1, _gather_index(order, equi.device)).reshape(b, c, (order + 1) ** 2).to(equi.dtype)
