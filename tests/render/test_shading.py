"""Deferred shading: the mirror sphere against analytic reflections, cube vs radial, per-pixel vs per-object
levels of detail on a flat-shaded mesh, the Orange Book's flaws, bad input, gradients and ONNX export."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchenv.core.conversion import cube_to_equirect
from torchenv.core.geometry import dir_to_uv, equirect_dirs
from torchenv.core.lod import pixel_lod
from torchenv.core.mip import cube_mip_chain, naive_pyramid, pole_aware_pyramid
from torchenv.core.sampling import radial_sample
from torchenv.render.mesh import default_horse, make_sphere, normalize_mesh, vertex_normals
from torchenv.render.raster import Camera, orbit_cameras, rasterize
from torchenv.render.shading import (
    DeferredShading,
    ShadePyramid,
    ShadingEnvironment,
    derivative_lod,
    orange_book_coords,
    orange_book_uv,
    reflection_lod,
    schlick_fresnel,
    shade,
)
from torchenv.testing.reference import psnr, smooth_env, sphere_gbuffer

H = 64  # radial map height of the small environments


def _smooth_map(height: int = H) -> torch.Tensor:
    return smooth_env(equirect_dirs(height, dtype=torch.float64)).permute(2, 0, 1)[None].float()


CAM = Camera.look_at((0.0, 0.4, 3.0), (0.0, 0.0, 0.0), fov_y_deg=45.0)


# --------------------------------------------------------------------------------------------- accuracy


def test_mirror_sphere_analytic_gbuffer():
    env = _smooth_map(128)
    normal, mask, rays, r_true = sphere_gbuffer(CAM, 96)
    img = shade(normal, mask, rays, env, background=False)
    want = radial_sample(env.double(), r_true) * mask.double()
    db = psnr(img[0], want[0], mask[0, 0] > 0)
    assert db >= 45, db
    assert db >= 100  # only float32 rounding separates them


def test_mirror_sphere_rasterized_icosphere():
    env = _smooth_map(128)
    sphere = make_sphere(4)
    g = rasterize(sphere.vertices, sphere.faces, CAM, 96, 96, sphere.vertices)  # vertex normal = position
    _, mask, rays, r_true = sphere_gbuffer(CAM, 96)
    both = (g.mask[0, 0] > 0.5) & (mask[0, 0] > 0.5)
    assert both.sum() > 0.95 * (mask > 0.5).sum()
    img = shade(g.normal, g.mask, rays, env, background=False)
    db = psnr(img[0], radial_sample(env.double(), r_true)[0], both)
    assert db >= 45, db


def test_mirror_sphere_per_pixel_lod_matches_direct_lookup():
    pyr = pole_aware_pyramid(_smooth_map(128))
    normal, mask, rays, r_true = sphere_gbuffer(CAM, 64)
    img = shade(normal, mask, rays, pyr, lod="pixel", bias=0.5, background=False)
    inside = mask[0, 0] > 0
    lvl = pixel_lod(torch.where(inside[None, ..., None], r_true, torch.zeros_like(r_true)).float(), 128, 0.5)
    want = radial_sample(pyr, r_true.float(), "linear-mipmap-linear", lod=lvl) * mask
    assert psnr(img[0], want[0], inside) >= 45


def test_background_is_the_view_lookup():
    env = _smooth_map()
    normal, mask, rays, _ = sphere_gbuffer(CAM, 32)
    img = shade(normal, mask, rays, env)
    outside = mask[0, 0] == 0
    want = radial_sample(env, rays)
    assert torch.allclose(img[0][:, outside], want[0][:, outside], atol=1e-6)


def test_cube_vs_radial_psnr_grows_with_the_radial_size():
    from torchenv.core.procedural import default_cube_map
    from torchenv.render.tonemap import tonemap

    cube = default_cube_map(64)
    normal, mask, rays, _ = sphere_gbuffer(CAM, 64)
    ref = tonemap(shade(normal, mask, rays, cube_mip_chain(cube), "cube"))
    dbs = []
    for h in (32, 64, 128, 256):
        radial = cube_to_equirect(cube, h, "area" if h < 64 else "bilinear")
        img = tonemap(shade(normal, mask, rays, pole_aware_pyramid(radial), "radial"))
        dbs.append(psnr(img[0], ref[0], mask[0, 0] > 0))
    assert dbs[-1] > 24, dbs  # the two sources agree on the object ...
    assert dbs[-1] > dbs[0] + 6 and dbs[2] > dbs[1] > dbs[0], dbs  # ... better as the radial map grows


# --------------------------------------------------------------------------------------------- levels of detail


@pytest.fixture(scope="module")
def flat_horse():
    m = normalize_mesh(default_horse())
    cam = orbit_cameras(2, radius=2.7, elevation_deg=15.0)
    # The demo's size: its ~5k facets are a few pixels wide, so facets have interiors.
    flat = rasterize(m.vertices, m.faces, cam, 256, 256)  # per-face normals
    smooth = rasterize(m.vertices, m.faces, cam, 256, 256, vertex_normals(m))
    return flat, smooth, cam.rays(256, 256)


def _facet_edges(g) -> tuple[torch.Tensor, torch.Tensor]:
    """Inside pixels next to a pixel of another face (4-neighbours inside the mask), and the other ones."""
    fid, inside = g.face_id[:, 0], g.mask[:, 0] > 0.5
    edge = torch.zeros_like(inside)
    for dim in (1, 2):
        a, b = fid.narrow(dim, 1, fid.shape[dim] - 1), fid.narrow(dim, 0, fid.shape[dim] - 1)
        both = inside.narrow(dim, 1, fid.shape[dim] - 1) & inside.narrow(dim, 0, fid.shape[dim] - 1)
        d = (a != b) & both
        edge.narrow(dim, 1, fid.shape[dim] - 1).logical_or_(d)
        edge.narrow(dim, 0, fid.shape[dim] - 1).logical_or_(d)
    # Interior: all four neighbours on the same face (the central differences stay inside the facet).
    return edge & inside, inside & ~edge


def test_per_pixel_level_jumps_at_facet_edges_per_object_does_not(flat_horse):
    flat, _, rays = flat_horse
    lvl = reflection_lod(flat.normal, flat.mask, rays, H * 16, "pixel", 2.0)
    edge, interior = _facet_edges(flat)
    assert edge.sum() > 100 and interior.sum() > 100
    e, i = lvl[edge].median().item(), lvl[interior].median().item()
    assert e - i > 3, (e, i)  # the per-pixel level jumps by several levels at facet edges
    obj = reflection_lod(flat.normal, flat.mask, rays, H * 16, "object", 2.0)
    assert obj.shape == (2,) and torch.isfinite(obj).all()  # one number per object (view)


def test_per_object_level_sees_the_smooth_surface(flat_horse):
    flat, smooth, rays = flat_horse
    lf = reflection_lod(flat.normal, flat.mask, rays, 1024, "object")
    ls = reflection_lod(smooth.normal, smooth.mask, rays, 1024, "object")
    assert (lf - ls).abs().max() < 1.5, (lf, ls)


def test_per_object_render_has_no_facet_lines(flat_horse):
    """Per pixel, facet edges get a coarser level than their interiors: a visible line. Per object they don't."""
    flat, _, rays = flat_horse
    pyr = pole_aware_pyramid(_smooth_map(128))
    edge, interior = _facet_edges(flat)
    sharp = shade(flat.normal, flat.mask, rays, pyr, lod="bias", bias=2.0)

    def edge_excess(img):  # how much the image departs from the constant-level render at edges vs interiors
        d = (img - sharp).abs().sum(1)
        return d[edge].mean().item() - d[interior].mean().item()

    per_pixel = shade(flat.normal, flat.mask, rays, pyr, lod="pixel", bias=2.0)
    per_object = shade(flat.normal, flat.mask, rays, pyr, lod="object", bias=2.0)
    assert edge_excess(per_pixel) > 4 * max(edge_excess(per_object), 1e-3)


def test_lod_modes_pick_levels():
    pyr = pole_aware_pyramid(_smooth_map())
    normal, mask, rays, _ = sphere_gbuffer(CAM, 32)
    base = shade(normal, mask, rays, pyr)
    assert torch.allclose(shade(normal, mask, rays, pyr, lod="bias", bias=0.0), base, atol=1e-6)
    coarse = shade(normal, mask, rays, pyr, lod="bias", bias=len(pyr) - 1, background=False)
    inside = mask[0, 0] > 0
    # The coarsest level is ~constant (the map's mean): little spread over the sphere.
    assert coarse[0][:, inside].std(1).max() < 0.5 * base[0][:, inside].std(1).min()


# --------------------------------------------------------------------------------------------- Orange Book


def test_orange_book_formula_and_layout():
    axes = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [0, 1, 0], [0, -1, 0]])
    st = orange_book_coords(axes)
    # The book: s in [1/4, 3/4] for z >= 0, [3/4, 5/4] for z < 0; t = (y + 1) / 2.
    assert torch.allclose(st, torch.tensor([[0.75, 0.5], [0.25, 0.5], [0.5, 0.5], [1.0, 0.5], [0.75, 1.0],
                                            [0.75, 0.0]]))
    # On the axes the layout change makes it agree with ours (the poles in v only).
    uv, ours = orange_book_uv(st), dir_to_uv(axes)
    assert torch.allclose(uv[:4], ours[:4], atol=1e-6) and torch.allclose(uv[:, 1], ours[:, 1], atol=1e-6)


def test_orange_book_rows_follow_the_sine_law():
    # At 30 degrees of elevation the book reads row (1 - sin 30) / 2 = 1/4 instead of 1/3 of the height.
    d = torch.tensor([[math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0]])
    assert orange_book_uv(orange_book_coords(d))[0, 1].item() == pytest.approx(0.25, abs=1e-6)
    assert dir_to_uv(d)[0, 1].item() == pytest.approx(1 / 3, abs=1e-6)
    # Longitude follows cos: at 45 degrees azimuth it is 0.073 instead of 0.125 (over 100 texels of 2048).
    d = torch.tensor([[1.0, 0.0, 1.0]])
    assert orange_book_uv(orange_book_coords(d))[0, 0].item() == pytest.approx(0.25 - 0.25 / math.sqrt(2))


def test_orange_book_smears_a_seam_line():
    """Mirror sphere seen from -X: where R crosses the half-plane z = 0, x < 0 the book's s jumps by 1, the
    derivative level hits the coarsest mip and the pixels there read the map's mean; ours has no such line."""
    cam = Camera.look_at((-3.0, 0.2, 0.3), (0.0, 0.0, 0.0), fov_y_deg=45.0)
    normal, mask, rays, r = sphere_gbuffer(cam, 96)
    inside = mask[0, 0] > 0
    top = math.log2(H)  # the coarsest level of the 64-row pyramid (1 x 2 texels)
    book = reflection_lod(normal, mask, rays, H, "pixel", lookup="orange-book")[0]
    ours = reflection_lod(normal, mask, rays, H, "pixel")[0]
    st = orange_book_coords(r.float())[0]
    jump = (_pair_jump(st[..., 0]) > 0.5) & inside
    assert jump.sum() >= 20  # a line across the sphere
    assert (book[jump] >= top).all()  # the whole texture is the footprint: the coarsest level
    def dilate(m, k):
        return torch.nn.functional.max_pool2d(m[None, None].float(), k, 1, k // 2)[0, 0].bool()

    beside = inside & dilate(jump, 7) & ~dilate(jump, 3)  # 2 to 3 pixels off the line
    assert book[beside].median() < top - 3  # beside the line the book's level is ordinary ...
    assert (ours[jump].median() - ours[beside].median()).abs() < 0.5  # ... and ours has no line at all
    # The rendered line: the book's pixels there are the texture's mean (coarsest box level).
    boxes = naive_pyramid(_smooth_map())
    img = shade(normal, mask, rays, boxes, lod="pixel", lookup="orange-book", background=False)[0]
    mean = boxes[-1][0].mean((1, 2))
    assert ((img[:, jump] - mean[:, None]).abs().max(0).values < 0.05).float().mean() > 0.9


def _pair_jump(s: torch.Tensor) -> torch.Tensor:
    """``|s|`` jump to the next pixel, horizontally or vertically (what the derivative level sees)."""
    from torchenv.render.shading import _forward_diff

    x = s[None, ..., None]
    return torch.maximum(_forward_diff(x, 2).abs(), _forward_diff(x, 1).abs())[0, ..., 0]


def test_derivative_lod_of_a_ramp():
    st = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(5.0), indexing="xy"), -1) / 16
    assert torch.allclose(derivative_lod(st[None], 64, 32), torch.full((1, 5, 6), 2.0))


def test_orange_book_needs_a_radial_map():
    with pytest.raises(ValueError, match="source='radial'"):
        shade(torch.ones(1, 3, 2, 2), torch.ones(1, 1, 2, 2), torch.ones(1, 2, 2, 3), torch.rand(1, 6, 3, 4, 4),
              "cube", lookup="orange-book")


# --------------------------------------------------------------------------------------------- Fresnel, modules


def test_fresnel_mixes_base_colour():
    env = _smooth_map()
    normal, mask, rays, _ = sphere_gbuffer(CAM, 32)
    base = (0.2, 0.3, 0.4)
    img = shade(normal, mask, rays, env, fresnel=True, f0=0.1, base_color=base, background=False)
    mirror = shade(normal, mask, rays, env, background=False)
    f = schlick_fresnel((rays * normal.permute(0, 2, 3, 1)).sum(-1).abs(), 0.1).unsqueeze(1)
    want = (f * mirror + (1 - f) * torch.tensor(base).view(1, 3, 1, 1)) * mask
    assert torch.allclose(img, want, atol=1e-5)
    with pytest.raises(ValueError, match="base_color"):
        shade(normal, mask, rays, env, fresnel=True, base_color=(1.0, 2.0))


@pytest.mark.parametrize("opts", [dict(), dict(source="cube", lod="pixel", bias=1.0), dict(lod="object"),
                                  dict(lookup="orange-book", lod="pixel"), dict(lod="pixel", fresnel=True)])
def test_module_equals_function(opts):
    cube = torch.rand(1, 6, 3, 16, 16)
    env = ShadingEnvironment(cube=cube)
    normal, mask, rays, _ = sphere_gbuffer(CAM, 24)
    mod = DeferredShading(env, **opts)
    kind = "cube" if opts.get("source") == "cube" else ("box" if opts.get("lookup") == "orange-book" else "radial")
    want = shade(normal, mask, rays, env.pyramid(kind), **opts)
    assert torch.equal(mod(normal, mask, rays), want)
    assert torch.allclose(mod(normal, mask, CAM), want, atol=1e-6)  # a Camera gives the same rays


def test_environment_pyramids_are_made_once():
    env = ShadingEnvironment(equirect=torch.rand(1, 3, 16, 32))
    a = DeferredShading(env, lod="pixel")
    b = DeferredShading(env, lod="object")
    assert a.pyramid is b.pyramid and len(a.pyramid) == 5
    assert env.cube_map().shape == (1, 6, 3, 8, 8)


def test_views_share_one_environment():
    pyr = pole_aware_pyramid(_smooth_map())
    cam = orbit_cameras(3, radius=3.0)
    normal, mask, rays, _ = sphere_gbuffer(cam, 20)
    for lod in ("none", "pixel", "object"):
        batched = shade(normal, mask, rays, pyr, lod=lod)
        one = torch.cat([shade(normal[k : k + 1], mask[k : k + 1], rays[k : k + 1], pyr, lod=lod) for k in range(3)])
        assert torch.allclose(batched, one, atol=1e-6)


def test_gradients_reach_normals_and_environment():
    env = _smooth_map(32).requires_grad_()
    normal, mask, rays, _ = sphere_gbuffer(CAM, 16)
    normal = (normal * 1.3).requires_grad_()
    normal_in = normal.detach().clone()
    normal_in[0, :, 8, 8] = 0  # a zero normal inside the mask: no NaN in the gradient either
    normal_in.requires_grad_()
    for nrm in (normal, normal_in):
        pyr = pole_aware_pyramid(env)
        out = shade(nrm, mask, rays, pyr, lod="pixel", fresnel=True)
        out.sum().backward()
        assert torch.isfinite(nrm.grad).all() and nrm.grad.abs().sum() > 0
        assert torch.isfinite(env.grad).all() and env.grad.abs().sum() > 0
        env.grad = None


# --------------------------------------------------------------------------------------------- bad input


def test_gbuffer_sizes_must_agree():
    n, m, r = torch.ones(2, 3, 4, 5), torch.ones(2, 1, 4, 5), torch.ones(2, 4, 5, 3)
    env = torch.rand(1, 3, 4, 8)
    with pytest.raises(ValueError, match=r"mask must be .*\(2, 1, 4, 5\).*got \(2, 1, 5, 4\)"):
        shade(n, torch.ones(2, 1, 5, 4), r, env)
    with pytest.raises(ValueError, match=r"rays must be .*got \(2, 4, 6, 3\)"):
        shade(n, m, torch.ones(2, 4, 6, 3), env)
    with pytest.raises(ValueError, match=r"normal must be \(B, 3, h, w\)"):
        shade(torch.ones(2, 4, 4, 5), m, r, env)
    with pytest.raises(ValueError, match="environment batch 3"):
        shade(n, m, r, torch.rand(3, 3, 4, 8))
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        shade(n, m, r, torch.rand(1, 3, 4, 4))
    with pytest.raises(ValueError, match="lod must be one of"):
        shade(n, m, r, env, lod="auto")


def test_bad_normals_give_no_nan():
    env = _smooth_map()
    normal, mask, rays, _ = sphere_gbuffer(CAM, 24)
    unit = shade(normal, mask, rays, env, lod="pixel")
    assert torch.allclose(shade(normal * 7.5, mask, rays, env, lod="pixel"), unit, atol=1e-5)  # normalised
    bad = normal.clone()
    bad[0, :, 10, 10] = 0.0
    bad[0, :, 12, 12] = float("nan")
    bad[0, 0, 14, 14] = float("inf")
    for lod in ("none", "pixel", "object"):
        out = shade(bad, mask, rays, env, lod=lod, fresnel=True)
        assert torch.isfinite(out).all()
    # Documented: a zero (or non-finite) normal reflects nothing, R = V: the pixel shows what is behind it.
    out = shade(bad, mask, rays, env)
    behind = radial_sample(env, rays)
    for i in (10, 12, 14):
        assert torch.allclose(out[0, :, i, i], behind[0, :, i, i], atol=1e-6)
    # Zero or non-finite rays and masks: still finite.
    r = rays.clone()
    r[0, 0, 0] = 0.0
    r[0, 1, 1] = float("nan")
    m = mask.clone()
    m[0, 0, 2, 2] = float("nan")
    assert torch.isfinite(shade(normal, m, r, env, lod="pixel")).all()


# --------------------------------------------------------------------------------------------- ONNX


@pytest.mark.parametrize("opts", [dict(lod="pixel", bias=0.5, fresnel=True), dict(source="cube", lod="object"),
                                  dict(lookup="orange-book", lod="pixel")])
def test_onnx_export_matches(tmp_path, opts):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    cube = torch.rand(1, 6, 3, 16, 16) * 2
    env = ShadingEnvironment(cube=cube)
    kind = "cube" if opts.get("source") == "cube" else ("box" if opts.get("lookup") == "orange-book" else "radial")
    levels = env.pyramid(kind)
    normal, mask, rays, _ = sphere_gbuffer(CAM, 24)
    normal[0, :, 3, 3] = 0.0  # a zero normal, exported too
    module = ShadePyramid(**opts)
    path = export_onnx(module, (normal, mask, rays, levels), tmp_path / "shade.onnx")
    got = run_onnx(path, normal, mask, rays, *levels)[0]
    want = module(normal, mask, rays, levels).numpy()
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
