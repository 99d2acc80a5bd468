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

Higher orders use the stable recurrence of the normalised associated Legendre functions in ``y`` with
``sin^m(theta)`` folded in (every value bounded), times ``cos(m phi), sin(m phi)`` from repeated rotation by
``(x + i z) / sin(theta)`` (no trigonometry per direction), in float64 for every input dtype: orders up to
``MAX_ORDER = 1000``.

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
# Basis values per chunk at high orders (all directions of a batch): the planes of a chunk are held twice (the
# list and its stack), so chunks of fewer directions keep that to about 2 x 16 MB of float32.
_PLANES = 1 << 22
_F32_ORDER = 64  # highest order whose basis float32 holds (see _basis_bands)


MAX_ORDER = 1000  # the float64 recurrence is checked to here (the addition theorem to 5e-9, near the poles too)


def check_order(order: object) -> int:
    """An SH order: a Python int in ``[0, MAX_ORDER]`` (bools refused).

    Above about order 1400 ``sin^m`` itself leaves float64's range where the bands still have weight; no map or
    basis of such an order fits in memory anyway (``(order + 1)**2`` coefficients per channel).
    """
    if isinstance(order, bool) or not isinstance(order, int) or not 0 <= order <= MAX_ORDER:
        raise ValueError(f"order must be an int in [0, {MAX_ORDER}], got {order!r}")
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
    if order > MAX_ORDER:
        raise ValueError(f"{name} has order {order} ({k} coefficients): orders up to {MAX_ORDER} are supported")
    return order


def _scaled_legendre(y: Tensor, rho: Tensor, order: int):
    """Yields ``(l, m, P_lm)``, the normalised ``N_lm P_l^m(y)`` **with** ``sin^m = rho^m`` folded in, m by m.

    With the ``sin^m`` left out, the polynomial part grows like ``e^(0.48 l)`` (float32's range ends near
    ``l = 185``: inf times an underflowed ``sin^m`` gave NaN from order 190 on); with it, every value is bounded
    by ``sqrt((2l + 1) / 4pi)``. The caller passes float64 planes: ``rho^m`` then stays normal far beyond any
    order :func:`check_order` admits. Only the two previous values of the recurrence are held.
    """
    pmm = torch.full_like(y, 1.0 / math.sqrt(4.0 * math.pi))
    for m in range(order + 1):
        if m:
            pmm = pmm * rho * math.sqrt((2 * m + 1) / (2 * m))
        yield m, m, pmm
        if m + 1 > order:
            break
        p2, p1 = pmm, y * (math.sqrt(2 * m + 3) * pmm)
        yield m + 1, m, p1
        for l in range(m + 2, order + 1):  # noqa: E741
            a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
            b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
            p2, p1 = p1, torch.addcmul(p2 * (-a * b), y, p1, value=a)
            yield l, m, p1


@constant_cache(maxsize=16)
def _recurrence(order: int) -> tuple[list[float], list[tuple[Tensor, Tensor]]]:
    """``p_mm`` for every m, and per band ``l >= 2`` the ``(a, b)`` of ``p_lm = a (y p_{l-1,m} - b p_{l-2,m})``
    for ``m <= l - 2`` (float64 ``(l - 1,)`` each; ``p_mm = N_mm (2m - 1)!!`` as a stable product)."""
    pmm = [1.0 / math.sqrt(4.0 * math.pi)]
    for m in range(1, order + 1):
        pmm.append(pmm[-1] * math.sqrt((2 * m + 1) / (2 * m)))
    coef = [(torch.empty(0), torch.empty(0))] * 2
    for l in range(2, order + 1):  # noqa: E741
        m = torch.arange(l - 1, dtype=torch.float64)
        coef.append((torch.sqrt((4 * l * l - 1) / (l * l - m * m)),
                     torch.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))))
    return pmm, coef


def _basis_bands(x: Tensor, y: Tensor, z: Tensor, order: int, dtype: torch.dtype | None = None) -> Tensor:
    """``((order + 1)**2, *shape)``: the basis at unit ``(x, y, z)`` planes in index order (general orders).

    ``Y_lm = sqrt2 p_lm(y) Re/Im (x + i z)^m`` with ``p_lm`` the normalised Legendre functions without
    ``sin^m``: polynomials in ``x, y, z``, so the gradients are exact at the poles too. ``p_lm`` grows up to
    about ``e^(0.48 l)``: float32's range ends near ``l = 185`` (inf times an underflowed ``(x + i z)^m`` gave NaN
    from order 190 on), float64's near 1480, so above ``_F32_ORDER`` it all runs in float64 (orders up to
    ``MAX_ORDER``; below, float32 planes stay in float32: ``e^(0.48 * 64)`` is far inside its range, and where
    ``(x + i z)^m`` underflows the term is below ``1e-24``). Band by band with every ``m`` at once, each band
    cast to ``dtype`` (default: the planes' dtype) as it is made.
    """
    dtype = y.dtype if dtype is None else dtype
    work = torch.float64 if order > _F32_ORDER or y.dtype == torch.float64 else torch.float32
    x, y, z = x.to(work).unsqueeze(0), y.to(work).unsqueeze(0), z.to(work).unsqueeze(0)
    pmm, coef = _recurrence(order)
    one = torch.ones_like(y)
    # Re and Im of (x + i z)^m for m = 1..order, (order, *shape).
    cs, sn = [x], [z]
    for _ in range(2, order + 1):
        c, s = cs[-1], sn[-1]
        cs.append(x * c - z * s)
        sn.append(torch.addcmul(x * s, z, c))
    cos_m = torch.cat(cs) * _SQRT2 if order else None
    sin_m = torch.cat(sn).flip(0) * _SQRT2 if order else None  # m = order..1, the order of the m < 0 half
    bands, prev2, prev1 = [one * pmm[0]], None, one * pmm[0]  # p_{l-2, m <= l-2}, p_{l-1, m <= l-1}
    for l in range(1, order + 1):  # noqa: E741
        top = [y * (math.sqrt(2 * l + 1) * pmm[l - 1]), one * pmm[l]]  # m = l - 1 and m = l
        if l >= 2:
            a, b = (t.view(-1, *([1] * (y.dim() - 1))).to(y.device, y.dtype) for t in coef[l])
            top.insert(0, a * (y * prev1[: l - 1] - b * prev2))
        p = torch.cat(top)  # (l + 1, *shape): p_lm for m = 0..l
        bands.append(torch.cat([(sin_m[order - l:] * p[1:].flip(0)), p[:1], cos_m[:l] * p[1:]]).to(dtype))
        prev2, prev1 = prev1, p
    bands[0] = bands[0].to(dtype)
    return torch.cat(bands)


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
    """``(B, C, p)`` of folded ``coeffs (B|1, C, K)`` at directions ``d (B|1, p, 3)`` (the general path).

    Above ``_F32_ORDER`` the basis and the normalisation of the directions run in float64 (see
    :func:`_basis_bands`; and near a pole a float32 ``y`` is rounded by ``eps / sin(theta)`` radians, while band
    ``l`` varies by ``l^2`` per radian there).
    """
    if order <= 2:
        (x, y, z), _ = unit_planes(d.to(dtype))
        return _contract(coeffs, torch.stack(_monomial_planes(x, y, z, order), 1))
    (x, y, z), _ = unit_planes(d.to(dtype if order <= _F32_ORDER else torch.float64))
    return _contract(coeffs, _basis_bands(x, y, z, order, dtype).transpose(0, 1))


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
    if order > 2:  # the Legendre recurrence dominates there: the general path, in float64
        return False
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
    _contract(coeffs, buf, dest)
    return True


def scale_pow2(t: Tensor, e: int) -> Tensor:
    """``t * 2^e``, exact (a power of two) unless the result leaves the dtype's range; in two halves, since
    ``2^e`` itself need not be representable (``2^128`` is not in float32)."""
    e1 = e // 2
    return t * 2.0 ** e1 * 2.0 ** (e - e1)


def _band_bounds(order: int, device: torch.device) -> Tensor:
    """``(K,)`` float64: ``sqrt((2l + 1) / 4pi)``, the largest ``|Y_lm|`` of each coefficient's band."""
    return torch.tensor([math.sqrt((2 * l + 1) / (4 * math.pi)) for l in range(order + 1)  # noqa: E741
                         for _ in range(2 * l + 1)], dtype=torch.float64, device=device)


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
    (x, y, z), _ = unit_planes(dirs.to(torch.float64))
    return _basis_bands(x, y, z, order, compute_dtype(dirs)).movedim(0, -1).to(dirs.dtype)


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

    Raises:
        ValueError: bad shapes, an order above ``MAX_ORDER``, or values beyond the dtype's range (coefficients
            near its largest value are evaluated scaled by a power of two, exactly).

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
    if capturing_graph() or not coeffs.numel():
        return _sh_eval(coeffs, dirs, order, dtype)
    # sum |c_k| max|Y_k| bounds every partial sum: near the dtype's largest value, partial sums could reach inf
    # and then NaN (inf - inf). Such coefficients are evaluated scaled by a power of two (exact) and scaled back.
    bound = float((coeffs.detach().to(torch.float64).abs() @ _band_bounds(order, coeffs.device)).max())
    finfo = torch.finfo(dtype)
    if not bound * 4 >= finfo.max:  # NaN coefficients: the ordinary path (NaN in, NaN out)
        return _sh_eval(coeffs, dirs, order, dtype)
    e = math.frexp(bound)[1]
    out = scale_pow2(_sh_eval(scale_pow2(coeffs.to(dtype), -e), dirs, order, dtype), e)
    if not bool(torch.isfinite(out).all()):
        raise ValueError(f"SH evaluation: values exceed the {dtype} range (coefficients up to "
                         f"{float(coeffs.detach().abs().max()):.3g}, values up to about {bound:.3g}, more than "
                         f"{finfo.max:.3g}): scale the coefficients down or evaluate in float64")
    return out.to(coeffs.dtype)


def _sh_eval(coeffs: Tensor, dirs: Tensor, order: int, dtype: torch.dtype) -> Tensor:
    bd, h, w, _ = dirs.shape
    c = coeffs.to(dtype)
    if order <= 2:
        c = c @ _fold_matrix(order, c.device, dtype)
    n = h * w
    if capturing_graph():
        out = _eval_chunk(c, dirs.reshape(bd, n, 3).to(dtype), order, dtype)
        return out.reshape(out.shape[0], coeffs.shape[1], h, w).to(coeffs.dtype)
    b = coeffs.shape[0] if bd == 1 else bd
    if b == 0 or n == 0:
        return coeffs.new_zeros(b, coeffs.shape[1], h, w)
    grad = torch.is_grad_enabled() and (c.requires_grad or dirs.requires_grad)
    step = _eval_step(n, bd, order, dirs.device)
    check_memory(_eval_bytes(b, coeffs.shape[1], n, bd, order, step, dtype.itemsize, grad),
                 f"SH evaluation of order {order} at {bd * n} directions", dirs.device)
    d = dirs.reshape(bd, n, 3).to(dtype)
    if order <= 2:  # the fused CPU kernel where the dispatch takes it (float32, no gradient)
        fused = dispatch.sh_eval(c, dirs)
        if fused is not None:
            return fused.to(coeffs.dtype)
    # Chunks on the CPU (GPUs gain nothing from them, unless the basis of all directions would be large); in
    # autograd the chunks are concatenated, otherwise each is copied into its slice of the output while it is
    # still in cache.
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


def _eval_step(n: int, bd: int, order: int, device: torch.device) -> int:
    """Directions per chunk of :func:`sh_eval`."""
    k = (order + 1) ** 2
    if device.type != "cpu" and bd * n * k <= 16 * _PLANES:
        return max(1, n)
    return max(1, min(_CHUNK, _PLANES // k) // max(1, bd))


def _eval_bytes(b: int, c: int, n: int, bd: int, order: int, step: int, itemsize: int, grad: bool) -> int:
    """Peak memory of :func:`sh_eval`: the output (twice: it is cast at the end), the directions in the compute
    dtype (a copy of an expanded or cast tensor) and a chunk's basis (its planes, their stack, float64
    recurrence planes); with autograd every chunk's basis is kept for the backward pass."""
    k = (order + 1) ** 2
    per_dir = bd * (3 * k * itemsize + 16 * 8) + (2 * c * itemsize if order > 2 else 0)
    return 2 * b * c * n * itemsize + bd * n * 3 * itemsize + per_dir * (n if grad else min(step, n))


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
    t = torch.zeros(2 * order + 1, height, order + 1, dtype=torch.float64)
    for l, m, v in _scaled_legendre(y, s, order):  # noqa: E741
        col = w * v * (_SQRT2 if m else 1.0)
        t[order + m, :, l] = col
        if m:
            t[order - m, :, l] = col
    return t.to(device=device, dtype=dtype)


@constant_cache(maxsize=32)
def _gather_index(order: int, device: torch.device) -> Tensor:
    """Index of coefficient ``l*l + l + m`` in the flattened ``(2 order + 1, order + 1)`` result."""
    idx = [(m + order) * (order + 1) + l for l in range(order + 1) for m in range(-l, l + 1)]  # noqa: E741
    return torch.tensor(idx, dtype=torch.int64, device=device)


def _project_bytes(b: int, c: int, h: int, order: int, itemsize: int) -> int:
    """Peak memory of :func:`sh_project`: the tables (built in float64, the row table twice), the map in the
    compute dtype (a copy when cast or expanded), the longitude transform, and the coefficients (three
    copies: the per-frequency products, their stack, the gather)."""
    n, w = order + 1, 2 * h
    tables = (2 * n - 1) * (w * (16 + itemsize) + h * n * (8 + itemsize) + 4 * h * 8)
    data = b * c * h * (w + 2 * n - 1) * itemsize
    return tables + data + 3 * b * c * (2 * n - 1) * n * itemsize


def sh_project(equi: Tensor, order: int = 2) -> Tensor:
    r"""SH coefficients of an equirect map: :math:`c_k = \int L(\omega) Y_k(\omega) d\omega`.

    Texels are point samples at the texel centres; the quadrature (centre sum in longitude, Fejer's first rule
    in colatitude) is exact for maps of band-limited radiance, see the module docstring.

    Args:
        equi: ``(B, C, H, 2H)`` finite map (negative values allowed).
        order: highest band, an int in ``[0, 1000]`` (``(order + 1)**2`` coefficients). The result is exact
            for radiance of degree ``<= H - 1 - order`` (so ``H >= 2 order + 1`` for a map of degree
            ``order``); beyond that, frequencies above the map's sampling alias.

    Returns:
        ``(B, C, (order + 1)**2)`` in the dtype of ``equi`` (half types computed in float32).

    Raises:
        NonFiniteError: the map holds NaN or inf texels.
        ValueError: coefficients beyond the dtype's range (texels near its largest value are projected scaled
            by a power of two, exactly; only coefficients that cannot be represented are refused).

    Example:
        >>> c = sh_project(torch.ones(1, 3, 8, 16), order=1)   # L = 1: c_0 = sqrt(4 pi), the rest 0
        >>> torch.allclose(c[..., 0], torch.tensor(2 * math.sqrt(math.pi))), c[..., 1:].abs().max() < 1e-6
        (True, tensor(True))
    """
    equi = check_equirect(equi)
    order = check_order(order)
    b, c, h, w = equi.shape
    check_memory(_project_bytes(b, c, h, order, compute_dtype(equi).itemsize),
                 f"SH projection of order {order} of a {tuple(equi.shape)} map", equi.device)
    check_finite(equi, "equirect map", "an SH projection mixes every texel into every coefficient")
    out = _project(equi, order)
    if capturing_graph() or not out.numel() or bool(torch.isfinite(out).all()):
        return out
    # Texels near the dtype's largest value: the sums overflowed (inf, or NaN from inf - inf). Project the map
    # scaled by a power of two (exact) and scale back; coefficients beyond the range are refused.
    e = math.frexp(float(equi.detach().abs().amax()))[1]
    scaled = _project(scale_pow2(equi.to(compute_dtype(equi)), -e), order)
    out = scale_pow2(scaled, e)
    if not bool(torch.isfinite(out).all()):
        finfo = torch.finfo(out.dtype)
        raise ValueError(f"SH projection of order {order}: coefficients reach about "
                         f"{float(scaled.abs().max()) * 2.0 ** e:.3g}, beyond the {out.dtype} range "
                         f"(+-{finfo.max:.3g}; the map's largest texel is {float(equi.detach().abs().max()):.3g}): "
                         "scale the map down or project it in float64")
    return out


def _project(equi: Tensor, order: int) -> Tensor:
    b, c, h, w = equi.shape
    dtype = compute_dtype(equi)
    f = equi.to(dtype).reshape(b * c * h, w) @ _lon_table(w, order, equi.device, dtype)  # (BCH, 2N+1)
    f = f.reshape(b * c, h, 2 * order + 1)
    lat = _lat_table(h, order, equi.device, dtype)  # (2N+1, H, N+1)
    # One 2-D product per azimuthal frequency (see _contract on batched products): (BC, 2N+1, N+1).
    g = torch.stack([torch.mm(f[:, :, j], lat[j]) for j in range(2 * order + 1)], 1)
    g = g.reshape(b * c, (2 * order + 1) * (order + 1))
    return g.index_select(1, _gather_index(order, equi.device)).reshape(b, c, (order + 1) ** 2).to(equi.dtype)
