"""Mitsuba 3 references of torchenv's shading: scenes, frame conversions, cached renders (``pip install mitsuba``).

Importable by the benchmark scripts (``from mitsuba_scenes import reference``). Everything Mitsuba renders here
is traced along **torchenv's own camera rays** (``Camera.rays``, through the pixel centres, from the eye), passed
to Mitsuba's path integrator one ray per sample (``Integrator.sample``): the two renderers see the same pixel
centres, with no pixel filter and no camera conversion to get wrong. What has to be converted is the map:

Map frame. Mitsuba's ``envmap`` looks a world direction ``d`` up at ``v = to_world^-1 d`` with
``u = atan2(v.x, -v.z) / 2pi``, ``v = acos(v.y) / pi`` (``src/emitters/envmap.cpp``, ``direction_to_uv``);
torchenv's convention is ``u = atan2(d.z, d.x) / 2pi``, ``v = acos(d.y) / pi``. They agree when
``v = (d.z, d.y, -d.x)``, i.e. ``to_world = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]`` (a rotation about +Y):
:data:`ENV_TO_WORLD`.

Map samples. Mitsuba interpolates the bitmap bilinearly with columns at ``u = (x + 0.5) / W`` (it appends a copy of
the first column) but **rows at** ``v = y / (H - 1)`` (the first and last rows on the poles), where torchenv's
texels are ``(i + 0.5) / H`` and the Monte-Carlo reference reads them as stored (piecewise constant). So Mitsuba
is given the piecewise-constant map resampled ``k`` times finer (:func:`mitsuba_bitmap`): ``k W`` columns at
``(x + 0.5) / (k W)`` and ``k H + 1`` rows at ``y / (k H)``, each the torchenv texel holding it (a row exactly on a
texel edge gets the mean of the two). Mitsuba's bilinear ramps then fill only a band ``1 / k`` texel wide around
each texel edge, where its error against the step is antisymmetric: the two integrate the same map up to that
band. :func:`check_frames` verifies both (every texel centre evaluated through Mitsuba's emitter; a map with one
bright texel sampled by Mitsuba's emitter lands in that texel by torchenv's lookup).

Materials (max_depth = 2: direct lighting only, one bounce, which is what the image-based shading computes):

* ``conductor``: ``roughconductor``, GGX, ``alpha = r^2``, ``material = "none"`` (F = 1), visible-normal sampling.
* ``gold``: ``principled``, ``metallic = 1``, ``base_color = F0``, ``roughness = r``: with metallic 1 its Fresnel is
  Schlick's with ``F0 = base_color`` (``principled_fresnel`` in ``src/bsdfs/principledhelpers.h``: ``F_front = 0``,
  ``lerp(R0, 1, schlick_weight(v.h))``) and ``alpha = max(1e-3, r^2)``.
* ``plastic``: torchenv's ``albedo (1 - metallic) / pi + GGX with Schlick F0 = 0.04`` has no layer coupling
  (Mitsuba's ``roughplastic`` has), so it is rendered as the sum of a ``diffuse`` render and a ``principled``
  metal of ``base_color = 0.04``: exact with one bounce, where radiance is linear in the BSDF.

Mitsuba's microfacet masking is the separable Smith ``G1(wi) G1(wo)`` (``MicrofacetDistribution::G``), torchenv's
default the height-correlated one: :func:`check_bsdfs` evaluates each Mitsuba BSDF against
``torchenv.light.microfacet`` with ``masking="smith-separable"``.

Scenes: ``sphere`` (analytic on both sides: our G-buffer by ray-sphere intersection, Mitsuba's ``sphere`` shape,
so tessellation is no source of difference) and ``horse`` (``models/horse.ply``, normalised to radius 1,
rasterised by torchenv with smooth vertex normals; Mitsuba is given the same triangles and normals). Mitsuba's
shadow rays see the horse's self-occlusion, which deferred image-based shading ignores.

Renders are cached under ``out/mitsuba/`` (gitignored), keyed by every setting that changes them.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchenv.light import EnvironmentSampler  # noqa: E402
from torchenv.render.raster import Camera, rasterize  # noqa: E402

CACHE = ROOT / "out" / "mitsuba"
HDRI = "sunset"
ENV_HEIGHT = 64  # the compared map: the HDRI area-averaged to 64 x 128
UPSAMPLE = 16  # k of mitsuba_bitmap: Mitsuba's bilinear band is 1/16 of a texel
SIZE = 64
SPP = 4096
EYE = (0.0, 0.6, 3.4)
FOV_Y = 40.0
ENV_TO_WORLD = ((0.0, 0.0, -1.0, 0.0), (0.0, 1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
GOLD = (1.0, 0.71, 0.29)  # F0 of gold (linear RGB), for the coloured conductor
PLASTIC = (0.8, 0.3, 0.1)  # the plastic's Lambertian albedo
# torchenv material of each compared material (monte_carlo_shade's albedo, metallic)
MATERIALS = {"conductor": ((1.0, 1.0, 1.0), 1.0), "gold": (GOLD, 1.0), "plastic": (PLASTIC, 0.0)}


def _mi():
    import mitsuba as mi

    if mi.variant() is None:
        try:
            mi.set_variant("llvm_ad_rgb")
        except (ImportError, AttributeError):
            mi.set_variant("scalar_rgb")
    return mi


def hdri_path() -> Path | None:
    """``shared/data/hdri/<HDRI>.exr`` beside the checkout (or beside its parent, for worktrees), else None."""
    for base in (ROOT.parent, ROOT.parent.parent):
        p = base / "shared" / "data" / "hdri" / f"{HDRI}.exr"
        if p.is_file():
            return p
    return None


def environment() -> tuple[torch.Tensor, str]:
    """The compared map ``(1, 3, ENV_HEIGHT, 2 ENV_HEIGHT)`` float32 and its name: the real HDRI area-averaged
    (texels of equal longitude span, weighted by solid angle in each row band), else torchenv's procedural sky."""
    p = hdri_path()
    if p is None:
        from torchenv.core.geometry import equirect_dirs
        from torchenv.core.procedural import sky

        d = equirect_dirs(ENV_HEIGHT)
        return sky(d).permute(2, 0, 1)[None].float().contiguous(), "procedural sky"
    from torchenv.io import read_equirect

    full = read_equirect(p).double().clamp_min(0)  # a few slightly negative texels (compression ringing)
    _, c, h, w = full.shape
    f = h // ENV_HEIGHT
    rows = torch.arange(h, dtype=torch.float64)
    omega = (torch.cos(math.pi * rows / h) - torch.cos(math.pi * (rows + 1) / h)).view(1, 1, h, 1)
    num = torch.nn.functional.avg_pool2d(full * omega, f, divisor_override=1)
    den = torch.nn.functional.avg_pool2d(omega.expand(1, 1, h, w), f, divisor_override=1)
    return (num / den).float().contiguous(), f"{p.name} ({w} x {h}) area-averaged to {2 * ENV_HEIGHT} x {ENV_HEIGHT}"


def mitsuba_bitmap(equi: torch.Tensor, k: int = UPSAMPLE) -> np.ndarray:
    """``(k H + 1, k W, 3)`` float32: the piecewise-constant ``equi (1, 3, H, W)`` at Mitsuba's sample positions."""
    _, _, h, w = equi.shape
    m = equi[0].permute(1, 2, 0).double()
    y = torch.arange(k * h + 1)
    lo = torch.clamp((y - 1) // k, 0, h - 1)  # the texel above a row on an edge
    hi = torch.clamp(y // k, 0, h - 1)
    rows = 0.5 * (m[lo] + m[hi])
    rows = torch.where((y % k != 0).view(-1, 1, 1), m[hi], rows)
    cols = torch.arange(k * w) // k
    return rows[:, cols].float().numpy().copy()


def camera() -> Camera:
    return Camera.look_at(EYE, (0.0, 0.0, 0.0), fov_y_deg=FOV_Y)


def gbuffer(scene: str, size: int = SIZE) -> dict:
    """torchenv's G-buffer of ``scene``: ``normal (1, 3, s, s)``, ``mask (1, 1, s, s)``, ``rays (1, s, s, 3)``
    float64, and the eye ``(3,)``."""
    cam = camera()
    rays = cam.rays(size, size).double()
    eye = cam.eye[0].double()
    if scene == "sphere":
        # |eye + t d| = 1: t = -b - sqrt(b^2 - c), b = eye.d, c = |eye|^2 - 1
        b = (rays * eye).sum(-1)
        disc = b * b - (eye.dot(eye) - 1)
        hit = disc > 0
        t = -b - torch.sqrt(disc.clamp_min(0))
        p = eye + t[..., None] * rays
        normal = torch.where(hit[..., None], p / p.norm(dim=-1, keepdim=True), torch.zeros_like(p))
        return dict(normal=normal.permute(0, 3, 1, 2).contiguous(), mask=hit[:, None].double(), rays=rays, eye=eye)
    if scene == "horse":
        from torchenv.render.mesh import load_mesh, normalize_mesh, vertex_normals

        mesh = normalize_mesh(load_mesh(ROOT / "models" / "horse.ply"))
        mesh = type(mesh)(mesh.vertices.double(), mesh.faces)
        vn = vertex_normals(mesh)
        cam64 = Camera(cam.eye.double(), cam.rotation.double(), cam.fov_y_deg.double(), cam.aspect, cam.near, cam.far)
        g = rasterize(mesh.vertices, mesh.faces, cam64, size, size, vertex_normals=vn)
        return dict(normal=g.normal, mask=g.mask, rays=rays, eye=eye, mesh=mesh, vertex_normals=vn,
                    position=g.position)
    raise ValueError(f"unknown scene {scene!r}")


def _bsdf(mi, lobe: str, r: float) -> dict:
    if lobe == "conductor":
        return {"type": "roughconductor", "distribution": "ggx", "alpha": r * r, "material": "none",
                "sample_visible": True}
    if lobe in ("gold", "spec004"):
        c = GOLD if lobe == "gold" else (0.04, 0.04, 0.04)
        return {"type": "principled", "base_color": {"type": "rgb", "value": list(c)}, "metallic": 1.0,
                "roughness": r, "spec_tint": 0.0}
    if lobe == "diffuse":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(PLASTIC)}}
    raise ValueError(f"unknown lobe {lobe!r}")


def _shape(mi, scene: str, bsdf: dict, g: dict) -> dict:
    if scene == "sphere":
        return {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "bsdf": bsdf}
    mesh, vn = g["mesh"], g["vertex_normals"]
    m = mi.Mesh("horse", mesh.vertices.shape[0], mesh.faces.shape[0], has_vertex_normals=True)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(mesh.vertices.float().reshape(-1).numpy())
    params["faces"] = mi.UInt32(mesh.faces.to(torch.int32).reshape(-1).numpy().astype(np.uint32))
    params["vertex_normals"] = mi.Float(vn.float().reshape(-1).numpy())
    params.update()
    m.set_bsdf(mi.load_dict(bsdf))
    return m


def _scene(mi, scene: str, lobe: str, r: float, g: dict, bitmap: np.ndarray):
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2, "hide_emitters": True},
        "emitter": {"type": "envmap", "bitmap": mi.Bitmap(bitmap), "to_world": mi.ScalarTransform4f(ENV_TO_WORLD)},
        "object": _shape(mi, scene, _bsdf(mi, lobe, r), g),
    })


def _key(**kw) -> str:
    return hashlib.sha1(json.dumps(kw, sort_keys=True).encode()).hexdigest()[:16]


def render_lobe(scene: str, lobe: str, r: float, spp: int = SPP, size: int = SIZE, seed: int = 0) -> dict:
    """Mitsuba's radiance ``(s, s, 3)`` float64 of one lobe (0 outside the object), its per-pixel standard
    error (from the spread of 16 independent passes), and the seconds it took (cached: then the cached time)."""
    mi = _mi()
    import drjit as dr

    equi, env_name = environment()
    key = _key(scene=scene, lobe=lobe, r=0.0 if lobe == "diffuse" else r, spp=spp, size=size, seed=seed,
               env=env_name, k=UPSAMPLE, eye=EYE, fov=FOV_Y, mitsuba=mi.__version__, variant=mi.variant())
    path = CACHE / f"{scene}_{lobe}_{key}.npz"
    if path.is_file():
        z = np.load(path)
        return dict(image=z["image"], stderr=z["stderr"], seconds=float(z["seconds"]))
    g = gbuffer(scene, size)
    sc = _scene(mi, scene, lobe, r, g, mitsuba_bitmap(equi))
    integrator = sc.integrator()
    inside = g["mask"][0, 0].reshape(-1) > 0.5
    rays = g["rays"][0].reshape(-1, 3)[inside].numpy()
    p = rays.shape[0]
    passes = 16
    per = spp // passes
    chunk = max(1, min(per, (1 << 20) // p))
    eye = g["eye"].numpy()
    sums = np.zeros((passes, p, 3))
    t0 = time.perf_counter()
    sampler = mi.load_dict({"type": "independent"})
    for q in range(passes):
        for s in range(0, per, chunk):
            n = min(chunk, per - s)
            d = np.repeat(rays, n, axis=0)
            sampler.seed(seed * 100003 + q * 1009 + s, p * n)
            ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.full(p * n, e, dtype=np.float32)) for e in eye]),
                           mi.Vector3f(*[mi.Float(d[:, i].astype(np.float32)) for i in range(3)]))
            spec, _, _ = integrator.sample(sc, sampler, ray)
            dr.eval(spec)
            val = np.stack([np.asarray(spec[i]) for i in range(3)], -1).reshape(p, n, 3)
            sums[q] += val.sum(1)
    seconds = time.perf_counter() - t0
    means = sums / per
    img = np.zeros((size * size, 3))
    err = np.zeros((size * size, 3))
    img[inside.numpy()] = means.mean(0)
    err[inside.numpy()] = means.std(0, ddof=1) / math.sqrt(passes)
    CACHE.mkdir(parents=True, exist_ok=True)
    out = dict(image=img.reshape(size, size, 3), stderr=err.reshape(size, size, 3), seconds=seconds)
    np.savez(path, **out)
    return out


def reference(items, spp: int = SPP, size: int = SIZE) -> list[dict]:
    """Mitsuba references of ``(scene, material, roughness)`` items (``material`` a key of :data:`MATERIALS`),
    rendered or loaded from the cache: each a dict with ``image`` and ``stderr`` ``(s, s, 3)`` float64 numpy,
    ``mask`` ``(s, s)`` bool, ``seconds`` (render time) and the torchenv material ``albedo``, ``metallic``."""
    out = []
    for scene, material, r in items:
        lobes = {"conductor": ["conductor"], "gold": ["gold"], "plastic": ["diffuse", "spec004"]}[material]
        parts = [render_lobe(scene, lobe, r, spp, size) for lobe in lobes]
        g = gbuffer(scene, size)
        albedo, metallic = MATERIALS[material]
        out.append(dict(image=sum(p["image"] for p in parts),
                        stderr=np.sqrt(sum(p["stderr"] ** 2 for p in parts)),
                        mask=g["mask"][0, 0].numpy() > 0.5, seconds=sum(p["seconds"] for p in parts),
                        albedo=albedo, metallic=metallic))
    return out


def unoccluded(scene: str, size: int = SIZE, rays: int = 1024, seed: int = 0) -> np.ndarray:
    """``(s, s)`` fraction of each pixel's cosine-weighted hemisphere (about its shading normal) that reaches the
    sky past the object itself, by Mitsuba's ray tests from torchenv's G-buffer positions: where it is 1, the
    deferred shading's missing occlusion cannot matter (1 for every pixel of a convex object)."""
    mi = _mi()
    import drjit as dr

    g = gbuffer(scene, size)
    inside = g["mask"][0, 0].reshape(-1) > 0.5
    if scene == "sphere":
        return inside.numpy().reshape(size, size).astype(np.float64)
    equi, _ = environment()
    sc = _scene(mi, scene, "diffuse", 1.0, g, mitsuba_bitmap(equi, 1))
    n = g["normal"][0].reshape(3, -1).T[inside]
    p = g["position"][0].reshape(3, -1).T[inside]
    rng = np.random.default_rng(seed)
    frac = np.zeros(n.shape[0])
    for _ in range(0, rays, 64):
        u = torch.from_numpy(rng.random((n.shape[0], 64, 2)))
        r, phi = torch.sqrt(u[..., 0]), 2 * math.pi * u[..., 1]
        local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt(1 - u[..., 0])], -1)
        t = torch.nn.functional.normalize(torch.linalg.cross(n, torch.tensor([[0.3, 0.8, 0.5]],
                                                                           dtype=n.dtype).expand_as(n)), dim=-1)
        b = torch.linalg.cross(n, t)
        d = local[..., 0:1] * t[:, None] + local[..., 1:2] * b[:, None] + local[..., 2:3] * n[:, None]
        o = (p[:, None] + 1e-4 * n[:, None]).expand_as(d)
        d, o = d.reshape(-1, 3).numpy(), o.reshape(-1, 3).numpy()
        ray = mi.Ray3f(mi.Point3f(*[mi.Float(o[:, i].astype(np.float32)) for i in range(3)]),
                       mi.Vector3f(*[mi.Float(d[:, i].astype(np.float32)) for i in range(3)]))
        hit = sc.ray_test(ray)
        dr.eval(hit)
        frac += (64 - np.asarray(hit).reshape(-1, 64).astype(np.float64).sum(1)) / rays
    out = np.zeros(size * size)
    out[inside.numpy()] = frac
    return out.reshape(size, size)


def log_psnr(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) of ``log(1 + x)`` over the object's pixels and all channels, peak ``max log(1 + ref)`` there:
    ``10 log10(peak^2 / mean((log1p(ours) - log1p(ref))^2))``."""
    a, b = np.log1p(np.maximum(ours[mask], 0)), np.log1p(np.maximum(ref[mask], 0))
    mse = float(np.mean((a - b) ** 2))
    return float(10 * math.log10(float(b.max()) ** 2 / max(mse, 1e-30)))


def energy_ratio(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    """Mean radiance over the object's pixels and channels, ours over the reference's."""
    return float(ours[mask].mean() / ref[mask].mean())


def check_frames() -> dict:
    """The map conversion, checked through Mitsuba's own emitter: (1) the emitter evaluated at every torchenv
    texel centre equals that texel (largest relative difference returned); (2) a map with one bright texel:
    the fraction of Mitsuba's emitter samples that torchenv's lookup puts in that texel."""
    mi = _mi()
    import drjit as dr

    from torchenv.core.geometry import equirect_dirs

    equi, _ = environment()
    h, w = equi.shape[2:]
    sc = mi.load_dict({"type": "scene", "emitter": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_bitmap(equi)),
                                                    "to_world": mi.ScalarTransform4f(ENV_TO_WORLD)}})
    em = sc.emitters()[0]
    d = equirect_dirs(h).double().reshape(-1, 3).numpy()
    si = dr.zeros(mi.SurfaceInteraction3f, d.shape[0])
    si.wi = mi.Vector3f(*[mi.Float(-d[:, i].astype(np.float32)) for i in range(3)])
    val = em.eval(si)
    got = np.stack([np.asarray(val[i]) for i in range(3)], -1)
    want = equi[0].permute(1, 2, 0).reshape(-1, 3).numpy()
    rel = float(np.max(np.abs(got - want) / np.maximum(want, 1e-6)))
    marked = torch.full_like(equi, 1e-3)
    i0, j0 = h // 3, w // 5
    marked[:, :, i0, j0] = 1e4
    sc2 = mi.load_dict({"type": "scene", "emitter": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_bitmap(marked)),
                                                     "to_world": mi.ScalarTransform4f(ENV_TO_WORLD)}})
    em2 = sc2.emitters()[0]
    n = 20000
    it = dr.zeros(mi.Interaction3f, n)
    rng = np.random.default_rng(0)
    u = rng.random((n, 2)).astype(np.float32)
    ds, _ = em2.sample_direction(it, mi.Point2f(mi.Float(u[:, 0]), mi.Float(u[:, 1])))
    dd = torch.from_numpy(np.stack([np.asarray(ds.d[i]) for i in range(3)], -1)).double()
    texel = EnvironmentSampler(marked).texel(dd[None])[0]
    frac = float((texel == i0 * w + j0).double().mean())
    return dict(texel_centre_max_rel_diff=rel, marked_texel_fraction=frac, marked_texel=[int(i0), int(j0)])


def check_bsdfs(seed: int = 0) -> dict:
    """Largest relative difference between Mitsuba's BSDF values ``f (n.l)`` and torchenv's (``masking =
    "smith-separable"``) at random direction pairs, per lobe and roughness."""
    mi = _mi()
    import drjit as dr

    from torchenv.light.microfacet import fresnel_schlick, ggx_ndf, visibility

    rng = np.random.default_rng(seed)
    n = 512
    wi = rng.normal(size=(n, 3))
    wi[:, 2] = np.abs(wi[:, 2]) + 0.05
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2]) + 0.05
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    out = {}
    for lobe in ("conductor", "gold", "spec004"):
        for r in (0.1, 0.3, 0.6, 1.0):
            bsdf = mi.load_dict(_bsdf(mi, lobe, r))
            si = dr.zeros(mi.SurfaceInteraction3f, n)
            si.sh_frame = mi.Frame3f(mi.Normal3f(0.0, 0.0, 1.0))
            si.n = mi.Normal3f(0.0, 0.0, 1.0)
            si.wi = mi.Vector3f(*[mi.Float(wi[:, i].astype(np.float32)) for i in range(3)])
            val = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*[mi.Float(wo[:, i].astype(np.float32))
                                                                for i in range(3)]))
            got = np.stack([np.asarray(val[i]) for i in range(3)], -1)
            v, lt = torch.from_numpy(wi), torch.from_numpy(wo)
            h = torch.nn.functional.normalize(v + lt, dim=-1)
            a = r * r
            f0 = torch.tensor({"conductor": (1.0, 1.0, 1.0), "gold": GOLD, "spec004": (0.04,) * 3}[lobe],
                              dtype=torch.float64)
            f = (ggx_ndf(h[:, 2], a) * visibility(lt[:, 2], v[:, 2], a, "smith-separable") * lt[:, 2])[:, None]
            want = (f * fresnel_schlick((v * h).sum(-1, keepdim=True), f0)).numpy()
            big = want > 1e-3 * want.max()
            out[f"{lobe} r={r}"] = float(np.max(np.abs(got[big] - want[big]) / want[big]))
    return out
