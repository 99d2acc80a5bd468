r"""Diffuse irradiance: the outgoing radiance of a white Lambertian surface lit by an environment.

.. math::

    E(n) = \frac{1}{\pi} \int_{S^2} L(\omega) \max(0, n \cdot \omega) \, d\omega

(``E = c`` for a constant map ``L = c``). Two methods:

* ``method="sh"`` (default): the SH convolution (Ramamoorthi and Hanrahan 2001). By Funk-Hecke the clamped
  cosine multiplies band ``l`` of ``L`` by :math:`\hat A_l = 2\pi \int_0^1 P_l(t) \, t \, dt`:
  ``A_0 = pi``, ``A_1 = 2pi/3``, ``A_2 = pi/4``, ``A_l = 0`` for odd ``l > 1`` and, for even ``l >= 2``,

  .. math:: \hat A_l = \frac{2\pi (-1)^{l/2 - 1}}{(l + 2)(l - 1)} \frac{l!}{2^l ((l/2)!)^2}

  so ``E = sum_k (A_l / pi) w_l c_k Y_k(n)`` with ``c = sh_project(L, order)`` (texels as point samples, see
  :mod:`torchenv.light.sh`) and ``w_l`` the window: ``None`` (``w_l = 1``, the exact convolution of the
  order-limited map), ``"hanning"`` (``w_l = (1 + cos(pi l / (order + 1))) / 2``) or ``"lanczos"``
  (``w_l = sinc(l / (order + 1)) = sin(pi l / (order + 1)) / (pi l / (order + 1))``), Sloan's deringing windows
  ("Stupid Spherical Harmonics Tricks", 2008): they damp the high bands so that a sun does not ring into
  negative irradiance, at the price of blurring. ``w_0 = 1``: the mean (a constant map) is kept exactly.
  Order 2 is within a few percent of the exact answer for smooth lighting (its truncation error is
  ``A_4 / pi = 1 / 24`` of band 4 and less beyond); ``scripts/bench_light.py`` charts orders 0 to 8.
* ``method="exact"``: direct summation over the texels, each texel a **constant radiance over its footprint**
  (the lat-long rectangle), each with the exact integral of the clamped cosine over that footprint:
  ``E(n) = (1 / pi) sum_t L_t integral_{texel t} max(0, n . w) dw``. Texels wholly above the horizon of ``n``
  take the closed form ``n . integral_t w dw``, texels wholly below 0; the texels the horizon crosses are
  integrated in closed form in longitude and by Gauss-Legendre in colatitude, split where the integrand has
  kinks (where the horizon touches a row, and crosses the texel's meridian edges) with a cosine substitution
  against the power-3/2 behaviour at the touching points: within about 1e-9 of the map's mean at any size
  (1e-12 from 8 rows on; checked against closed forms in ``tests/light/test_irradiance.py``). No band limit:
  the right answer for tiny maps (a 1 x 2 map of a constant gives that constant for every normal, a sun of one
  texel stays sharp), and the reference for the SH path. It costs ``O(texels x normals)``: for small maps (it
  refuses more than 2^26 texel-normal pairs, about half a minute). ``order`` and ``window`` do not apply.

Inputs: any finite map, negative texels included (an SH-reconstructed map can dip below zero; irradiance is
linear, so a negative map gives the negated irradiance). NaN/inf texels are refused with
:class:`~torchenv.core.finite.NonFiniteError` (irradiance filters the whole sphere). Normals may have any length;
zero-length and non-finite normals count as +Y (the package rule, ``docs/conventions.md``), with zero gradient.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, constant_cache
from torchenv.core._checks import check_choice, check_dirs, check_equirect, check_memory
from torchenv.core.finite import check_finite
from torchenv.core.geometry import equirect_dirs, unit_planes
from torchenv.light.sh import check_order, sh_eval, sh_project

__all__ = [
    "WINDOWS",
    "METHODS",
    "cosine_lobe_factors",
    "sh_window",
    "irradiance_sh",
    "diffuse_irradiance",
    "DiffuseIrradiance",
]

WINDOWS = (None, "hanning", "lanczos")
METHODS = ("sh", "exact")
_EXACT_PAIR_LIMIT = 1 << 26


def _gauss_nodes(height: int) -> int:
    """Gauss-Legendre nodes per smooth piece of a crossed texel's colatitude range: more for the long rows of
    tiny maps (measured: every texel integral within about 1e-9 of its limit, 1e-12 from 8 rows on)."""
    return 16 if height <= 4 else 12 if height <= 32 else 8


def cosine_lobe_factors(order: int) -> list[float]:
    """``A_l`` for ``l = 0..order``: the clamped cosine's factor per band (``pi, 2pi/3, pi/4, 0, -pi/24, ...``)."""
    out = []
    for l in range(check_order(order) + 1):  # noqa: E741
        if l == 0:
            out.append(math.pi)
        elif l == 1:
            out.append(2.0 * math.pi / 3.0)
        elif l % 2:
            out.append(0.0)
        else:
            sign = -1.0 if (l // 2 - 1) % 2 else 1.0
            out.append(2.0 * math.pi * sign / ((l + 2) * (l - 1)) * math.comb(l, l // 2) / 2.0**l)
    return out


def sh_window(order: int, window: str | None) -> list[float]:
    """The window factors ``w_l`` for ``l = 0..order`` (all 1 for ``None``)."""
    order = check_order(order)
    check_choice(window, WINDOWS, "window")  # type: ignore[arg-type]
    if window is None:
        return [1.0] * (order + 1)
    t = [l / (order + 1) for l in range(order + 1)]  # noqa: E741
    if window == "hanning":
        return [(1.0 + math.cos(math.pi * v)) / 2.0 for v in t]
    return [1.0 if v == 0 else math.sin(math.pi * v) / (math.pi * v) for v in t]


@constant_cache(maxsize=32)
def _band_factors(order: int, window: str | None, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``(K,)``: ``A_l / pi * w_l`` repeated over the ``2l + 1`` coefficients of each band."""
    f = [a / math.pi * w for a, w in zip(cosine_lobe_factors(order), sh_window(order, window), strict=True)]
    return torch.tensor([f[l] for l in range(order + 1) for _ in range(2 * l + 1)], dtype=dtype, device=device)  # noqa: E741


def irradiance_sh(equi: Tensor, order: int = 2, window: str | None = None) -> Tensor:
    """SH coefficients ``(B, C, (order + 1)**2)`` of the irradiance ``E`` of a map (its :func:`sh_project`
    times ``A_l / pi`` and the window).

    Project once, shade many buffers: ``sh_eval(irradiance_sh(equi), normals)`` equals
    ``diffuse_irradiance(equi, normals)``.

    Example:
        >>> e = irradiance_sh(torch.full((1, 1, 8, 16), 2.0))   # L = 2: E = 2 everywhere
        >>> round(float(sh_eval(e, torch.randn(1, 1, 1, 3))), 5)
        2.0
    """
    order = check_order(order)
    check_choice(window, WINDOWS, "window")  # type: ignore[arg-type]
    c = sh_project(equi, order)
    return c * _band_factors(order, window, c.device, c.dtype)


def diffuse_irradiance(equi: Tensor, normals: Tensor, order: int = 2, window: str | None = None,
                       method: str = "sh") -> Tensor:
    r"""Outgoing radiance of a white Lambertian surface, :math:`E(n) = \frac1\pi \int L \max(0, n \cdot \omega)`.

    See the module docstring for the two methods, the window and the input rules.

    Args:
        equi: ``(B, C, H, 2H)`` finite environment map.
        normals: ``(B, h, w, 3)`` normals of any length (a batch of 1 on either side broadcasts).
        order: SH order of ``method="sh"`` (an int ``>= 0``).
        window: ``None``, ``"hanning"`` or ``"lanczos"`` (``method="sh"`` only).
        method: ``"sh"`` or ``"exact"``.

    Returns:
        ``(B, C, h, w)`` in the dtype of ``equi`` (half types computed in float32).

    Raises:
        NonFiniteError: the map holds NaN or inf texels.
        ValueError: bad shapes, order, window or method (the message names what was expected).

    Example:
        >>> n = torch.tensor([[[[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]]])
        >>> sky = torch.cat([torch.ones(1, 1, 4, 16), torch.zeros(1, 1, 4, 16)], 2)  # upper hemisphere 1
        >>> diffuse_irradiance(sky, n, method="exact").round(decimals=5)   # E = (1 + n_y) / 2
        tensor([[[[1.0000, 0.5000, 0.0000]]]])
    """
    order = check_order(order)
    check_choice(window, WINDOWS, "window")  # type: ignore[arg-type]
    check_choice(method, METHODS, "method")
    equi = check_equirect(equi)
    check_dirs(normals, equi.shape[0], equi.device, "normals")
    if method == "sh":
        return sh_eval(irradiance_sh(equi, order, window), normals).to(equi.dtype)
    if window is not None:
        raise ValueError(f"window applies to method='sh' only, got window={window!r} with method='exact'")
    return _exact(equi, normals)


class DiffuseIrradiance(nn.Module):
    """Module form of :func:`diffuse_irradiance` (holds only its settings: safe to share across threads).

    Example:
        >>> layer = DiffuseIrradiance(order=2)
        >>> layer(torch.ones(2, 3, 16, 32), torch.randn(2, 4, 5, 3)).shape
        torch.Size([2, 3, 4, 5])
    """

    def __init__(self, order: int = 2, window: str | None = None, method: str = "sh") -> None:
        super().__init__()
        self.order = check_order(order)
        self.window = check_choice(window, WINDOWS, "window")  # type: ignore[arg-type]
        self.method = check_choice(method, METHODS, "method")
        if method == "exact" and window is not None:
            raise ValueError(f"window applies to method='sh' only, got window={window!r} with method='exact'")

    def forward(self, equi: Tensor, normals: Tensor) -> Tensor:
        return diffuse_irradiance(equi, normals, self.order, self.window, self.method)

    def extra_repr(self) -> str:
        return f"order={self.order}, window={self.window!r}, method={self.method!r}"


# ---------------------------------------------------------------------------------------------- exact method


@constant_cache(maxsize=16)
def _texel_tables(height: int, device: torch.device) -> tuple[Tensor, ...]:
    """Per texel (float64, flattened row-major): centre, bounding radius as ``sin``, ``integral w dw``, edges."""
    w = 2 * height
    f64 = torch.float64
    th = torch.arange(height + 1, dtype=f64) * (math.pi / height)
    ph = torch.arange(w + 1, dtype=f64) * (2.0 * math.pi / w)
    th0, th1 = th[:-1].view(-1, 1).expand(height, w), th[1:].view(-1, 1).expand(height, w)
    ph0, ph1 = ph[:-1].view(1, -1).expand(height, w), ph[1:].view(1, -1).expand(height, w)
    centre = equirect_dirs(height, dtype=f64)
    # Bounding cap about the centre: half the row height plus half the widest latitude arc (>= every chord).
    smax = torch.where((th0 < math.pi / 2) & (th1 > math.pi / 2), torch.ones_like(th0),
                       torch.maximum(torch.sin(th0), torch.sin(th1)))
    radius = (math.pi / height) / 2 + smax * (math.pi / w)
    sin_r = torch.where(radius < math.pi / 2, torch.sin(radius), torch.full_like(radius, 2.0))  # 2: never uncrossed
    s2 = (th1 - th0) / 2 - (torch.sin(2 * th1) - torch.sin(2 * th0)) / 4  # integral of sin^2
    scs = (torch.sin(th1) ** 2 - torch.sin(th0) ** 2) / 2  # integral of sin cos
    moment = torch.stack([(torch.sin(ph1) - torch.sin(ph0)) * s2, (ph1 - ph0) * scs,
                          (torch.cos(ph0) - torch.cos(ph1)) * s2], -1)
    tabs = (centre.reshape(-1, 3), sin_r.reshape(-1), moment.reshape(-1, 3),
            th0.reshape(-1), th1.reshape(-1), ph0.reshape(-1))
    return tuple(t.contiguous().to(device) for t in tabs)


@constant_cache(maxsize=4)
def _gauss(n: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre nodes and weights on ``[0, 1]`` (float64)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (torch.tensor((x + 1) / 2, device=device), torch.tensor(w / 2, device=device))


def _atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2`` of float64 ``y, x``; in an ONNX graph a float32 one refined by a Newton step in float64.

    onnxruntime has no float64 ``Atan`` (nor ``Acos``). The step ``t += (y cos t - x sin t) / (x cos t + y sin t)``
    turns an error ``e`` into ``tan(e) - e ~ e^3 / 3``: float64 rounding from float32's ``1e-7``. The exported
    atan2 is ``Atan(y / x)`` with corrections: ``x = -0`` is given as ``+0`` (``y / -0`` has the wrong sign), and
    the origin, where ``0 / 0`` is NaN, gives 0 (callers' values there do not matter: see the breakpoints).
    """
    if not torch.onnx.is_in_onnx_export():
        return torch.atan2(y, x)
    origin = (x == 0) & (y == 0)
    xs = torch.where(x == 0, torch.where(origin, 1.0, 0.0), x)  # +0 for either zero; 1 at the origin
    t = torch.atan2(y.float(), xs.float()).to(y.dtype)
    c, s = torch.cos(t), torch.sin(t)
    den = x * c + y * s  # |(x, y)| cos(error) > 0 but at the origin
    return torch.where(den > 0, t + (y * c - x * s) / torch.where(den > 0, den, 1.0), t)


def _acos(u: Tensor) -> Tensor:
    """``acos`` of float64 ``u`` in ``[-1, 1]``, as ``atan2(sqrt((1 - u)(1 + u)), u)`` in an ONNX graph."""
    if not torch.onnx.is_in_onnx_export():
        return torch.acos(u)
    return _atan2(torch.sqrt((1 - u) * (1 + u)), u)


def _crossed_integrals(n: Tensor, th0: Tensor, th1: Tensor, ph0: Tensor, dphi: float, nodes: int) -> Tensor:
    """``integral_texel max(0, n . w) dw`` for pairs of unit normals ``n (k, 3)`` and texels (``(k,)`` edges)."""
    nx, ny, nz = n.unbind(-1)
    r2 = nx * nx + nz * nz
    off = r2 > 0
    rho = torch.where(off, torch.sqrt(torch.where(off, r2, 1.0)), 0.0)  # no inf gradient from sqrt(0)
    # Longitude of n; on the axis any value (b = 0 there). Double-where: no NaN gradient from atan2(0, 0).
    phin = torch.where(off, _atan2(torch.where(off, nz, 1.0), torch.where(off, nx, 1.0)), 0.0)
    # Breakpoints in colatitude (no gradient: the integral does not depend on where the range is split).
    with torch.no_grad():
        delta = _atan2(rho, ny.abs())  # the horizon touches colatitudes pi/2 -+ delta
        sgn = torch.where(ny >= 0, 1.0, -1.0)
        cuts = [math.pi / 2 - delta, math.pi / 2 + delta]
        for edge in (ph0, ph0 + dphi):  # where the horizon crosses the texel's meridian edges
            q = nx * torch.cos(edge) + nz * torch.sin(edge)
            cuts.append(_atan2(ny.abs(), -q * sgn))
        inner = torch.sort(torch.stack([torch.minimum(torch.maximum(c, th0), th1) for c in cuts], -1), -1).values
        pts = torch.cat([th0[:, None], inner, th1[:, None]], -1)  # (k, 6)
    a, b = pts[:, :-1, None], pts[:, 1:, None]  # (k, 5, 1) pieces
    s, ws = _gauss(nodes, n.device)
    # theta = a + (b - a)(1 - cos(pi s)) / 2: smooth at both ends, where the integrand goes as a power 3/2.
    theta = a + (b - a) * (1 - torch.cos(math.pi * s)) / 2
    dtheta = (b - a) * (math.pi / 2) * torch.sin(math.pi * s) * ws  # (k, 5, G)
    st, ct = torch.sin(theta), torch.cos(theta)
    aa = ny[:, None, None] * ct  # n . w = aa + bb cos(phi - phin) along the latitude circle
    bb = rho[:, None, None] * st
    pos = bb > aa.abs()
    ratio = torch.where(pos, -aa / torch.where(pos, bb, 1.0), 0.0)
    # Positive for |psi| < half. Detached: the integrand vanishes at +-half, so moving them changes nothing to
    # first order (Leibniz), and acos' infinite slope at +-1 stays out of the backward pass.
    half = torch.where(pos, _acos(ratio), (aa > 0).to(aa.dtype) * math.pi).detach()
    # The texel's longitudes relative to n's, starting in [-pi, pi): its range meets [-half, half] and the next
    # turn [2pi - half, 2pi + half] (the range is at most pi wide).
    s0 = torch.remainder(ph0 - phin + math.pi, 2 * math.pi)[:, None, None] - math.pi
    s1 = s0 + dphi

    def piece(lo: Tensor, hi: Tensor) -> Tensor:
        return torch.where(hi > lo, aa * (hi - lo) + bb * (torch.sin(hi) - torch.sin(lo)), 0.0)

    def clip(lo: Tensor, hi: Tensor) -> Tensor:
        # max(s0, lo), min(s1, hi) with ties resolved to the texel's edges, which carry the gradient (maximum
        # would halve it at a tie, e.g. a wholly lit circle, half = pi, with a texel edge at psi = -pi).
        return piece(torch.where(s0 >= lo, s0, lo), torch.where(s1 <= hi, s1, hi))

    phi_int = clip(-half, half) + clip(2 * math.pi - half, 2 * math.pi + half)
    return (phi_int * st * dtheta).sum((-1, -2))


@constant_cache(maxsize=16)
def _crossed_bound(height: int) -> int:
    """The most texels that :func:`_exact_weights` can find crossed by the horizon of one unit normal.

    A graph has no data-dependent shapes, so it integrates a fixed number of texels per normal: this bound.
    Every unit normal ``n`` lies within ``delta`` (an angle) of a normal ``g`` of a grid over
    ``colatitude in [0, pi/2] x longitude in [0, pi / W]``, which the map's mirror symmetries (north-south,
    about a meridian through texel centres) and its turns by one texel extend to the sphere; then
    ``|n . c - g . c| <= |n - g| <= delta`` for every texel centre ``c``, so each texel crossed for ``n``
    (``|n . c| <= sin_r``) passes ``|g . c| <= sin_r + delta`` for ``g``. The grid's largest such count bounds
    every normal's, within about 20% of the largest count found for random normals.
    """
    w = 2 * height
    centre, sin_r, *_ = _texel_tables(height, torch.device("cpu"))
    centre, sin_r = centre.detach().numpy(), sin_r.detach().numpy()
    step = min(math.pi / (2 * height), 1.0) / 2  # half the smallest bounding radius: a tight bound
    n_col, n_lon = math.ceil((math.pi / 2) / step), math.ceil((math.pi / w) / step)
    col = (np.arange(n_col) + 0.5) * (math.pi / 2 / n_col)
    lon = (np.arange(n_lon) + 0.5) * (math.pi / w / n_lon)
    delta = (math.pi / 2 / n_col) / 2 + (math.pi / w / n_lon) / 2 + 1e-9  # + rounding of the dot products
    col, lon = (a.reshape(-1) for a in np.meshgrid(col, lon, indexing="ij"))
    grid = np.stack([np.sin(col) * np.cos(lon), np.cos(col), np.sin(col) * np.sin(lon)], -1)
    most = 0
    for lo in range(0, len(grid), 256):  # bounded memory: 256 normals x T texels at a time
        most = max(most, int((np.abs(grid[lo:lo + 256] @ centre.T) <= sin_r + delta).sum(1).max()))
    return min(most, height * w)


def _exact_weights(n: Tensor, height: int) -> Tensor:
    """``(p, T)``: ``integral_texel max(0, n . w) dw`` of unit float64 normals ``(p, 3)`` for every texel."""
    centre, sin_r, moment, th0, th1, ph0 = _texel_tables(height, n.device)
    cos_c = n @ centre.T  # (p, T)
    wts = torch.where(cos_c > sin_r, n @ moment.T, 0.0)  # wholly above the horizon: n . integral w
    crossed = cos_c.abs() <= sin_r
    dphi, nodes = math.pi / height, _gauss_nodes(height)
    if capturing_graph():
        # No nonzero in a graph (its size depends on the data): integrate the k texels of each normal nearest
        # to crossing, which hold all its crossed ones (k bounds their count), and keep the crossed ones.
        k = _crossed_bound(height)
        t = torch.topk(sin_r - cos_c.abs(), k, dim=1).indices  # (p, k)
        vals = _crossed_integrals(n.unsqueeze(1).expand(-1, k, -1).reshape(-1, 3), th0[t].reshape(-1),
                                  th1[t].reshape(-1), ph0[t].reshape(-1), dphi, nodes)
        return torch.where(crossed, torch.zeros_like(wts).scatter(1, t, vals.view(-1, k)), wts)
    i, t = crossed.nonzero(as_tuple=True)
    if i.numel():
        vals = _crossed_integrals(n[i], th0[t], th1[t], ph0[t], dphi, nodes)
        wts = wts.index_put((i, t), vals)
    return wts


_EXACT_CHUNK_BYTES = 1 << 28  # working set of one chunk of normals in method="exact"


def _exact_pair_bytes(height: int) -> int:
    """Bytes per texel-normal pair in :func:`_exact_weights`: its float64 ``(p, T)`` tables, and for the pairs
    the horizon crosses (about ``2.7 / H`` of them, all below 4 rows) about 28 float64 temporaries per piece and
    Gauss node (5 pieces). Measured peaks: within 1.5x of the estimate."""
    crossed = min(1.0, 3.0 / height)
    return int(64 + crossed * 5 * _gauss_nodes(height) * 8 * 28)


def _exact(equi: Tensor, normals: Tensor) -> Tensor:
    b, c, h, w = equi.shape
    h = int(h)  # the tables are made for one height (the legacy ONNX exporter traces sizes as tensors)
    bn, hn, wn, _ = normals.shape
    texels, pixels = h * w, bn * hn * wn
    if texels * pixels > _EXACT_PAIR_LIMIT:
        raise ValueError(f"method='exact' sums every texel for every normal: {texels} texels x {pixels} normals "
                         f"is more than {_EXACT_PAIR_LIMIT}; use method='sh' or a smaller map")
    check_finite(equi, "equirect map", "irradiance filters the whole sphere")
    (x, y, z), _ = unit_planes(normals.to(torch.float64))
    n = torch.stack([x, y, z], -1).reshape(bn, hn * wn, 3)
    lmap = equi.to(torch.float64).reshape(b, c, texels) / math.pi
    # Chunks of normals: the pair tables of the crossed texels stay bounded.
    pair = _exact_pair_bytes(h)
    step = hn * wn if capturing_graph() else max(1, _EXACT_CHUNK_BYTES // (pair * texels * max(1, bn)))
    check_memory(min(step, hn * wn) * max(1, bn) * texels * pair + (b * c * texels + 2 * max(b, bn) * c * hn * wn) * 8,
                 f"the exact irradiance of a {tuple(equi.shape)} map at {pixels} normals", equi.device)
    outs = []
    for lo in range(0, hn * wn, step):
        chunk = n[:, lo:lo + step]
        wts = _exact_weights(chunk.reshape(-1, 3), h).reshape(bn, chunk.shape[1], texels)
        outs.append(torch.matmul(lmap, wts.transpose(1, 2)))  # (B, C, p)
    out = torch.cat(outs, -1) if outs else lmap.new_zeros(max(b, bn) if 0 not in (b, bn) else 0, c, 0)
    return out.reshape(out.shape[0], c, hn, wn).to(equi.dtype)
