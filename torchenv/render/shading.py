r"""Deferred shading of mirror-like surfaces from a G-buffer and an environment map.

Per pixel, with the view ray ``V`` (unit, from the eye) and the unit normal ``N`` of the G-buffer:

.. math::

    R = V - 2 (V \cdot N) N, \qquad
    L = \mathrm{mask}\; \big[F\, E(R) + (1 - F)\, c_\mathrm{base}\big] + (1 - \mathrm{mask})\; E(V),

where ``E`` is the environment looked up along a direction (a radial map through
:func:`~torchenv.core.sampling.radial_sample` or a cube map through :func:`~torchenv.core.sampling.cube_sample`) and
``F`` is 1 (a perfect mirror) or Schlick's Fresnel term ``F = F_0 + (1 - F_0) (1 - |V \cdot N|)^5``.
The background ``E(V)`` is read at level 0. ``R`` does not change when ``N`` flips, so back-facing normals
shade like front-facing ones.

Level of detail of the ``E(R)`` lookup (``lod``):

* ``"none"``: bilinear at level 0;
* ``"bias"``: the constant level ``bias`` (trilinear);
* ``"pixel"``: per pixel, from the angle between the reflection directions of neighbouring pixels
  (:func:`torchenv.core.lod.pixel_lod`, ``mode="arc"``), plus ``bias``;
* ``"object"``: one level per image/object, :class:`torchenv.core.lod.ObjectMipLevel` over the mask, plus ``bias``.

Neighbours outside the mask never enter the per-pixel differences, so silhouettes are not blurred; edges *inside*
the object (facets of a flat-shaded mesh, occlusion edges) are: there ``R`` jumps. That is the deferred-shading
artefact the per-object level avoids.

``lookup="orange-book"`` is the textbook equirect lookup of the OpenGL Shading Language book (the "Orange
Book", Rost and Kessenich, 3Dlabs' ``envmap.frag``), see :func:`orange_book_coords`, with the hardware's
derivative-based level of detail for ``lod="pixel"`` (:func:`derivative_lod`).

**PBR** (image-based, split sum): with material buffers ``albedo``, ``roughness``, ``metallic``, :func:`shade` /
:class:`DeferredShading` give ``albedo (1 - metallic) E(N) + P_roughness(R) (F0 A + B)``,
``F0 = lerp(0.04, albedo, metallic)``, from an :class:`ImageLighting` (SH irradiance, GGX prefiltered specular
levels, split-sum table) made once per environment (:meth:`ShadingEnvironment.lighting`); see :func:`shade`.
The BRDF is :mod:`torchenv.light.microfacet`'s (GGX, height-correlated Smith by default, Schlick's Fresnel);
``multiscatter=True`` adds Fdez-Aguera's (2019) multiple-scattering lobe, so that ``F0 = 1`` reflects all the
light at every roughness.
``specular="importance"`` replaces the prefiltered specular by ``samples`` GGX samples per pixel read from the
pole-aware pyramid (filtered importance sampling, :mod:`torchenv.light.importance`): slower, closer to the
integral, deterministic (a fixed pattern) and exportable (:class:`ShadeImportance`).
Without material buffers: the mirror above.

Bad input: normals that are not unit are normalised; zero or non-finite normals give ``N = 0``, so ``R = V``
and ``F = 1``: the pixel shows the environment behind it (as if the surface were not there), never NaN.
Zero or non-finite view rays look up the +Y pole (see :mod:`torchenv.core.geometry`). G-buffer parts whose sizes
disagree raise :class:`ValueError` naming the shapes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchenv._runtime import capturing_graph, outside_trace
from torchenv.core._checks import (
    check_choice,
    check_cube,
    check_equirect,
    check_float,
    check_number,
    check_size,
    compute_dtype,
)
from torchenv.core.geometry import components, normalize, uv_to_dir
from torchenv.core.lod import MIN_LOD, ObjectMipLevel, pixel_lod
from torchenv.core.sampling import PreparedTexture, _as_levels, cube_sample, prepare_texture, radial_sample
from torchenv.light.brdf import brdf_lut
from torchenv.light.importance import DEFAULT_SAMPLES, importance_specular
from torchenv.light.irradiance import irradiance_sh
from torchenv.light.microfacet import check_masking, multiple_scattering
from torchenv.light.sh import sh_eval
from torchenv.light.specular import (
    DEFAULT_ROUGHNESS,
    PrefilteredSpecular,
    check_unit_range,
    specular_prefilter,
    specular_sample,
)

__all__ = [
    "SOURCES",
    "LODS",
    "LOOKUPS",
    "reflect",
    "schlick_fresnel",
    "orange_book_coords",
    "orange_book_uv",
    "orange_book_dir",
    "derivative_lod",
    "env_tex_height",
    "reflection_lod",
    "shade",
    "ShadingEnvironment",
    "DeferredShading",
    "ShadePyramid",
    "ImageLighting",
    "image_lighting",
    "ShadePbr",
    "ShadeImportance",
    "SPECULAR",
    "DIELECTRIC_F0",
]

SOURCES = ("radial", "cube")
LODS = ("none", "bias", "pixel", "object")
LOOKUPS = ("ours", "orange-book")
SPECULAR = ("split-sum", "importance")  # how PBR shading integrates the specular lobe

Pyramid = Tensor | list[Tensor] | tuple[Tensor, ...]
DIELECTRIC_F0 = 0.04  # reflectance at normal incidence of dielectrics (metallic = 0)


# --------------------------------------------------------------------------------------------- pieces


def _check_material(bias: object, f0: object, base_color: object) -> tuple[float, float, tuple[float, ...] | None]:
    """Finite shading parameters, checked once where they come in (NaN ones would give NaN images)."""
    bias = check_number(bias, "bias")
    f0 = check_number(f0, "f0", 0.0, 1.0)
    if base_color is not None:
        values = base_color.detach().cpu().reshape(-1).tolist() if isinstance(base_color, Tensor) else base_color
        try:
            base_color = tuple(check_number(c, f"base_color[{i}]") for i, c in enumerate(values))
        except TypeError:
            raise TypeError(f"base_color must be a sequence of numbers, got {base_color!r}") from None
    return bias, f0, base_color


def _as_rays(rays: object, normal: Tensor) -> Tensor:
    """``rays`` as a tensor: a ``(B, h, w, 3)`` tensor as given, or the rays of a
    :class:`~torchenv.render.raster.Camera`."""
    if isinstance(rays, Tensor):
        return rays
    from torchenv.render.raster import Camera

    if not isinstance(rays, Camera):
        raise TypeError("rays must be a (B, h, w, 3) tensor or a torchenv.render.raster.Camera, "
                        f"got {type(rays).__name__}")
    return rays.rays(normal.shape[-2], normal.shape[-1]).to(normal.device)


def reflect(v: Tensor, n: Tensor) -> Tensor:
    r"""Mirror reflection ``R = V - 2 (V . N) N`` of directions ``v`` about normals ``n`` (both ``(..., 3)``).

    Like GLSL's ``reflect``: ``n`` should be unit; ``|R| = |V|`` then.

    Example:
        >>> reflect(torch.tensor([[1.0, -1.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
        tensor([[1., 1., 0.]])
    """
    return v - 2 * (v * n).sum(-1, keepdim=True) * n


def schlick_fresnel(cos_theta: Tensor, f0: float | Tensor = 0.04) -> Tensor:
    r"""Schlick's approximation ``F = F_0 + (1 - F_0) (1 - cos theta)^5`` (``cos_theta`` clamped to ``[0, 1]``).

    Example:
        >>> schlick_fresnel(torch.tensor([1.0, 0.0]), 0.04)
        tensor([0.0400, 1.0000])
    """
    c = 1 - cos_theta.clamp(0, 1)
    c2 = c * c
    return f0 + (1 - f0) * (c2 * c2 * c)


def orange_book_coords(r: Tensor) -> Tensor:
    r"""Texture coordinates ``(..., 2)`` ``(s, t)`` of the Orange Book's equirect lookup along ``r (..., 3)``.

    The fragment shader of the OpenGL Shading Language book (``envmap.frag``, 3Dlabs), verbatim::

        index.y = dot(normalize(reflectDir), Yunitvec);
        reflectDir.y = 0.0;
        index.x = dot(normalize(reflectDir), Xunitvec) * 0.5;
        if (reflectDir.z >= 0.0)
            index = (index + 1.0) * 0.5;
        else {
            index.t = (index.t + 1.0) * 0.5;
            index.s = (-index.s) * 0.5 + 1.0;
        }
        envColor = vec3(texture2D(EnvMap, index));   // implicit derivatives pick the mip level

    i.e. with ``\hat r = r / |r|`` and ``\hat x = r_x / \sqrt{r_x^2 + r_z^2}``:

    .. math::

        t = (\hat r_y + 1) / 2, \qquad
        s = \begin{cases} 1/2 + \hat x / 4 & r_z \ge 0 \quad (s \in [1/4, 3/4]) \\
                          1 - \hat x / 4 & r_z < 0 \quad (s \in [3/4, 5/4], \text{wrapped}) \end{cases}

    Its two flaws, kept on purpose: ``t`` is linear in ``y = \cos(\text{colatitude})`` and ``s`` in
    ``\cos(\text{azimuth})``, so the map is squashed toward the poles and toward the ``+-X`` meridians (exact
    only on the axes; up to ~100 texels off on a 2048 x 1024 map); and ``s`` jumps from 1/4 to 5/4 across
    the ``-X`` half-plane (``z = 0, x < 0``), which the hardware's derivative-based mip selection sees as a
    footprint of the whole texture: a seam line of the coarsest level (:func:`derivative_lod`).

    At the poles GLSL's ``normalize(vec3(0))`` is undefined; here ``\hat x = 1`` there.
    """
    x, y, z = components(r)
    n = torch.sqrt(x * x + y * y + z * z)
    rxz = torch.sqrt(x * x + z * z)
    ok = rxz > 0
    yh = torch.where(n > 0, y / torch.where(n > 0, n, torch.ones_like(n)), torch.ones_like(n))
    xh = torch.where(ok, x / torch.where(ok, rxz, torch.ones_like(rxz)), torch.ones_like(rxz))
    s = torch.where(z >= 0, 0.5 + 0.25 * xh, 1.0 - 0.25 * xh)
    return torch.stack([s, 0.5 * (yh + 1)], -1)


def orange_book_uv(st: Tensor) -> Tensor:
    r"""Our equirect ``(u, v)`` of the Orange Book's ``(s, t)``: ``u = (3/4 - s) \bmod 1``, ``v = 1 - t``.

    The change of layout that makes the book's formula agree with :func:`torchenv.core.geometry.dir_to_uv` wherever
    the book is exact (the six axis directions and, in ``v``, the equator), so that both read the same map.
    """
    u = 0.75 - st[..., 0]
    return torch.stack([u - torch.floor(u), 1 - st[..., 1]], -1)


def orange_book_dir(r: Tensor) -> Tensor:
    """Directions whose exact lookup reads the texel the Orange Book reads for ``r`` (for the samplers)."""
    return uv_to_dir(orange_book_uv(orange_book_coords(r)))


def _forward_diff(p: Tensor, dim: int) -> Tensor:
    """Screen derivative along ``dim`` of ``(B, h, w, k)``: ``p[i + 1] - p[i]`` (backward at the last pixel)."""
    n = p.shape[dim]
    if n == 1:
        return torch.zeros_like(p)
    d = p.narrow(dim, 1, n - 1) - p.narrow(dim, 0, n - 1)
    return torch.cat([d, d.narrow(dim, n - 2, 1)], dim)


def derivative_lod(st: Tensor, width: int, height: int) -> Tensor:
    r"""The hardware's implicit level of detail of texture coordinates ``st (B, h, w, 2)`` (OpenGL 4.6, 8.14.1).

    .. math::

        \lambda = \log_2 \max\Big(\big\|(W \partial_x s, H \partial_x t)\big\|,
        \big\|(W \partial_y s, H \partial_y t)\big\|\Big)

    with forward differences to the next pixel. ``s`` is not wrapped before differencing, as on a GPU: where it
    jumps by 1 the footprint is the whole map, and the pixel before the jump reads the coarsest level. (GPUs
    difference within 2x2 quads, so their seam line is two pixels wide where the jump falls inside a quad and
    missing where it falls between two; the one-pixel line here is the same artefact without that lottery.)

    Returns:
        ``(B, h, w)`` levels, at least :data:`torchenv.core.lod.MIN_LOD` (-16: where the coordinates do not change).

    Example:
        >>> st = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="xy"), -1) / 64
        >>> derivative_lod(st[None], 128, 64)[0, 0]
        tensor([1., 1., 1., 1.])
    """
    scale = torch.tensor([float(width), float(height)], dtype=st.dtype, device=st.device)
    dx = _forward_diff(st, 2) * scale
    dy = _forward_diff(st, 1) * scale
    rho2 = torch.maximum((dx * dx).sum(-1), (dy * dy).sum(-1))
    return 0.5 * torch.log2(rho2.clamp_min(2.0 ** (2 * MIN_LOD)))


def _shift(x: Tensor, dim: int, step: int, fill) -> Tensor:
    """``x`` moved by ``step`` (+-1) along ``dim``: ``out[i] = x[i - step]``, ``fill`` where nothing comes."""
    n = x.shape[dim]
    edge = x.narrow(dim, 0, 1)
    # zeros_like for 0 and False: the jit tracer (the legacy ONNX exporter) fails on full_like with a bool fill.
    pad = torch.zeros_like(edge) if fill == 0 else torch.full_like(edge, fill)
    if n == 1:
        return pad
    if step > 0:
        return torch.cat([pad, x.narrow(dim, 0, n - 1)], dim)
    return torch.cat([x.narrow(dim, 1, n - 1), pad], dim)


def _fill_outside(r: Tensor, inside: Tensor) -> Tensor:
    """Give pixels outside the mask the ``r`` of an inside 4-neighbour (if any), so differences stop there."""
    out, have = r, inside
    for dim, step in ((2, 1), (2, -1), (1, 1), (1, -1)):
        take = ~have & _shift(inside, dim, step, False)
        out = torch.where(take.unsqueeze(-1), _shift(r, dim, step, 0.0), out)
        have = have | take
    return out


def env_tex_height(levels: Sequence[Tensor], source: str) -> float:
    r"""Height ``H`` of the equirect map whose texels subtend the angle of level 0's: ``\pi / H`` rad per texel.

    For a radial map it is its height; for a cube map of face size ``S``, ``\pi S / 2`` (a face-centre texel
    subtends ``2 / S`` rad, which is what the GPU's face-coordinate derivatives measure).
    """
    s = int(levels[0].shape[-1] if source == "cube" else levels[0].shape[-2])  # a number, even while traced
    return math.pi * s / 2 if source == "cube" else float(s)


# --------------------------------------------------------------------------------------------- checks


def _gbuffer(normal: Tensor, mask: Tensor, rays: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Checked ``(n (B, h, w, 3) unit or 0, mask (B, h, w) in [0, 1], v (B, h, w, 3) unit or 0)``."""
    check_float(normal, "normal")
    check_float(rays, "rays")
    if not isinstance(mask, Tensor) or not (mask.is_floating_point() or mask.dtype == torch.bool):
        raise TypeError(f"mask must be a floating or bool tensor, got {getattr(mask, 'dtype', type(mask).__name__)}")
    if normal.dim() != 4 or normal.shape[1] != 3:
        raise ValueError(f"normal must be (B, 3, h, w), got shape {tuple(normal.shape)}")
    b, _, h, w = normal.shape
    if mask.dim() == 3:
        mask = mask.unsqueeze(1)
    if mask.dim() != 4 or mask.shape[1] != 1 or mask.shape[0] not in (1, b) or tuple(mask.shape[2:]) != (h, w):
        raise ValueError(f"mask must be (B, 1, h, w) = ({b}, 1, {h}, {w}) like the normals "
                         f"{tuple(normal.shape)}, got {tuple(mask.shape)}")
    if rays.dim() != 4 or rays.shape[-1] != 3 or rays.shape[0] not in (1, b) or tuple(rays.shape[1:3]) != (h, w):
        raise ValueError(f"rays must be (B, h, w, 3) = ({b}, {h}, {w}, 3) like the normals "
                         f"{tuple(normal.shape)}, got {tuple(rays.shape)}")
    if normal.device != rays.device or normal.device != mask.device:
        raise ValueError(f"normal, mask and rays must be on one device, got {normal.device}, {mask.device}, "
                         f"{rays.device}")
    dt = compute_dtype(normal)
    n, _ = normalize(normal.to(dt).permute(0, 2, 3, 1))
    v, _ = normalize(rays.to(dt).expand(b, -1, -1, -1))
    m = mask.to(dt)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m)).clamp(0, 1)[:, 0].expand(b, -1, -1)
    return n, m, v


def _lookup(tex: list[Tensor] | PreparedTexture, source: str, dirs: Tensor, mode: str, lod) -> Tensor:
    """Sample ``tex`` (levels, or their prepared texture) along ``dirs (B, h, w, 3)``; a single map (batch 1)
    serves every view."""
    fn = cube_sample if source == "cube" else radial_sample
    b, h, w, _ = dirs.shape
    levels = tex.levels if isinstance(tex, PreparedTexture) else tex
    if levels[0].shape[0] == 1 and b > 1:
        # Stack the views as rows of one image: the samplers broadcast directions, not textures.
        if isinstance(lod, Tensor):
            lod = (lod.reshape(-1, 1, 1) if lod.dim() <= 1 else lod).expand(b, h, w).reshape(1, b * h, w)
        out = fn(tex, dirs.reshape(1, b * h, w, 3), mode, lod)
        return out.view(out.shape[1], b, h, w).transpose(0, 1)
    return fn(tex, dirs, mode, lod)


# --------------------------------------------------------------------------------------------- shading


def reflection_lod(
    normal: Tensor,
    mask: Tensor,
    rays: Tensor,
    tex_height: float,
    lod: str = "pixel",
    bias: float = 0.0,
    lookup: str = "ours",
) -> Tensor | float | None:
    """The level of detail :func:`shade` uses for the reflection lookup (bias included, not yet clamped).

    Args:
        normal, mask, rays: the G-buffer, as in :func:`shade`.
        tex_height: the level-0 texel size as an equirect height (:func:`env_tex_height`).
        lod, bias, lookup: as in :func:`shade`.

    Returns:
        ``None`` for ``"none"``, the float ``bias`` for ``"bias"``, a ``(B, h, w)`` tensor for ``"pixel"``
        (``MIN_LOD + bias`` = ``-16 + bias`` where nothing changes: level 0 after clamping) and ``(B,)`` for
        ``"object"``.
    """
    check_choice(lod, LODS, "lod")
    check_choice(lookup, LOOKUPS, "lookup")
    n, m, v = _gbuffer(normal, mask, rays)
    return _level(reflect(v, n), m > 0.5, tex_height, lod, float(bias), lookup)


def _level(r: Tensor, inside: Tensor, tex_height: float, lod: str, bias: float, lookup: str):
    if lod == "none":
        return None
    if lod == "bias":
        return bias
    height = max(1, int(round(tex_height)))
    if lod == "object":
        # One level per view: the object's footprint statistics, blind to edges inside it.
        return ObjectMipLevel(height, bias)(r.permute(0, 3, 1, 2), inside.unsqueeze(1).to(r.dtype))
    if lookup == "orange-book":
        # The GPU's helper lanes extrapolate the surface; the nearest inside pixel is the G-buffer's stand-in.
        return derivative_lod(orange_book_coords(_fill_outside(r, inside)), 2 * height, height) + bias
    # pixel_lod skips zero directions: differences across the silhouette do not count.
    return pixel_lod(torch.where(inside.unsqueeze(-1), r, torch.zeros_like(r)), height, bias=bias, mode="arc")


def shade(
    normal: Tensor,
    mask: Tensor,
    rays: Tensor,
    env: Pyramid | PreparedTexture,
    source: str = "radial",
    lod: str = "none",
    bias: float = 0.0,
    lookup: str = "ours",
    fresnel: bool = False,
    f0: float = 0.04,
    base_color: Sequence[float] | Tensor | None = None,
    background: bool = True,
    *,
    albedo: Tensor | float | None = None,
    roughness: Tensor | float | None = None,
    metallic: Tensor | float | None = None,
    lighting: ImageLighting | None = None,
    multiscatter: bool = False,
    masking: str | None = None,
    specular: str = "split-sum",
    samples: int = DEFAULT_SAMPLES,
) -> Tensor:
    r"""Deferred shading of a G-buffer with an environment map: a mirror, or PBR with material buffers.

    Without material buffers: the mirror of the module docstring (unchanged). With any of ``albedo``,
    ``roughness``, ``metallic``: image-based PBR (split sum, see :class:`ImageLighting`)::

        out = albedo (1 - metallic) E(N) + P_roughness(R) (F0 A + B),   F0 = lerp(0.04, albedo, metallic)

    with ``E`` the SH diffuse irradiance, ``P`` the GGX prefiltered specular and ``(A, B)`` the split-sum
    table at ``(|N . V|, roughness)`` (:func:`~torchenv.light.brdf.brdf_lut`: the GGX BRDF of
    :mod:`~torchenv.light.microfacet`); a missing buffer takes the mirror's value (albedo 1, roughness 0,
    metallic 1). Back-facing normals are flipped toward the eye (they shade like front-facing ones, as for the
    mirror); zero or non-finite normals show the environment behind them (``E(V)``), as for the mirror.

    With ``multiscatter=True`` the specular term is Fdez-Aguera's (2019) energy-compensated one
    (:func:`~torchenv.light.microfacet.multiple_scattering`)::

        specular = (F0 A + B) P_roughness(R) + F_ms (1 - A - B) E(N)
        F_ms = (F0 A + B) F_avg / (1 - (1 - A - B) F_avg),   F_avg = F0 + (1 - F0) / 21

    The light that single scattering loses (``1 - A - B``: 0.08 at r = 0.5 and 0.69 at r = 1, seen head-on) comes
    back as a diffuse-like lobe read from the same irradiance ``E`` as the diffuse term, so ``F0 = 1``
    under a constant map reflects all of it (the diffuse weight stays ``albedo (1 - metallic)``).

    Args:
        normal: ``(B, 3, h, w)`` world-space normals (normalised here; zero/non-finite ones give ``R = V``).
        mask: ``(B, 1, h, w)`` (or ``(B, h, w)``) coverage in ``[0, 1]`` (bool, or float: soft edges blend).
        rays: ``(B, h, w, 3)`` world-space view directions from the eye (e.g. ``Camera.rays(h, w)``); a batch
            of 1 broadcasts.
        env: the environment pyramid for ``source``, finest first: radial levels ``(1 or B, C, H, 2H)``
            (e.g. :func:`~torchenv.core.mip.pole_aware_pyramid`) or cube levels ``(1 or B, 6, C, S, S)``
            (:func:`~torchenv.core.mip.cube_mip_chain`); a single map is a one-level pyramid. A batch of 1 serves
            all ``B`` views. Or its :class:`~torchenv.core.sampling.PreparedTexture` (``kind="equirect"`` for
            ``source="radial"``, ``"cube"`` for ``"cube"``): then no frame pads or packs the pyramid again (as
            :class:`ShadingEnvironment` does for :class:`DeferredShading`), with the same image. Prepare it in
            the compute dtype of the normals; one of another dtype is converted (and packed) at every call.
        source: ``"radial"`` or ``"cube"``.
        lod: ``"none"``, ``"bias"``, ``"pixel"`` or ``"object"`` (module docstring).
        bias: mip bias in levels (``lod`` other than ``"none"``).
        lookup: ``"ours"`` or ``"orange-book"`` (radial only: :func:`orange_book_coords`; with ``lod="pixel"``
            its level is the hardware's :func:`derivative_lod`; pair it with
            :func:`~torchenv.core.mip.naive_pyramid`, the box mips ``glGenerateMipmap`` makes).
        fresnel: mix ``F E(R) + (1 - F) base_color`` with Schlick's ``F``; else a perfect mirror ``E(R)``.
        f0: reflectance at normal incidence for ``fresnel``.
        base_color: ``C`` values (default 0.5 grey) for ``fresnel``.
        background: look the background up along ``V`` (level 0); else 0 outside the mask.
        albedo: ``(B, C or 1, h, w)`` base colour in ``[0, 1]`` (or a number), a batch of 1 broadcasts.
        roughness: ``(B, 1, h, w)`` perceptual roughness in ``[0, 1]`` (or a number).
        metallic: ``(B, 1, h, w)`` in ``[0, 1]`` (or a number).
        lighting: the :class:`ImageLighting` of the environment (made once, e.g.
            :meth:`ShadingEnvironment.lighting`); ``None`` with material buffers: made here from ``env``'s level 0
            (an equirect map; differentiable with respect to it, costly per call). With materials, ``source``
            must be ``"radial"``, ``lod`` ``"none"``, ``lookup`` ``"ours"`` and ``fresnel`` off (the roughness
            selects the prefiltered level; Fresnel is in the split sum).
        multiscatter: add the multiple-scattering lobe (above), in either ``specular`` mode; material buffers
            only.
        masking: the masking-shadowing term of the split-sum table made here when ``lighting`` is ``None``
            (:data:`~torchenv.light.microfacet.MASKING`; default ``"smith"``, height-correlated). A given
            ``lighting`` carries its table: choose the term where it is made (:func:`image_lighting`,
            :meth:`ShadingEnvironment.lighting`); giving both is an error.
        specular: ``"split-sum"`` (the default: the prefiltered level of the roughness times ``F0 A + B``) or
            ``"importance"``: ``samples`` GGX visible-normal samples per pixel, each read from the pyramid ``env``
            (the pole-aware pyramid, or its prepared texture) at the level its density covers
            (:func:`~torchenv.light.importance.importance_specular`; slower, keeps the view-dependent shape of
            the lobe); the diffuse term is the split-sum's, and ``lighting`` is read for its irradiance only
            (``None``: the SH irradiance of ``env``'s level 0, made here).
        samples: ``N >= 1``, samples per pixel of ``specular="importance"`` (a fixed pattern: deterministic).

    Returns:
        ``(B, C, h, w)`` linear radiance in the compute dtype of the normals (float32 for half types).

    Raises:
        ValueError: material buffers of the wrong shape, or (eagerly) with values outside ``[0, 1]`` or NaN;
            in an exported graph, where values cannot be checked, NaN reads as 0 and the rest is clamped.
            ``multiscatter`` or ``masking`` without material buffers, ``masking`` with a ``lighting``, or an
            unknown ``masking``.

    Example:
        >>> from torchenv.core.mip import pole_aware_pyramid
        >>> env = pole_aware_pyramid(torch.rand(1, 3, 16, 32))
        >>> n = torch.nn.functional.normalize(torch.randn(2, 3, 8, 8), dim=1)
        >>> shade(n, torch.ones(2, 1, 8, 8), torch.randn(2, 8, 8, 3), env, lod="pixel").shape
        torch.Size([2, 3, 8, 8])
    """
    check_choice(source, SOURCES, "source")
    check_choice(lod, LODS, "lod")
    check_choice(lookup, LOOKUPS, "lookup")
    if lookup == "orange-book" and source != "radial":
        raise ValueError("lookup='orange-book' is an equirect lookup: it needs source='radial', got 'cube'")
    bias, f0, base_color = _check_material(bias, f0, base_color)
    if masking is not None:
        check_masking(masking)
    check_choice(specular, SPECULAR, "specular")
    samples = check_size(samples, "samples")
    if albedo is not None or roughness is not None or metallic is not None:
        if masking is not None and lighting is not None:
            raise ValueError("masking chooses the split-sum table of the lighting made here; a given lighting has "
                             "its own: pass masking to image_lighting / ShadingEnvironment.lighting instead")
        return _shade_pbr(normal, mask, rays, env, source, lod, lookup, fresnel, base_color, background,
                          albedo, roughness, metallic, lighting, bool(multiscatter), masking or "smith", specular,
                          samples)
    if lighting is not None or multiscatter or masking is not None:
        raise ValueError("lighting, multiscatter and masking are used with material buffers (albedo, roughness, "
                         "metallic); none was given")
    if specular != "split-sum":
        raise ValueError(f"specular={specular!r} shades material buffers (albedo, roughness, metallic); none was given")
    kind = "cube" if source == "cube" else "equirect"
    if isinstance(env, PreparedTexture):
        if env.kind != kind:
            raise ValueError(f"source={source!r} reads a prepared {kind!r} texture, got a {env.kind!r} one")
        levels = list(env.levels)
    else:
        levels = _as_levels(env, check_cube if source == "cube" else check_equirect, "environment")
    n, m, v = _gbuffer(normal, mask, rays)
    b = n.shape[0]
    if levels[0].shape[0] not in (1, b):
        raise ValueError(f"environment batch {levels[0].shape[0]} does not match the G-buffer batch {b} (or 1)")
    if levels[0].device != n.device:
        raise ValueError(f"environment is on {levels[0].device} but the G-buffer on {n.device}")
    if not isinstance(env, PreparedTexture):
        levels = [t.to(n.dtype) for t in levels]
        tex, tex0 = levels, levels[:1]  # the samplers pad (and pack) them at each lookup
    else:
        if env.dtype != n.dtype:  # lookups in the G-buffer's dtype, as for a pyramid (packed again: slow)
            env = prepare_texture([t.to(n.dtype) for t in levels], kind)
            levels = list(env.levels)
        tex = tex0 = env  # one atlas for both lookups: the background reads its level-0 block
    r = reflect(v, n)
    level = _level(r, m > 0.5, env_tex_height(levels, source), lod, float(bias), lookup)
    mode = "bilinear" if level is None else "linear-mipmap-linear"
    dirs = orange_book_dir(r) if lookup == "orange-book" else r
    surface = _lookup(tex, source, dirs, mode, level)
    if fresnel:
        c = levels[0].shape[-3]
        base = torch.full((c,), 0.5) if base_color is None else torch.tensor(base_color)
        if base.shape != (c,):
            raise ValueError(f"base_color must have one value per channel ({c}), got shape {tuple(base.shape)}")
        f = schlick_fresnel((v * n).sum(-1).abs(), f0).unsqueeze(1)
        f = torch.where((n != 0).any(-1).unsqueeze(1), f, torch.ones_like(f))  # N = 0: see-through, F = 1
        surface = f * surface + (1 - f) * base.to(surface).view(1, c, 1, 1)
    mm = m.unsqueeze(1)
    out = surface * mm
    if background:
        out = out + _lookup(tex0, source, v, "bilinear", None) * (1 - mm)
    return out


# --------------------------------------------------------------------------------------------- PBR


class ImageLighting:
    r"""What PBR shading reads of an environment, made once and held by the caller (immutable).

    * ``irradiance``: ``(B, C, K)`` SH coefficients of the diffuse irradiance ``E``
      (:func:`~torchenv.light.irradiance.irradiance_sh`), evaluated with :func:`~torchenv.light.sh.sh_eval`;
    * ``specular``: the GGX prefiltered levels (:class:`~torchenv.light.specular.PrefilteredSpecular`);
    * ``lut``: the split-sum table ``(2, S, S)`` (:func:`~torchenv.light.brdf.brdf_lut`);
    * ``masking``: the masking-shadowing term the table was made with (``"smith"`` unless said), which
      ``specular="importance"`` also weighs its samples with, so both modes shade one BRDF.

    Make it with :func:`image_lighting` (or :meth:`ShadingEnvironment.lighting`, which keeps it), or from parts
    read back from a bake.

    Example:
        >>> lit = image_lighting(torch.rand(1, 3, 16, 32), lut_size=16)
        >>> lit.irradiance.shape, len(lit.specular.roughness), lit.lut.shape, lit.masking
        (torch.Size([1, 3, 9]), 15, torch.Size([2, 16, 16]), 'smith')
    """

    __slots__ = ("irradiance", "specular", "lut", "masking")

    irradiance: Tensor
    specular: PrefilteredSpecular
    lut: Tensor
    masking: str

    def __init__(self, irradiance: Tensor, specular: PrefilteredSpecular, lut: Tensor,
                 masking: str = "smith") -> None:
        check_float(irradiance, "irradiance")
        if irradiance.dim() != 3:
            raise ValueError(f"irradiance must be (B, C, K) SH coefficients, got shape {tuple(irradiance.shape)}")
        if not isinstance(specular, PrefilteredSpecular):
            raise TypeError(f"specular must be a PrefilteredSpecular, got {type(specular).__name__}")
        check_float(lut, "lut")
        if lut.dim() != 3 or lut.shape[0] != 2:
            raise ValueError(f"lut must be (2, H, W) (A and B), got shape {tuple(lut.shape)}")
        if irradiance.shape[1] != specular.channels:
            raise ValueError(f"irradiance has {irradiance.shape[1]} channels, the specular levels "
                             f"{specular.channels}")
        check_masking(masking)
        for name, value in (("irradiance", irradiance), ("specular", specular), ("lut", lut), ("masking", masking)):
            object.__setattr__(self, name, value)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("an ImageLighting is immutable: make a new one instead")

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> ImageLighting:
        return ImageLighting(self.irradiance.to(device=device, dtype=dtype), self.specular.to(device, dtype),
                             self.lut.to(device=device, dtype=dtype), self.masking)

    def __repr__(self) -> str:
        return (f"ImageLighting(irradiance={tuple(self.irradiance.shape)}, specular={self.specular!r}, "
                f"lut={tuple(self.lut.shape)}, masking={self.masking!r})")


def image_lighting(equi: Tensor, order: int = 2, roughness: Sequence[float] = DEFAULT_ROUGHNESS,
                   lut_size: int = 64, window: str | None = None, masking: str = "smith") -> ImageLighting:
    """The :class:`ImageLighting` of an equirect map: SH irradiance of ``order``, the prefiltered specular
    levels of ``roughness`` (defaults of :func:`~torchenv.light.specular.specular_prefilter`) and the
    split-sum table of ``lut_size`` for the masking-shadowing term ``masking`` (``"smith"``: height-correlated,
    the default; ``"smith-separable"``; ``"smith-schlick"`` for assets tuned to Karis' ``k = alpha / 2``), in the
    map's compute dtype. Differentiable with respect to ``equi``."""
    equi = check_equirect(equi, "equi")
    check_masking(masking)
    dt = compute_dtype(equi)
    return ImageLighting(irradiance_sh(equi, order, window).to(dt), specular_prefilter(equi.to(dt), roughness),
                         brdf_lut(lut_size, device=equi.device, dtype=dt, masking=masking), masking)


def _material(x: object, name: str, channels: tuple[int, ...], b: int, h: int, w: int, like: Tensor) -> Tensor:
    """A checked material buffer ``(B or 1, c, h, w)`` in ``[0, 1]`` (numbers become a 1 x 1 x 1 x 1 tensor)."""
    if x is None:
        return torch.ones(1, 1, 1, 1, dtype=like.dtype, device=like.device)
    if not isinstance(x, Tensor):
        return torch.full((1, 1, 1, 1), check_number(x, name, 0.0, 1.0), dtype=like.dtype, device=like.device)
    check_float(x, name)
    want = "C or 1" if len(channels) > 1 else "1"
    if x.dim() != 4 or x.shape[0] not in (1, b) or x.shape[1] not in channels or tuple(x.shape[2:]) != (h, w):
        raise ValueError(f"{name} must be (B, {want}, h, w) = ({b}, {'/'.join(map(str, channels))}, {h}, {w}) "
                         f"like the normals, got {tuple(x.shape)}")
    if x.device != like.device:
        raise ValueError(f"{name} is on {x.device} but the G-buffer on {like.device}")
    x = x.to(like.dtype)
    if capturing_graph():  # no data-dependent checks in a graph: NaN reads as 0, the rest clamps
        return torch.where(torch.isnan(x), torch.zeros_like(x), x).clamp(0, 1)
    check_unit_range(x, name)
    return x


def _lut_lookup(lut: Tensor, nv: Tensor, rough: Tensor) -> tuple[Tensor, Tensor]:
    """``(A, B)`` ``(B, 1, h, w)`` of the split-sum table at ``nv``, ``rough`` ``(B, h, w)`` (finite, in ``[0, 1]``).

    The lookup of :func:`~torchenv.light.brdf.brdf_lut_sample` (bilinear, clamp-to-edge at the texel centres:
    rows roughness, columns n.v) as one ``grid_sample`` with border padding, which clamps to the same centres;
    equal to it up to rounding (``tests/render/test_pbr.py``), in one pass instead of gathers per tap.
    """
    b = nv.shape[0]
    grid = torch.stack([nv * 2 - 1, rough * 2 - 1], -1)  # x: columns (n.v), y: rows (roughness)
    tab = lut.unsqueeze(0).expand(b, -1, -1, -1)
    ab = torch.nn.functional.grid_sample(tab, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return ab[:, :1], ab[:, 1:]


def _shade_pbr(normal, mask, rays, env, source: str, lod: str, lookup: str, fresnel: bool, base_color,
               background: bool, albedo, roughness, metallic, lighting: ImageLighting | None,
               multiscatter: bool = False, masking: str = "smith", specular: str = "split-sum",
               samples: int = DEFAULT_SAMPLES) -> Tensor:
    """The PBR branch of :func:`shade` (its docstring: the model)."""
    if source != "radial" or lod != "none" or lookup != "ours" or fresnel or base_color is not None:
        raise ValueError("material buffers shade with the prefiltered specular levels: they need source='radial', "
                         "lod='none', lookup='ours', fresnel=False and no base_color (the roughness selects the "
                         f"level; Fresnel is in the split sum), got source={source!r}, lod={lod!r}, "
                         f"lookup={lookup!r}, fresnel={fresnel}")
    if isinstance(env, PreparedTexture):
        if env.kind != "equirect":
            raise ValueError(f"source='radial' reads a prepared 'equirect' texture, got a {env.kind!r} one")
        levels = list(env.levels)
    else:
        levels = _as_levels(env, check_equirect, "environment")
    n, m, v = _gbuffer(normal, mask, rays)
    b, h, w, _ = n.shape
    if levels[0].shape[0] not in (1, b):
        raise ValueError(f"environment batch {levels[0].shape[0]} does not match the G-buffer batch {b} (or 1)")
    if levels[0].device != n.device:
        raise ValueError(f"environment is on {levels[0].device} but the G-buffer on {n.device}")
    if specular == "importance" and lighting is None:
        return _shade_importance(n, m, v, env, levels, background, albedo, roughness, metallic,
                                 irradiance_sh(levels[0].to(n.dtype)), samples, multiscatter, masking)
    if lighting is None:
        lighting = image_lighting(levels[0].to(n.dtype), masking=masking)
    elif not isinstance(lighting, ImageLighting):
        raise TypeError(f"lighting must be an ImageLighting, got {type(lighting).__name__}")
    if lighting.irradiance.device != n.device:
        raise ValueError(f"lighting is on {lighting.irradiance.device} but the G-buffer on {n.device}")
    c = lighting.specular.channels
    if lighting.specular.batch not in (1, b) or lighting.irradiance.shape[0] not in (1, b):
        raise ValueError(f"lighting batch {lighting.specular.batch} does not match the G-buffer batch {b} (or 1)")
    if specular == "importance":
        return _shade_importance(n, m, v, env, levels, background, albedo, roughness, metallic,
                                 lighting.irradiance, samples, multiscatter, lighting.masking, lighting.lut)
    alb, rough_map, metal, f0, nv, nf = _surface(albedo, roughness, metallic, c, n, v)
    r = reflect(v, n)
    spec_dtype = lighting.specular.dtype
    pref = lighting.specular if spec_dtype == n.dtype else lighting.specular.to(dtype=n.dtype)
    spec = specular_sample(pref, r, rough_map)  # (B, C, h, w)
    a_term, b_term = _lut_lookup(lighting.lut.to(n.dtype), nv, rough_map)
    irr = sh_eval(lighting.irradiance.to(n.dtype), nf)
    if multiscatter:
        single, multiple = multiple_scattering(f0, a_term, b_term)
        spec_term = spec * single + irr * multiple
    else:
        spec_term = spec * torch.addcmul(b_term, f0, a_term)
    return _composite(torch.addcmul(spec_term, alb * (1 - metal), irr), n, m, v, env, levels, background)


def _surface(albedo, roughness, metallic, c: int, n: Tensor, v: Tensor):
    """The checked material buffers of a PBR shading and what both specular modes read of them: albedo
    ``(B or 1, C or 1, h, w)``, roughness ``(B, h, w)``, metallic, ``F0 = lerp(0.04, albedo, metallic)``,
    ``|n.v|`` and the normals facing the eye (back-facing ones flipped: they shade like front-facing ones, and
    ``R`` is unchanged by the flip)."""
    b, h, w, _ = n.shape
    alb = _material(albedo, "albedo", (1, c), b, h, w, n)
    rough = _material(roughness, "roughness", (1,), b, h, w, n)
    rough = torch.zeros_like(rough) if roughness is None else rough  # missing: the mirror's roughness 0
    metal = _material(metallic, "metallic", (1,), b, h, w, n)
    cos_nv = (v * n).sum(-1)
    nf = torch.where((cos_nv > 0).unsqueeze(-1), -n, n)
    f0 = torch.lerp(torch.full_like(alb, DIELECTRIC_F0), alb, metal) if metallic is not None else alb
    return alb, rough.expand(b, 1, h, w)[:, 0], metal, f0, cos_nv.abs(), nf


def _composite(surface: Tensor, n: Tensor, m: Tensor, v: Tensor, env, levels: list[Tensor],
               background: bool) -> Tensor:
    """The shaded surface over the mask, the background behind it; zero or non-finite normals are see-through
    (the environment behind), as for the mirror. The background reads level 0: the prepared atlas when it has
    the G-buffer's dtype, else the map."""
    valid = (n != 0).any(-1)
    mm = m.unsqueeze(1)
    tex0 = env if isinstance(env, PreparedTexture) and env.dtype == n.dtype else [levels[0].to(n.dtype)]
    behind = None
    if background or capturing_graph() or not bool(valid.all()):
        behind = _lookup(tex0, "radial", v, "bilinear", None)
        surface = torch.where(valid.unsqueeze(1), surface, behind)
    out = surface * mm
    if background:
        out = out + behind * (1 - mm)
    return out


def _shade_importance(n: Tensor, m: Tensor, v: Tensor, env, levels: list[Tensor], background: bool, albedo,
                      roughness, metallic, irradiance: Tensor, samples: int, multiscatter: bool = False,
                      masking: str = "smith", lut: Tensor | None = None) -> Tensor:
    """The ``specular="importance"`` branch of :func:`_shade_pbr`: the split-sum's diffuse term and
    background, the specular from :func:`~torchenv.light.importance.importance_specular` over the pyramid, and
    with ``multiscatter`` the split-sum's multiple-scattering lobe (``A``, ``B`` from ``lut``, or the table of
    ``masking``)."""
    b, h, w, _ = n.shape
    c = levels[0].shape[1]
    check_float(irradiance, "irradiance")
    if irradiance.dim() != 3 or irradiance.shape[0] not in (1, b) or irradiance.shape[1] != c:
        raise ValueError(f"irradiance must be (B or 1, C, K) = ({b}, {c}, K) like the environment, got shape "
                         f"{tuple(irradiance.shape)}")
    if irradiance.device != n.device:
        raise ValueError(f"lighting is on {irradiance.device} but the G-buffer on {n.device}")
    alb, rough_map, metal, f0, nv, nf = _surface(albedo, roughness, metallic, c, n, v)
    # The pyramid in the G-buffer's dtype: a prepared texture of another dtype is converted (and packed) here.
    tex = env if isinstance(env, PreparedTexture) and env.dtype == n.dtype else [t.to(n.dtype) for t in levels]
    s_term, t_term = importance_specular(tex, nf, -v, rough_map, samples, masking=masking)
    irr = sh_eval(irradiance.to(n.dtype), nf)
    spec_term = torch.addcmul(t_term, f0, s_term)
    if multiscatter:
        table = brdf_lut(masking=masking, dtype=n.dtype, device=n.device) if lut is None else lut.to(n.dtype)
        a_term, b_term = _lut_lookup(table, nv, rough_map)
        spec_term = spec_term + irr * multiple_scattering(f0, a_term, b_term)[1]
    return _composite(torch.addcmul(spec_term, alb * (1 - metal), irr), n, m, v, env, levels, background)


# --------------------------------------------------------------------------------------------- modules


class ShadingEnvironment:
    """An environment and the pyramids the shading modes read, each made (and prepared) once on first use and kept.

    Give an equirect map, a cube map, or both; the missing one is converted (cube -> radial at height ``S``,
    the original demo's 2048 x 1024 from 6 x 1024^2; radial -> cube at face size ``H / 2``).

    * ``radial``: :func:`~torchenv.core.mip.pole_aware_pyramid` of the radial map (our lookup);
    * ``box``: :func:`~torchenv.core.mip.naive_pyramid` (``glGenerateMipmap``'s box chain, for the Orange Book);
    * ``cube``: :func:`~torchenv.core.mip.cube_mip_chain` of the cube map.

    :meth:`prepared` gives each pyramid as a :class:`~torchenv.core.sampling.PreparedTexture` (padded and packed
    into its atlas once): what :class:`DeferredShading` shades with, so a stream of frames packs nothing. Both
    are made under ``torch.no_grad()``: the environment is a constant of the shading (to train a map, call
    :func:`shade` with a pyramid, or a texture prepared in each step). Two threads asking for the same pyramid
    at once may both make it; either result is kept, both are equal.

    ``multiscatter``: the energy compensation of PBR shading (:func:`shade`) for every :class:`DeferredShading`
    on this environment that does not choose its own (``DeferredShading(multiscatter=None)``, the default). A
    setting of the environment, not of its :meth:`lighting`: the compensation reads the same irradiance and
    table, so one lighting serves both.

    Example:
        >>> env = ShadingEnvironment(cube=torch.rand(1, 6, 3, 8, 8))
        >>> [t.shape[-1] for t in env.pyramid("radial")]
        [16, 8, 4, 2]
        >>> env.prepared("radial").layout[:2]
        ((0, 0, 16, 8), (18, 0, 8, 4))
    """

    def __init__(self, equirect: Tensor | None = None, cube: Tensor | None = None, multiscatter: bool = False) -> None:
        if equirect is None and cube is None:
            raise ValueError("ShadingEnvironment needs an equirect map, a cube map or both")
        if not isinstance(multiscatter, bool):
            raise TypeError(f"multiscatter must be a bool, got {type(multiscatter).__name__}")
        self.multiscatter = multiscatter
        self.equirect = None if equirect is None else check_equirect(equirect, "equirect")
        self.cube = None if cube is None else check_cube(cube, "cube")
        self._pyramids: dict[str, list[Tensor]] = {}
        self._prepared: dict[tuple[str, torch.dtype], PreparedTexture] = {}
        self._lighting: dict[tuple, ImageLighting] = {}

    def radial_map(self) -> Tensor:
        if self.equirect is None:
            from torchenv.core.conversion import cube_to_equirect

            return self._keep(lambda: cube_to_equirect(self.cube, self.cube.shape[-1]), "equirect", grad=True)
        return self.equirect

    def cube_map(self) -> Tensor:
        if self.cube is None:
            from torchenv.core.conversion import equirect_to_cube

            return self._keep(lambda: equirect_to_cube(self.equirect, max(1, self.equirect.shape[-2] // 2)), "cube",
                              grad=True)
        return self.cube

    def pyramid(self, kind: str) -> list[Tensor]:
        """The ``"radial"``, ``"box"`` or ``"cube"`` pyramid (made on first use)."""
        check_choice(kind, ("radial", "box", "cube"), "kind")
        if kind not in self._pyramids:
            from torchenv.core.mip import cube_mip_chain, naive_pyramid, pole_aware_pyramid

            make = {"radial": lambda: pole_aware_pyramid(self.radial_map()),
                    "box": lambda: naive_pyramid(self.radial_map()),
                    "cube": lambda: cube_mip_chain(self.cube_map())}[kind]
            return self._keep(make, self._pyramids, kind)
        return self._pyramids[kind]

    def prepared(self, kind: str, dtype: torch.dtype | None = None) -> PreparedTexture:
        """The ``"radial"``, ``"box"`` or ``"cube"`` pyramid prepared for lookups (made on first use, kept).

        ``dtype``: that of the lookups, the compute dtype of the G-buffer (default: the pyramid's).
        """
        levels = self.pyramid(kind)
        dtype = compute_dtype(levels[0]) if dtype is None else dtype
        prepared = self._prepared.get((kind, dtype))
        if prepared is None:
            make = lambda: prepare_texture([t.to(dtype) for t in levels], "cube" if kind == "cube" else "equirect")  # noqa: E731
            prepared = self._keep(make, self._prepared, (kind, dtype))
        return prepared

    def lighting(self, order: int = 2, roughness: Sequence[float] = DEFAULT_ROUGHNESS, lut_size: int = 64,
                 window: str | None = None, dtype: torch.dtype | None = None, masking: str = "smith") -> ImageLighting:
        """The :class:`ImageLighting` of the radial map for PBR shading (made on first use under
        ``torch.no_grad()``, kept): SH irradiance of ``order``, the prefiltered specular levels of ``roughness``
        and the split-sum table of ``lut_size`` for ``masking`` (:func:`image_lighting`), in ``dtype`` (default:
        the map's compute dtype)."""
        check_masking(masking)
        source = self.cube if self.equirect is None else self.equirect  # the radial map has its dtype
        dtype = compute_dtype(source) if dtype is None else dtype
        key = (order, tuple(roughness), lut_size, window, dtype, masking)
        lit = self._lighting.get(key)
        if lit is None:
            def make() -> ImageLighting:
                return image_lighting(self.radial_map().to(dtype), order, roughness, lut_size, window, masking)

            lit = self._keep(make, self._lighting, key)
        return lit

    def _keep(self, make, store: dict | str, key: object = None, grad: bool = False):
        """``make()`` (under ``torch.no_grad()`` unless ``grad``), kept in ``store[key]`` (or the attribute
        ``store``) when made eagerly.

        While ``torch.export`` or the jit tracer captures a graph it is made outside the capture, on a fresh
        thread (their state is thread-local, see :func:`torchenv._runtime.constant_cache`): real tensors, which
        the graph takes as constants, as if an eager call had made them (the specular prefilter's complex FFTs
        cannot be exported). Nothing is kept while a graph is captured: made in the capture's setting (checks of
        the data skipped, no prepared atlas), it is not what an eager call keeps. Under ``torch.compile`` it is
        traced into the graph and kept, as dynamo replays the store with the real results.
        """
        enabled = grad and torch.is_grad_enabled()

        def run():
            with torch.set_grad_enabled(enabled):
                return make()

        if torch.compiler.is_dynamo_compiling():
            keep = True
        elif torch.compiler.is_exporting() or torch.jit.is_tracing():
            return outside_trace(run, ())
        else:
            keep = not capturing_graph()  # e.g. on that thread, while the legacy exporter runs
        value = run()
        if keep:
            if isinstance(store, str):
                setattr(self, store, value)
            else:
                store[key] = value
        return value

    def to(self, device: torch.device | str) -> ShadingEnvironment:
        """The environment on ``device``: maps and pyramids moved; prepared textures are made again on use."""
        out = ShadingEnvironment(None if self.equirect is None else self.equirect.to(device),
                                 None if self.cube is None else self.cube.to(device), self.multiscatter)
        out._pyramids = {k: [t.to(device) for t in v] for k, v in self._pyramids.items()}
        out._lighting = {k: v.to(device) for k, v in self._lighting.items()}
        return out


class DeferredShading(nn.Module):
    """Module form of :func:`shade` that holds the environment and its prepared pyramid (built and packed once).

    ``forward(normal (B, 3, h, w), mask (B, 1, h, w), rays (B, h, w, 3) or a Camera) -> (B, C, h, w)``, equal
    to :func:`shade` with the pyramid. The pyramid (``pyramid``, a list) and its
    :class:`~torchenv.core.sampling.PreparedTexture` (``prepared``, from
    :meth:`ShadingEnvironment.prepared`) are plain attributes, not buffers: for another device, pass
    ``ShadingEnvironment.to(device)`` to :meth:`set_environment`.

    Args:
        env: a :class:`ShadingEnvironment` (shared between modules, so pyramids are made once), or an
            equirect ``(1, C, H, 2H)`` or cube ``(1, 6, C, S, S)`` map.
        source, lod, bias, lookup, fresnel, f0, base_color, background: as in :func:`shade`. The pyramid is
            the pole-aware one for ``source="radial"``, the box chain for ``lookup="orange-book"`` and the
            cube mip chain for ``source="cube"``.
        sh_order, roughness_levels, lut_size, masking: the :meth:`ShadingEnvironment.lighting` of PBR shading,
            made on the first forward with material buffers (``forward(..., albedo=, roughness=, metallic=)``)
            and kept by the environment; ``masking`` the masking-shadowing term of its split-sum table
            (default ``"smith"``, height-correlated).
        multiscatter: the energy compensation of PBR shading (:func:`shade`); ``None`` (default): the
            environment's setting (:class:`ShadingEnvironment` ``multiscatter``), read at each forward.
        specular, samples: as in :func:`shade`, for the forwards with material buffers; ``"importance"``
            reads the prepared pole-aware pyramid (and the lighting's irradiance).

    Example:
        >>> from torchenv.render.raster import orbit_cameras, rasterize
        >>> from torchenv.render.mesh import make_sphere
        >>> s, cam = make_sphere(2), orbit_cameras(2)
        >>> g = rasterize(s.vertices, s.faces, cam, 16, 16, s.vertices)
        >>> DeferredShading(torch.rand(1, 3, 16, 32), lod="pixel")(g.normal, g.mask, cam).shape
        torch.Size([2, 3, 16, 16])
    """

    def __init__(
        self,
        env: ShadingEnvironment | Tensor,
        source: str = "radial",
        lod: str = "none",
        bias: float = 0.0,
        lookup: str = "ours",
        fresnel: bool = False,
        f0: float = 0.04,
        base_color: Sequence[float] | None = None,
        background: bool = True,
        sh_order: int = 2,
        roughness_levels: Sequence[float] = DEFAULT_ROUGHNESS,
        lut_size: int = 64,
        multiscatter: bool | None = None,
        masking: str = "smith",
        specular: str = "split-sum",
        samples: int = DEFAULT_SAMPLES,
    ) -> None:
        super().__init__()
        from torchenv.light.sh import check_order

        self.specular = check_choice(specular, SPECULAR, "specular")
        self.samples = check_size(samples, "samples")
        from torchenv.light.specular import check_roughness_values

        self.sh_order = check_order(sh_order)
        self.roughness_levels = check_roughness_values(roughness_levels)
        if isinstance(lut_size, bool) or not isinstance(lut_size, int) or lut_size < 1:
            raise ValueError(f"lut_size must be an int >= 1, got {lut_size!r}")
        self.lut_size = lut_size
        if multiscatter is not None and not isinstance(multiscatter, bool):
            raise TypeError(f"multiscatter must be a bool or None, got {type(multiscatter).__name__}")
        self.multiscatter = multiscatter
        self.masking = check_masking(masking)
        self.source = check_choice(source, SOURCES, "source")
        self.lod = check_choice(lod, LODS, "lod")
        self.lookup = check_choice(lookup, LOOKUPS, "lookup")
        if lookup == "orange-book" and source != "radial":
            raise ValueError("lookup='orange-book' is an equirect lookup: it needs source='radial', got 'cube'")
        self.bias, self.f0, self.base_color = _check_material(bias, f0, base_color)
        self.fresnel = bool(fresnel)
        self.background = bool(background)
        self.set_environment(env)

    def set_environment(self, env: ShadingEnvironment | Tensor) -> DeferredShading:
        """Use another environment (builds and prepares its pyramid now)."""
        if isinstance(env, Tensor):
            env = ShadingEnvironment(cube=env) if env.dim() == 5 else ShadingEnvironment(equirect=env)
        if not isinstance(env, ShadingEnvironment):
            raise TypeError(f"env must be a ShadingEnvironment or a map tensor, got {type(env).__name__}")
        self.env = env
        self._kind = "cube" if self.source == "cube" else ("box" if self.lookup == "orange-book" else "radial")
        self.pyramid = env.pyramid(self._kind)
        self.prepared = env.prepared(self._kind)
        return self

    def forward(self, normal: Tensor, mask: Tensor, rays, albedo: Tensor | float | None = None,
                roughness: Tensor | float | None = None, metallic: Tensor | float | None = None) -> Tensor:
        rays = _as_rays(rays, normal)
        env = self.prepared
        if isinstance(normal, Tensor) and compute_dtype(normal) != env.dtype:  # e.g. float64 G-buffers
            env = self.env.prepared(self._kind, compute_dtype(normal))
        if albedo is None and roughness is None and metallic is None:
            return shade(normal, mask, rays, env, self.source, self.lod, self.bias, self.lookup,
                         self.fresnel, self.f0, self.base_color, self.background)
        dt = compute_dtype(normal) if isinstance(normal, Tensor) else None
        lit = self.env.lighting(self.sh_order, self.roughness_levels, self.lut_size, dtype=dt, masking=self.masking)
        multiscatter = self.env.multiscatter if self.multiscatter is None else self.multiscatter
        return shade(normal, mask, rays, env, self.source, self.lod, self.bias, self.lookup, self.fresnel,
                     self.f0, self.base_color, self.background, albedo=albedo, roughness=roughness,
                     metallic=metallic, lighting=lit, multiscatter=multiscatter, specular=self.specular,
                     samples=self.samples)

    def extra_repr(self) -> str:
        return (f"source={self.source!r}, lod={self.lod!r}, bias={self.bias}, lookup={self.lookup!r}, "
                f"fresnel={self.fresnel}, levels={len(self.pyramid)}, specular={self.specular!r}"
                + (f", samples={self.samples}" if self.specular == "importance" else ""))


class ShadePyramid(nn.Module):
    """:func:`shade` with the pyramid as an input, for export: ``forward(normal, mask, rays, levels)``.

    ``torchenv.export.export_onnx(ShadePyramid(lod="pixel"), (normal, mask, rays, levels), path)`` gives a
    graph with inputs ``normal, mask, rays, levels_0, levels_1, ...`` and the image as output.
    """

    def __init__(self, source: str = "radial", lod: str = "none", bias: float = 0.0, lookup: str = "ours",
                 fresnel: bool = False, f0: float = 0.04, base_color: Sequence[float] | None = None,
                 background: bool = True) -> None:
        super().__init__()
        bias, f0, base_color = _check_material(bias, f0, base_color)
        self.opts = dict(source=check_choice(source, SOURCES, "source"), lod=check_choice(lod, LODS, "lod"),
                         bias=bias, lookup=check_choice(lookup, LOOKUPS, "lookup"), fresnel=bool(fresnel),
                         f0=f0, base_color=base_color, background=bool(background))

    def forward(self, normal: Tensor, mask: Tensor, rays: Tensor, levels: list[Tensor]) -> Tensor:
        return shade(normal, mask, rays, levels, **self.opts)


class ShadePbr(nn.Module):
    """PBR :func:`shade` with the lighting as inputs, for export:
    ``forward(normal, mask, rays, albedo, roughness, metallic, irradiance, levels, lut)``.

    ``irradiance`` ``(B, C, K)`` SH coefficients, ``levels`` the prefiltered specular levels of
    ``roughness_levels`` (a list; the first value must be 0: that level, the map itself, is also the
    background), ``lut`` the split-sum table (its masking term is the one it was made with, e.g.
    ``brdf_lut(masking=...)``). ``multiscatter``: the energy compensation of :func:`shade`.
    ``torchenv.export.export_onnx(ShadePbr(), args, path)`` gives a graph with inputs
    ``normal, mask, rays, albedo, roughness, metallic, irradiance, levels_0, ..., lut``.

    Example:
        >>> lit = image_lighting(torch.rand(1, 3, 16, 32), lut_size=16)
        >>> n = torch.nn.functional.normalize(torch.randn(1, 3, 4, 4), dim=1)
        >>> g = (n, torch.ones(1, 1, 4, 4), torch.randn(1, 4, 4, 3), torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4),
        ...      torch.rand(1, 1, 4, 4))
        >>> ShadePbr()(*g, lit.irradiance, list(lit.specular.levels), lit.lut).shape
        torch.Size([1, 3, 4, 4])
    """

    def __init__(self, roughness_levels: Sequence[float] = DEFAULT_ROUGHNESS, background: bool = True,
                 multiscatter: bool = False) -> None:
        super().__init__()
        from torchenv.light.specular import check_roughness_values

        self.roughness_levels = check_roughness_values(roughness_levels)
        if self.roughness_levels[0] != 0:
            raise ValueError(f"ShadePbr reads the background from the roughness-0 level: roughness_levels must "
                             f"start at 0, got {self.roughness_levels}")
        self.background = bool(background)
        self.multiscatter = bool(multiscatter)

    def forward(self, normal: Tensor, mask: Tensor, rays: Tensor, albedo: Tensor, roughness: Tensor,
                metallic: Tensor, irradiance: Tensor, levels: list[Tensor], lut: Tensor) -> Tensor:
        lit = ImageLighting(irradiance, PrefilteredSpecular(self.roughness_levels, tuple(levels)), lut)
        return shade(normal, mask, rays, levels[0], background=self.background, albedo=albedo,
                     roughness=roughness, metallic=metallic, lighting=lit, multiscatter=self.multiscatter)


class ShadeImportance(nn.Module):
    """PBR :func:`shade` with ``specular="importance"`` and the lighting as inputs, for export:
    ``forward(normal, mask, rays, albedo, roughness, metallic, irradiance, levels)``.

    ``irradiance`` ``(B, C, K)`` SH coefficients (the diffuse term), ``levels`` the pole-aware pyramid of the
    map (a list, finest first; level 0, the map itself, is also the background). The ``samples`` directions are
    a fixed pattern, constants of the graph; ``multiscatter`` and ``masking`` as in :func:`shade` (the table of
    the multiple-scattering lobe is a constant too): ``torchenv.export.export_onnx(ShadeImportance(16), args, path)``
    gives a graph with inputs ``normal, mask, rays, albedo, roughness, metallic, irradiance, levels_0, ...``.

    Example:
        >>> from torchenv.core.mip import pole_aware_pyramid
        >>> equi = torch.rand(1, 3, 16, 32)
        >>> n = torch.nn.functional.normalize(torch.randn(1, 3, 4, 4), dim=1)
        >>> g = (n, torch.ones(1, 1, 4, 4), torch.randn(1, 4, 4, 3), torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4),
        ...      torch.rand(1, 1, 4, 4))
        >>> ShadeImportance(8)(*g, irradiance_sh(equi), pole_aware_pyramid(equi)).shape
        torch.Size([1, 3, 4, 4])
    """

    def __init__(self, samples: int = DEFAULT_SAMPLES, background: bool = True, multiscatter: bool = False,
                 masking: str = "smith") -> None:
        super().__init__()
        self.samples = check_size(samples, "samples")
        self.background = bool(background)
        self.multiscatter = bool(multiscatter)
        self.masking = check_masking(masking)

    def forward(self, normal: Tensor, mask: Tensor, rays: Tensor, albedo: Tensor, roughness: Tensor,
                metallic: Tensor, irradiance: Tensor, levels: list[Tensor]) -> Tensor:
        n, m, v = _gbuffer(normal, mask, rays)
        lv = _as_levels(levels, check_equirect, "environment")
        if lv[0].shape[0] not in (1, n.shape[0]):
            raise ValueError(f"environment batch {lv[0].shape[0]} does not match the G-buffer batch {n.shape[0]}")
        return _shade_importance(n, m, v, lv, lv, self.background, albedo, roughness, metallic, irradiance,
                                 self.samples, self.multiscatter, self.masking)

    def extra_repr(self) -> str:
        return (f"samples={self.samples}, background={self.background}, multiscatter={self.multiscatter}, "
                f"masking={self.masking!r}")
