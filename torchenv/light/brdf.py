r"""The split-sum BRDF table (Karis 2013): the scale ``A`` and bias ``B`` of the GGX specular integral.

The BRDF is torchenv's one specular BRDF, :mod:`torchenv.light.microfacet` (GGX ``D``, the height-correlated
Smith masking-shadowing ``G2`` by default, Schlick's Fresnel, ``alpha = r^2``). The table calls that module's
``visibility`` rather than a copy of its own, so that the split-sum shading, the sampled mode and the
Monte-Carlo reference integrate the same BRDF, the one of Filament, glTF 2.0 and path tracers (Heitz 2014: the
height-correlated Smith term is the exact masking-shadowing of a GGX surface). With Schlick's Fresnel
``F = F0 + (1 - F0) (1 - v.h)^5`` the directional albedo is linear in ``F0``::

    integral over the hemisphere of f_spec(l, v) (n.l) dl = F0 * A(n.v, r) + B(n.v, r)

    f_spec = D(h) G2(l, v) F(v.h) / (4 (n.l) (n.v)) = D(h) V(l, v) F(v.h),   h = (l + v) / |l + v|
    A      = integral (1 - Fc) D G2 / (4 (n.v)) dl,   B = integral Fc D G2 / (4 (n.v)) dl,   Fc = (1 - v.h)^5

``masking`` names the ``G2`` (:data:`~torchenv.light.microfacet.MASKING`): ``"smith"`` (height-correlated, the
default), ``"smith-separable"`` (``G1(n.l) G1(n.v)``, Mitsuba 3's) or ``"smith-schlick"`` (Karis' ``k = alpha / 2``,
for assets tuned to it; darker than a path tracer: at ``n.v = 0.5``, ``alpha = 0.36`` its ``G1`` is 0.847 where
Smith's is 0.918). ``A + B`` is the single-scattering albedo ``E_ss`` (``F0 = 1``); ``1 - E_ss`` is the energy a
rough surface loses, which :func:`~torchenv.light.microfacet.multiple_scattering` puts back.

Layout of :func:`brdf_lut` ``(2, size, size)``: channel 0 is ``A``, channel 1 is ``B``; **rows are roughness**,
**columns are n.v**, at texel centres as everywhere in torchenv: texel ``(i, j)`` holds roughness
``(i + 0.5) / size`` and ``n.v = (j + 0.5) / size`` (so ``n.v`` stays in ``(0, 1]``, where the integral is
defined, and GPU-style bilinear lookups with clamp-to-edge read it unchanged). :func:`brdf_lut_sample` is that
lookup. (Filament's DFG texture stores ``(B, A + B)`` instead; the glTF sample viewer's ``lut_ggx`` ``(A, B)``
with ``n.v`` along x and roughness along y, like this one.)

How it is computed: the integral is written over the half vector ``h`` (``dl = 4 (v.h) dh``) in the angles
``(psi, phi)`` with ``tan(theta_h) = alpha tan(psi)``, which makes ``D (n.h) dh`` uniform (``psi`` is GGX's
inverse CDF in angle form, ``xi = sin^2 psi``), so a fixed rule resolves the lobe at every roughness, down to the
mirror. The horizon ``n.l = 0`` is handled exactly: for ``theta_h < pi/4 - theta_v/2`` the whole ring of ``phi``
is above it, for ``theta_h > pi/4 + theta_v/2`` none of it, and in between ``phi`` runs to
``acos(-cot(theta_v) cot(2 theta_h))``. Each piece is integrated by tanh-sinh in ``psi`` (robust to the
endpoint behaviour of the cut) and Gauss-Legendre in ``phi``, in float64. The integrand is
``G2 F (v.h) / ((n.v)(n.h))`` with ``G2 / (n.v) = 4 (n.l) V``: the visibility is finite as ``n.v -> 0``, where
``G2`` and ``n.v`` both vanish. Errors are below ``1e-5`` (the tests check ``<= 2e-3`` against independent,
much denser quadratures over ``h`` and over ``l``, and compare with published tables).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from torchenv._runtime import constant_cache
from torchenv.core._checks import check_float, check_memory, check_size, compute_dtype
from torchenv.light.microfacet import check_masking, visibility

__all__ = ["brdf_integral", "brdf_lut", "brdf_lut_sample", "BrdfLutSample", "check_lut_size"]

# Nodes of the rules (tanh-sinh: 2 * _TS_HALF + 1 in psi per piece; Gauss-Legendre: _GL_PHI in phi). The error
# at these sizes is about 3e-6 over the 64 x 64 table (1e-12 at 4x the nodes), far inside the 2e-3 required.
_TS_HALF = 16
_TS_STEP = 3.2 / _TS_HALF  # t in [-3.2, 3.2]: the end nodes lie within 1e-16 of the interval's ends
_GL_PHI = 32
_CHUNK = 256  # (n.v, roughness) points per pass: about 50 MB of float64 temporaries


def _tanh_sinh(n: int, step: float) -> tuple[Tensor, Tensor]:
    """Nodes in ``(0, 1)`` and weights of the tanh-sinh (double exponential) rule with ``2n + 1`` nodes."""
    t = torch.arange(-n, n + 1, dtype=torch.float64) * step
    y = (math.pi / 2) * torch.sinh(t)
    x = torch.sigmoid(2 * y)
    w = step * (math.pi / 4) * torch.cosh(t) / torch.cosh(y) ** 2
    return x, w


def _gauss_legendre(n: int) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre nodes and weights on ``[0, 1]``."""
    x, w = np.polynomial.legendre.leggauss(n)
    return torch.from_numpy((x + 1) / 2), torch.from_numpy(w / 2)


def _pieces(nv: Tensor, alpha: Tensor, masking: str) -> tuple[Tensor, Tensor]:
    """Quadrature over the two pieces of the half-vector domain; ``nv``, ``alpha`` are ``(P, 1, 1)`` float64."""
    xs, ws = _tanh_sinh(_TS_HALF, _TS_STEP)
    xp, wp = _gauss_legendre(_GL_PHI)
    xs, ws = xs.view(-1, 1), ws.view(-1, 1)
    xp, wp = xp.view(1, -1), wp.view(1, -1)
    sv = torch.sqrt((1 - nv) * (1 + nv))
    theta_v = torch.atan2(sv, nv)
    # psi of the two horizon breakpoints: tan(psi) = tan(theta_h) / alpha (pi/2 for the mirror, alpha = 0).
    psi1 = torch.atan2(torch.tan(math.pi / 4 - theta_v / 2), alpha)
    psi2 = torch.atan2(torch.tan(math.pi / 4 + theta_v / 2), alpha)
    a_sum = torch.zeros(nv.shape[0], dtype=torch.float64)
    b_sum = torch.zeros_like(a_sum)
    for lo, hi, full in ((torch.zeros_like(psi1), psi1, True), (psi1, psi2, False)):
        psi = lo + (hi - lo) * xs
        sp, cp = torch.sin(psi), torch.cos(psi)
        q = torch.sqrt(cp * cp + (alpha * sp) ** 2).clamp_min(1e-300)
        ch, sh = cp / q, alpha * sp / q  # cos and sin of theta_h
        if full:
            phi_max = torch.full_like(psi, math.pi)
        else:
            # n.l = 2 (v.h)(n.h) - n.v > 0  <=>  cos(phi) > -cos(theta_v) cos(2 theta_h) / (sin(theta_v) sin(2 theta_h))
            c0 = -nv * (ch - sh) * (ch + sh) / (2 * ch * sh * sv).clamp_min(1e-300)
            phi_max = torch.acos(c0.clamp(-1.0, 1.0))
        phi = phi_max * xp
        vh = sv * sh * torch.cos(phi) + nv * ch
        nl = (2 * vh * ch - nv).clamp_min(0.0)
        # D (n.h) dh is uniform in (psi, phi), so the integrand is G2 F (v.h) / ((n.v) (n.h)) times the Jacobian
        # 2 sin(psi) cos(psi) dpsi: with n.h = cos(psi) / q that is G2 F (v.h) / (n.v) * 2 sin(psi) q. G2 / n.v is
        # 4 (n.l) V with microfacet's visibility V (finite for n.v -> 0, where G2 and n.v both vanish).
        g = 4 * nl * visibility(nl, nv, alpha, masking)
        base = g * vh * (2 * sp * q) * ((hi - lo) * ws) * (phi_max * wp)
        fc = (1 - vh).clamp_min(0.0) ** 5
        a_sum = a_sum + (base * (1 - fc)).sum((-1, -2))
        b_sum = b_sum + (base * fc).sum((-1, -2))
    # phi over [0, phi_max] stands for [-phi_max, phi_max]: (1 / 2pi) * 2 = 1 / pi.
    return a_sum / math.pi, b_sum / math.pi


def brdf_integral(n_dot_v: Tensor | float, roughness: Tensor | float, masking: str = "smith") -> tuple[Tensor, Tensor]:
    """The split-sum terms ``(A, B)`` at any ``n.v`` in ``(0, 1]`` and roughness in ``[0, 1]`` (float64).

    The quadrature :func:`brdf_lut` tabulates (see the module docstring), for points off the table's texel
    centres, e.g. exact references for shading tests. Not differentiable; float64 on the CPU.

    Args:
        n_dot_v: cosine between the normal and the view direction, in ``(0, 1]``; a tensor or a float.
        roughness: perceptual roughness ``r`` (``alpha = r^2``) in ``[0, 1]``; broadcasts with ``n_dot_v``.
        masking: the masking-shadowing term, one of :data:`~torchenv.light.microfacet.MASKING` (module docstring).

    Returns:
        ``(A, B)``, float64 tensors of the broadcast shape.

    Raises:
        ValueError: a value outside its range (or not finite), or an unknown ``masking``.

    Example:
        >>> a, b = brdf_integral(0.5, 0.0)  # the mirror: F(v.h) with v.h = n.v, and G = 1
        >>> round(float(a + b), 9), round(float(b), 6), round(0.5**5, 6)
        (1.0, 0.03125, 0.03125)
        >>> [round(float(sum(brdf_integral(0.5, 0.6, m))), 3) for m in ("smith", "smith-separable", "smith-schlick")]
        [0.782, 0.776, 0.677]
    """
    check_masking(masking)
    nv = torch.as_tensor(n_dot_v, dtype=torch.float64).detach().cpu()
    r = torch.as_tensor(roughness, dtype=torch.float64).detach().cpu()
    if not bool(((nv > 0) & (nv <= 1)).all()):
        raise ValueError("n_dot_v must lie in (0, 1] (the split-sum integral is defined for n.v > 0)")
    if not bool(((r >= 0) & (r <= 1)).all()):
        raise ValueError("roughness must lie in [0, 1]")
    nv, r = torch.broadcast_tensors(nv, r)
    shape = nv.shape
    check_memory(_integral_bytes(nv.numel()), f"the split-sum integral at {nv.numel()} points")
    nv, alpha = nv.reshape(-1), r.reshape(-1) ** 2
    # Each chunk's sums copied into the result at once: kept as they came, small tensors among the freed
    # temporaries of the next chunks would keep the heap from shrinking (about 2.5 MB of RSS per chunk).
    a = torch.empty(nv.numel(), dtype=torch.float64)
    b = torch.empty_like(a)
    for s in range(0, nv.numel(), _CHUNK):
        pa, pb = _pieces(nv[s : s + _CHUNK].view(-1, 1, 1), alpha[s : s + _CHUNK].view(-1, 1, 1), masking)
        a[s : s + _CHUNK], b[s : s + _CHUNK] = pa, pb
    return a.view(shape), b.view(shape)


def _integral_bytes(points: int) -> int:
    """Peak memory of :func:`brdf_integral` at ``points`` points: 48 bytes a point (the float64 inputs, their
    flattened copies and the results) and one chunk's temporaries (measured: about 50 MB)."""
    return 48 * points + (60 << 20)


def _lut_bytes(size: int, itemsize: int = 4) -> int:
    """Peak memory of :func:`brdf_lut` of ``size``: the float64 grid of ``size^2`` points (rows and columns
    broadcast, 16 bytes a point), the integral's working set, the cached table (16) and the caller's copy."""
    return 16 * size * size + _integral_bytes(size * size) + (16 + 2 * itemsize) * size * size


def check_lut_size(size: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> int:
    """``size`` if :func:`brdf_lut` of that size can get its memory, else ``ValueError`` naming the size and the
    memory it needs (the check :func:`brdf_lut` makes itself, callable before any other work).

    Example:
        >>> check_lut_size(64)
        64
        >>> try:
        ...     check_lut_size(100000)
        ... except ValueError as e:
        ...     print(str(e).split(" of memory")[0])
        the split-sum BRDF table of size 100000 needs about 819.6 GiB
    """
    check_size(size, "size")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    check_memory(_lut_bytes(size, torch.empty((), dtype=dtype).element_size()),
                 f"the split-sum BRDF table of size {size}", device)
    return size


@constant_cache(maxsize=8)
def _lut_table(size: int, masking: str = "smith") -> Tensor:
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size
    rough, nv = torch.meshgrid(c, c, indexing="ij")  # rows: roughness, columns: n.v
    a, b = brdf_integral(nv, rough, masking)
    return torch.stack([a, b])


def brdf_lut(
    size: int = 64, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
    masking: str = "smith",
) -> Tensor:
    """The split-sum BRDF table ``(2, size, size)``: ``A`` (channel 0) and ``B`` (channel 1).

    ``integral f_spec(l, v) (n.l) dl = F0 * A + B`` for the BRDF of :mod:`torchenv.light.microfacet`: GGX
    (``alpha = roughness^2``), Schlick's Fresnel and the masking-shadowing term ``masking`` (default the
    height-correlated Smith ``G2`` of Filament, glTF 2.0 and path tracers); see the module docstring for the
    formulas. Rows index roughness, columns ``n.v``, at texel centres: texel ``(i, j)`` is roughness
    ``(i + 0.5) / size`` and ``n.v = (j + 0.5) / size``. Computed once per size and masking by float64 quadrature
    (errors below ``1e-5``; about a second at 64 on one core) and cached (``torchenv.clear_caches()`` empties the
    cache); each call returns a new tensor, which the caller may modify.

    Args:
        size: texels per side, an int >= 1.
        device: device of the result.
        dtype: floating dtype of the result.
        masking: ``"smith"`` (default), ``"smith-separable"`` or ``"smith-schlick"``
            (:data:`~torchenv.light.microfacet.MASKING`).

    Returns:
        ``(2, size, size)`` tensor, values in ``[0, 1]`` with ``A + B <= 1``.

    Example:
        >>> lut = brdf_lut(16)
        >>> lut.shape
        torch.Size([2, 16, 16])
        >>> bool((lut[0] + lut[1] <= 1).all())
        True
    """
    check_lut_size(size, device, dtype)
    return _lut_table(size, check_masking(masking)).to(device=device, dtype=dtype, copy=True)


def _as_tensor(x: Tensor | float, name: str, like: Tensor) -> Tensor:
    if isinstance(x, Tensor):
        check_float(x, name)
        if x.device != like.device:
            raise ValueError(f"{name} is on {x.device} but the table is on {like.device}: move them to one device")
        return x
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise TypeError(f"{name} must be a floating tensor or a number, got {type(x).__name__}")
    return torch.tensor(float(x), dtype=like.dtype, device=like.device)


def _coordinate(x: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Bilinear taps along one axis of ``n`` texel centres: ``(i0, i1, frac)`` of values clamped to ``[0, 1]``."""
    # NaN reads as 0 (the first texel), +-inf clamp to the ends; the where comes first so no NaN reaches floor.
    x = torch.where(torch.isnan(x), torch.zeros_like(x), x).clamp(0.0, 1.0)
    p = (x * n - 0.5).clamp(0.0, n - 1.0)
    i0 = torch.floor(p).clamp(max=max(n - 2, 0))
    frac = p - i0
    i0 = i0.to(torch.int64)
    i1 = (i0 + 1).clamp(max=n - 1)
    return i0, i1, frac


def brdf_lut_sample(lut: Tensor, n_dot_v: Tensor | float, roughness: Tensor | float) -> tuple[Tensor, Tensor]:
    """Bilinear lookup ``(A, B)`` of a split-sum table at ``n.v`` and roughness, clamped to the texel centres.

    The lookup a GPU does with clamp-to-edge and ``align_corners=False``: with the table's layout (rows
    roughness, columns ``n.v``, texel ``(i, j)`` at ``((j + 0.5) / W, (i + 0.5) / H)``), ``n.v`` and roughness
    are clamped to ``[0, 1]`` and then to the outermost texel centres, so ``n.v <= 0`` (back-facing) reads the
    first column and roughness 0 the first row. NaN reads as 0 (its gradient is zero). Differentiable with
    respect to the table and both coordinates (piecewise linear: kinks at texel centres); exports to ONNX as
    ``Floor``, ``Gather`` and arithmetic.

    Args:
        lut: ``(2, H, W)`` table, e.g. :func:`brdf_lut`; H and W need not be equal.
        n_dot_v: tensor of any shape (or a float), cosine of the normal and the view direction.
        roughness: tensor broadcastable with ``n_dot_v`` (or a float), perceptual roughness.

    Returns:
        ``(A, B)``, each of the broadcast shape, in the promoted dtype of the inputs (float32 for half tables).

    Raises:
        TypeError / ValueError: a table not ``(2, H, W)`` floating, inputs on another device or not floating.

    Example:
        >>> lut = brdf_lut(16)
        >>> a, b = brdf_lut_sample(lut, torch.tensor([0.5, 1.0]), torch.tensor([0.3, 0.7]))
        >>> a.shape, bool(((a + b) <= 1).all())
        (torch.Size([2]), True)
    """
    check_float(lut, "lut")
    if lut.dim() != 3 or lut.shape[0] != 2 or lut.shape[1] < 1 or lut.shape[2] < 1:
        raise ValueError(f"lut must be (2, H, W) with H, W >= 1 (A and B), got shape {tuple(lut.shape)}")
    nv = _as_tensor(n_dot_v, "n_dot_v", lut)
    r = _as_tensor(roughness, "roughness", lut)
    dtype = torch.promote_types(torch.promote_types(compute_dtype(lut), compute_dtype(nv)), compute_dtype(r))
    nv, r = torch.broadcast_tensors(nv.to(dtype), r.to(dtype))
    h, w = lut.shape[1:]
    x0, x1, fx = _coordinate(nv, w)
    y0, y1, fy = _coordinate(r, h)
    flat = lut.to(dtype).reshape(2, h * w)

    def tap(yi: Tensor, xi: Tensor) -> Tensor:
        return flat[:, (yi * w + xi).reshape(-1)].reshape((2, *nv.shape))

    top = torch.lerp(tap(y0, x0), tap(y0, x1), fx)
    bottom = torch.lerp(tap(y1, x0), tap(y1, x1), fx)
    a, b = torch.lerp(top, bottom, fy).unbind(0)
    return a, b


class BrdfLutSample(nn.Module):
    """Module form of :func:`brdf_lut_sample`: ``forward(lut, n_dot_v, roughness) -> (A, B)``.

    Example:
        >>> a, b = BrdfLutSample()(brdf_lut(16), torch.rand(2, 4, 4), torch.rand(2, 4, 4))
        >>> a.shape
        torch.Size([2, 4, 4])
    """

    def forward(self, lut: Tensor, n_dot_v: Tensor, roughness: Tensor) -> tuple[Tensor, Tensor]:
        return brdf_lut_sample(lut, n_dot_v, roughness)
