"""Spherical harmonics: the basis against scipy and the closed forms, projection exactness, evaluation paths.

References are independent of the code under test: scipy's complex ``sph_harm_y`` (with its Condon-Shortley
phase removed), numpy's Legendre polynomials for band-limited maps (zonal harmonics ``P_l(a . w)`` about random
axes) and hand-integrated coefficients.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch
from numpy.polynomial import legendre

import torchenv.light.sh as sh_module
from torchenv._kernels import native
from torchenv.core.finite import NonFiniteError
from torchenv.core.geometry import equirect_dirs
from torchenv.light import sh_basis, sh_count, sh_eval, sh_index, sh_project
from torchenv.light.sh import fejer_weights

scipy_special = pytest.importorskip("scipy.special")

NAN, INF = float("nan"), float("inf")
# Poles, the seam (-X with both signs of zero), +X, the axes: (8, 3).
EDGES = torch.tensor(
    [(0, 1, 0), (0, -1, 0), (-1, 0, 0.0), (-1, 0, -0.0), (-2, 0.5, 0.0), (1, 0, 0), (0, 0, 1), (0, 0, -1)],
    dtype=torch.float64,
)


def _dirs(gen: torch.Generator, n: int = 64) -> torch.Tensor:
    """``(n + 8, 3)`` unit float64 directions: the edge cases, then random ones."""
    d = torch.cat([EDGES, torch.randn(n, 3, generator=gen, dtype=torch.float64)])
    return d / d.norm(dim=-1, keepdim=True)


def _scipy_basis(d: torch.Tensor, order: int) -> np.ndarray:
    """Real SH (+Y polar axis, azimuth atan2(z, x), no Condon-Shortley phase) from scipy's complex ones."""
    x, y, z = d.numpy().T
    theta = np.arccos(np.clip(y, -1, 1))
    phi = np.arctan2(z, x)
    out = []
    for l in range(order + 1):  # noqa: E741
        for m in range(-l, l + 1):
            ylm = scipy_special.sph_harm_y(l, abs(m), theta, phi) * (-1) ** abs(m)  # phase removed
            out.append(math.sqrt(2) * ylm.real if m > 0 else math.sqrt(2) * ylm.imag if m < 0 else ylm.real)
    return np.stack(out, -1)


def _zonal_env(gen: torch.Generator, order: int):
    """A band-limited radiance of degree ``order``: ``sum_l alpha_l P_l(a_l . w)`` (float64 closed form)."""
    axes = torch.randn(order + 1, 3, generator=gen, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    alpha = torch.rand(order + 1, generator=gen, dtype=torch.float64) + 0.5

    def env(d: torch.Tensor) -> torch.Tensor:
        d = d / d.norm(dim=-1, keepdim=True)
        out = torch.zeros(d.shape[:-1], dtype=torch.float64)
        for l in range(order + 1):  # noqa: E741
            coef = np.zeros(l + 1)
            coef[l] = 1.0
            t = (d @ axes[l]).numpy()
            out = out + alpha[l] * torch.from_numpy(legendre.legval(t, coef))
        return out

    return env


def _map_of(env, height: int, dtype=torch.float64) -> torch.Tensor:
    """``(1, 1, H, 2H)``: ``env`` at the texel centres."""
    return env(equirect_dirs(height, dtype=torch.float64))[None, None].to(dtype)


# ------------------------------------------------------------------------------------------------- basis


def test_basis_matches_scipy_up_to_order_8() -> None:
    d = _dirs(torch.Generator().manual_seed(0))
    np.testing.assert_allclose(sh_basis(d, 8).numpy(), _scipy_basis(d, 8), rtol=0, atol=1e-12)


def test_basis_formulas_of_the_docstring() -> None:
    """The l <= 2 table of docs/conventions.md, typed in by hand."""
    d = _dirs(torch.Generator().manual_seed(1))
    x, y, z = d.unbind(-1)
    pi = math.pi
    want = torch.stack([
        torch.full_like(x, 0.5 / math.sqrt(pi)),
        math.sqrt(3 / (4 * pi)) * z, math.sqrt(3 / (4 * pi)) * y, math.sqrt(3 / (4 * pi)) * x,
        math.sqrt(15 / (4 * pi)) * x * z, math.sqrt(15 / (4 * pi)) * y * z,
        math.sqrt(5 / (16 * pi)) * (3 * y * y - 1), math.sqrt(15 / (4 * pi)) * x * y,
        math.sqrt(15 / (16 * pi)) * (x * x - z * z),
    ], -1)
    torch.testing.assert_close(sh_basis(d, 2), want, rtol=0, atol=1e-14)
    # sh_eval of a unit coefficient is the basis function (both evaluation paths: orders 2 and 3).
    for order in (2, 3):
        coeffs = torch.eye(sh_count(order), dtype=torch.float64)[None]  # C = K channels, one basis each
        got = sh_eval(coeffs, d.view(1, 1, -1, 3))[0, :9, 0].T
        torch.testing.assert_close(got, want, rtol=0, atol=1e-14)


def test_index_and_count() -> None:
    assert [sh_index(l, m) for l in range(3) for m in range(-l, l + 1)] == list(range(9))  # noqa: E741
    assert sh_count(0) == 1 and sh_count(8) == 81
    for bad in ((1, 2), (-1, 0), (True, 0), (1.0, 0)):
        with pytest.raises(ValueError, match="l >= 0"):
            sh_index(*bad)


def test_basis_scale_invariant_and_degenerate_dirs() -> None:
    d = _dirs(torch.Generator().manual_seed(2), 8)
    ref = sh_basis(d, 4)
    for scale in (1e-30, 3.0, 1e30):
        torch.testing.assert_close(sh_basis(d * scale, 4), ref, rtol=0, atol=1e-12)
    bad = torch.tensor([(0.0, 0, 0), (NAN, 0, 0), (INF, 1, 0), (0, -INF, 0)], dtype=torch.float64)
    north = sh_basis(torch.tensor([0.0, 1, 0], dtype=torch.float64), 4)
    torch.testing.assert_close(sh_basis(bad, 4), north.expand(4, -1), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------- projection


def test_fejer_weights_exact_for_polynomials() -> None:
    for n in (1, 2, 5, 16, 33):
        w = fejer_weights(n)
        x = torch.cos((torch.arange(n, dtype=torch.float64) + 0.5) * math.pi / n)
        assert bool((w > 0).all())
        for k in range(n):
            exact = 2.0 / (k + 1) if k % 2 == 0 else 0.0
            assert abs(float((w * x**k).sum()) - exact) < 1e-14, (n, k)


@pytest.mark.parametrize("order", [2, 8])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_roundtrip_band_limited_512(order: int, dtype: torch.dtype) -> None:
    """sh_eval(sh_project(E)) of a band-limited E (degree <= order) at 512 x 1024: <= 1e-4 relative."""
    gen = torch.Generator().manual_seed(order)
    env = _zonal_env(gen, order)
    coeffs = sh_project(_map_of(env, 512, dtype), order)
    assert coeffs.shape == (1, 1, sh_count(order)) and coeffs.dtype == dtype
    d = _dirs(gen, 200)
    got = sh_eval(coeffs, d.to(dtype).view(1, 1, -1, 3))[0, 0, 0].double()
    want = env(d)
    assert float((got - want).abs().max() / want.abs().max()) <= 1e-4
    if dtype == torch.float64:  # the quadrature is exact: only rounding is left
        assert float((got - want).abs().max() / want.abs().max()) <= 1e-12


def test_projection_exact_down_to_2_order_plus_1_rows() -> None:
    gen = torch.Generator().manual_seed(3)
    env = _zonal_env(gen, 8)
    d = _dirs(gen, 50)
    for height in (17, 18, 40):
        got = sh_eval(sh_project(_map_of(env, height), 8), d.view(1, 1, -1, 3))[0, 0, 0]
        assert float((got - env(d)).abs().max()) < 1e-12, height


def test_projection_orthonormality() -> None:
    """Projecting each basis function's map gives the identity (32 rows are exact for order 8 products)."""
    d = equirect_dirs(32, dtype=torch.float64)
    maps = sh_basis(d, 8).permute(2, 0, 1).unsqueeze(0)  # (1, 81, 32, 64)
    torch.testing.assert_close(sh_project(maps, 8)[0], torch.eye(81, dtype=torch.float64), rtol=0, atol=1e-13)


def test_projection_of_max_y_converges_to_hand_integrals() -> None:
    """L = max(0, y): c_00 = sqrt(pi)/2, c_10 = sqrt(3/(4pi)) 2pi/3, c_20 = sqrt(5/(16pi)) pi/2, the rest 0.

    Its kink (at a row edge) leaves the point-sample quadrature an O(1 / H^2) error: a quarter per doubling.
    """
    want = torch.zeros(9, dtype=torch.float64)
    want[0] = math.sqrt(math.pi) / 2
    want[2] = math.sqrt(3 / (4 * math.pi)) * 2 * math.pi / 3
    want[6] = math.sqrt(5 / (16 * math.pi)) * math.pi / 2
    err = []
    for height in (64, 128, 256):
        lmap = equirect_dirs(height, dtype=torch.float64)[..., 1].clamp_min(0)[None, None]
        err.append(float((sh_project(lmap, 2)[0, 0] - want).abs().max()))
    assert 3.8 < err[0] / err[1] < 4.2 and 3.8 < err[1] / err[2] < 4.2
    assert err[2] < 2e-5


def test_constant_map_any_size() -> None:
    for height in (1, 2, 3, 8):
        c = sh_project(torch.full((2, 3, height, 2 * height), 2.5, dtype=torch.float64), 1 if height < 3 else 2)
        torch.testing.assert_close(c[..., 0], torch.full((2, 3), 2.5 * 2 * math.sqrt(math.pi), dtype=torch.float64))
        assert float(c[..., 1:].abs().max()) < 1e-14


def test_projection_linear_batched_noncontiguous_negative() -> None:
    gen = torch.Generator().manual_seed(4)
    a = torch.randn(3, 2, 8, 16, generator=gen, dtype=torch.float64)  # negative texels are fine
    b = torch.randn(3, 2, 8, 16, generator=gen, dtype=torch.float64)
    ca, cb = sh_project(a, 3), sh_project(b, 3)
    torch.testing.assert_close(sh_project(2 * a - b, 3), 2 * ca - cb)
    torch.testing.assert_close(sh_project(a[1:2], 3), ca[1:2])  # batch entries independent
    wide = torch.randn(3, 2, 8, 32, generator=gen, dtype=torch.float64)[..., ::2]  # strided columns
    torch.testing.assert_close(sh_project(wide, 3), sh_project(wide.contiguous(), 3))
    flipped = a.permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)
    torch.testing.assert_close(sh_project(flipped, 3), ca)


def test_projection_dtypes_and_empty_batch() -> None:
    x = torch.rand(1, 3, 8, 16)
    assert sh_project(x.half(), 2).dtype == torch.float16
    torch.testing.assert_close(sh_project(x.half(), 2).float(), sh_project(x.half().float(), 2), rtol=1e-3, atol=1e-3)
    assert sh_project(torch.rand(0, 3, 8, 16), 2).shape == (0, 3, 9)


def test_projection_errors() -> None:
    x = torch.rand(1, 3, 8, 16)
    for bad in (-1, 1.5, True, "2", None):
        with pytest.raises(ValueError, match=r"order must be an int in \[0, 1000\]"):
            sh_project(x, bad)
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        sh_project(torch.rand(1, 3, 8, 15))
    with pytest.raises(ValueError, match=r"\(B, C, H, 2H\)"):
        sh_project(torch.rand(3, 8, 16))
    with pytest.raises(TypeError, match="floating"):
        sh_project(torch.ones(1, 3, 8, 16, dtype=torch.int32))
    x[0, 1, 2, 3] = NAN
    x[0, 0, 0, 0] = INF
    with pytest.raises(NonFiniteError, match="1 NaN and 1 inf"):
        sh_project(x)


# --------------------------------------------------------------------------------------------- evaluation


def test_eval_broadcasts_batches() -> None:
    gen = torch.Generator().manual_seed(5)
    coeffs = torch.randn(3, 2, 9, generator=gen)
    dirs = torch.randn(3, 4, 5, 3, generator=gen)
    out = sh_eval(coeffs, dirs)
    assert out.shape == (3, 2, 4, 5)
    for j in range(3):
        torch.testing.assert_close(sh_eval(coeffs[j:j + 1], dirs[j:j + 1])[0], out[j])
        torch.testing.assert_close(sh_eval(coeffs[j:j + 1], dirs)[j], out[j])  # one expansion, many images
        torch.testing.assert_close(sh_eval(coeffs, dirs[j:j + 1])[j], out[j])  # many expansions, one image
    assert sh_eval(coeffs[:0], dirs[:1]).shape == (0, 2, 4, 5)
    assert sh_eval(coeffs[:1], dirs[:0]).shape == (0, 2, 4, 5)
    assert sh_eval(coeffs, dirs[:, :0]).shape == (3, 2, 0, 5)


def test_eval_noncontiguous_and_dtypes() -> None:
    gen = torch.Generator().manual_seed(6)
    coeffs = torch.randn(2, 9, 3, generator=gen).transpose(1, 2)  # (2, 3, 9), strided
    dirs = torch.randn(2, 3, 6, 10, generator=gen)[:, :, ::2, 1:4]  # (2, 3, 3, 3), strided
    want = sh_eval(coeffs.contiguous(), dirs.contiguous())
    torch.testing.assert_close(sh_eval(coeffs, dirs), want)
    assert sh_eval(coeffs.half(), dirs).dtype == torch.float16
    assert sh_eval(coeffs.double(), dirs).dtype == torch.float64  # directions follow the coefficients


@pytest.mark.parametrize("order", [0, 1, 2, 4])
def test_eval_paths_agree(monkeypatch, order: int) -> None:
    """Chunked, lean (no autograd), general (autograd) and degenerate-direction chunks give the same values."""
    gen = torch.Generator().manual_seed(7 + order)
    coeffs = torch.randn(2, 3, sh_count(order), generator=gen, dtype=torch.float64)
    dirs = torch.randn(2, 7, 9, 3, generator=gen, dtype=torch.float64)
    dirs[0, 0, 0] = 0.0
    dirs[1, 3, 4] = NAN
    dirs[1, 5] *= 1e-30  # tiny and huge vectors take the guarded path in their chunk
    dirs[0, 6] *= 1e30
    unit = dirs / dirs.norm(dim=-1, keepdim=True)
    unit[0, 0, 0] = torch.tensor([0.0, 1, 0])
    unit[1, 3, 4] = torch.tensor([0.0, 1, 0])
    want = torch.einsum("bck,bhwk->bchw", coeffs, sh_basis(unit, order))
    torch.testing.assert_close(sh_eval(coeffs, dirs), want, rtol=0, atol=1e-12)
    monkeypatch.setattr(sh_module, "_CHUNK", 5)
    torch.testing.assert_close(sh_eval(coeffs, dirs), want, rtol=0, atol=1e-12)
    c = coeffs.clone().requires_grad_()
    torch.testing.assert_close(sh_eval(c, dirs).detach(), want, rtol=0, atol=1e-12)
    torch.testing.assert_close(sh_eval(coeffs.float(), dirs.float()).double(), want, rtol=0, atol=1e-5)
    with native.disabled():  # float32 on the torch path too (above: the fused kernel where it is built)
        torch.testing.assert_close(sh_eval(coeffs.float(), dirs.float()).double(), want, rtol=0, atol=1e-5)


@pytest.mark.parametrize("order", [0, 1, 2])
def test_eval_float32_at_the_extremes_of_the_float_range(order: int) -> None:
    """Subnormal, huge and infinite float32 directions: the unit vector's value, or +Y (kernel and torch path)."""
    gen = torch.Generator().manual_seed(3)
    coeffs = torch.randn(1, 2, sh_count(order), generator=gen)
    d = torch.tensor([[1e-40, 2e-41, -3e-40], [3e38, -3e38, 1e38], [0.0, 0.0, 0.0], [math.inf, 0.0, 1.0],
                      [1e-45, 0.0, 0.0], [-0.0, -1e-44, 0.0]]).view(1, 1, 6, 3)
    unit = d.double() / d.double().norm(dim=-1, keepdim=True)
    unit[0, 0, 2:4] = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    want = torch.einsum("bck,bhwk->bchw", coeffs.double(), sh_basis(unit, order))
    for off in (False, True):
        with native.disabled() if off else contextlib.nullcontext():
            got = sh_eval(coeffs, d)
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got.double(), want, rtol=0, atol=1e-5)


def test_eval_errors() -> None:
    dirs = torch.randn(1, 2, 2, 3)
    with pytest.raises(ValueError, match=r"\(order \+ 1\)\*\*2"):
        sh_eval(torch.zeros(1, 3, 8), dirs)
    with pytest.raises(ValueError, match=r"\(B, C, \(order \+ 1\)\*\*2\)"):
        sh_eval(torch.zeros(3, 9), dirs)
    with pytest.raises(ValueError, match=r"\(B, h, w, 3\)"):
        sh_eval(torch.zeros(1, 3, 9), torch.randn(1, 2, 3))
    with pytest.raises(ValueError, match="batch 3 does not match"):
        sh_eval(torch.zeros(2, 3, 9), torch.randn(3, 2, 2, 3))
    with pytest.raises(TypeError, match="floating"):
        sh_eval(torch.zeros(1, 3, 9, dtype=torch.int64), dirs)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        sh_basis(torch.randn(4, 2))


# ------------------------------------------------------------------------------------------------ gradients


def test_gradcheck_project() -> None:
    x = torch.rand(2, 2, 3, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: sh_project(t, 2), (x,))


@pytest.mark.parametrize("order", [2, 3])
def test_gradcheck_eval(order: int) -> None:
    gen = torch.Generator().manual_seed(8)
    coeffs = torch.randn(2, 2, sh_count(order), generator=gen, dtype=torch.float64, requires_grad=True)
    dirs = torch.randn(2, 3, 2, 3, generator=gen, dtype=torch.float64)
    dirs[0, 0, 0] = torch.tensor([0.0, 2.0, 0.0])  # a pole
    dirs[0, 0, 1] = torch.tensor([-1.0, 0.0, 0.0])  # the seam
    dirs.requires_grad_()
    assert torch.autograd.gradcheck(sh_eval, (coeffs, dirs))


def test_gradients_finite_at_degenerate_dirs() -> None:
    coeffs = torch.randn(1, 1, 16, dtype=torch.float64, requires_grad=True)
    dirs = torch.tensor([[[[0.0, 0, 0], [NAN, 1, 0], [0, 1, 0], [0, -1e-30, 0], [INF, 0, 0]]]], dtype=torch.float64,
                        requires_grad=True)
    sh_eval(coeffs, dirs).sum().backward()
    assert bool(torch.isfinite(dirs.grad).all()) and bool(torch.isfinite(coeffs.grad).all())
    assert float(dirs.grad[0, 0, [0, 1, 4]].abs().max()) == 0.0


# ------------------------------------------------------------------------------------------------ high orders


def _edge_dirs(dtype: torch.dtype) -> torch.Tensor:
    """Unit directions at the poles, next to them (1e-3 rad), on the equator and the seam, and random ones."""
    gen = torch.Generator().manual_seed(21)
    d = torch.randn(12, 3, generator=gen, dtype=torch.float64)
    d[:6] = torch.tensor([[0, 1, 0], [0, -1, 0], [1e-3, 1, 0], [0, -1, 1e-3], [1, 0, 0], [-1, 0, 1e-7]],
                         dtype=torch.float64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def test_addition_theorem_high_order() -> None:
    """``sum_m Y_lm(a) Y_lm(b) = (2l + 1) / 4pi P_l(a . b)`` for every band up to order 200 (float64 closed form:
    nothing lost or overflowed where the unnormalised Legendre part exceeds float32's range)."""
    order = 200
    d = _edge_dirs(torch.float64)
    y = sh_basis(d, order)
    cos_g = (d @ d.T).clamp(-1, 1).numpy()
    for l in (0, 1, 50, 185, 190, 199, 200):  # noqa: E741
        band = y[:, l * l:(l + 1) ** 2]
        ref = (2 * l + 1) / (4 * math.pi) * legendre.legval(cos_g, [0] * l + [1])
        # float64 rounding of 2l + 1 products of an l-step recurrence, relative to the band's size
        tol = (2 * l + 1) * max(l, 1) * 2.2e-16 * (2 * l + 1) / (4 * math.pi)
        assert np.abs((band @ band.T).numpy() - ref).max() < tol, l


@pytest.mark.parametrize("order", [189, 190, 200])
def test_eval_float32_high_order(order: int) -> None:
    """float32 at the orders where the Legendre part leaves float32's range (NaN from 190 on before): finite
    and equal to the float64 evaluation of the same inputs to float32 rounding of the sum."""
    gen = torch.Generator().manual_seed(order)
    c = torch.randn(1, 2, sh_count(order), generator=gen)
    d = _edge_dirs(torch.float32).view(1, 3, 4, 3)
    got = sh_eval(c, d)
    assert torch.isfinite(got).all()
    ref = sh_eval(c.double(), d.double())
    # float32 rounding of each basis value and of the K-term sum: eps32 K relative to sum |c_k Y_k|
    basis = sh_basis(d.double(), order)  # (1, 3, 4, K)
    bound = torch.einsum("bck,bhwk->bchw", c.double().abs(), basis.abs()) * sh_count(order) * 6e-8
    assert ((got.double() - ref).abs() <= bound).all()
    b32 = sh_basis(d, order)
    assert torch.isfinite(b32).all()
    assert ((b32.double() - basis).abs() <= 6e-8 * basis.abs().clamp_min(1)).all()


def test_order_bound() -> None:
    with pytest.raises(ValueError, match=r"order must be an int in \[0, 1000\], got 1001"):
        sh_project(torch.rand(1, 1, 4, 8), 1001)
    with pytest.raises(ValueError, match="orders up to 1000"):
        sh_eval(torch.zeros(1, 1, 1002 ** 2), torch.randn(1, 1, 1, 3))


# ------------------------------------------------------------------------------------------------ near float max


def _huge_maps() -> list[torch.Tensor]:
    """float32 maps with texels of 3e38 (float32's largest is 3.4e38): one texel, one whole row."""
    one = torch.ones(1, 2, 16, 32)
    one[0, :, 5, 7] = 3e38
    row = torch.ones(1, 2, 16, 32)
    row[0, :, 8] = 3e38
    return [one, row]


@pytest.mark.parametrize("order", [2, 8])
def test_project_near_float_max(order: int) -> None:
    """Sums of 3e38 texels overflowed (inf, NaN from inf - inf): the coefficients and their evaluation are
    finite and as accurate (against float64) as those of the same map scaled down to ordinary values by 2^-100
    (exact); coefficients beyond float32's range are refused, naming the range."""
    d = torch.randn(1, 3, 5, 3, generator=torch.Generator().manual_seed(order))

    def errors(x: torch.Tensor) -> tuple[float, float]:
        got, ref = sh_project(x, order), sh_project(x.double(), order)
        assert torch.isfinite(got).all()
        e, e_ref = sh_eval(got, d), sh_eval(got.double(), d.double())
        assert torch.isfinite(e).all()
        return float((got.double() - ref).abs().max()), float((e.double() - e_ref).abs().max())

    for x in _huge_maps():
        huge, ordinary = errors(x), errors(x * 2.0**-100)
        for a, b in zip(huge, ordinary, strict=True):
            assert a <= 1.01 * b * 2.0**100 + 1e-30, (a, b * 2.0**100)
    with pytest.raises(ValueError, match=r"beyond the torch.float32 range .*largest texel is 3e\+38"):
        sh_project(torch.full((1, 1, 8, 16), 3e38), order)  # c_0 = 3e38 sqrt(4 pi) = 1.06e39


def test_eval_near_float_max() -> None:
    c = torch.zeros(1, 1, 9)
    c[0, 0, [0, 2]] = 3e38  # 0.28 c_0 + 0.49 c_2 y: up to 2.3e38, partial sums near the range
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]).view(1, 1, 3, 3)
    got = sh_eval(c, d)
    assert torch.isfinite(got).all()
    # As accurate as the same coefficients at an ordinary scale (2^-100: exact).
    err = (got.double() - sh_eval(c.double(), d.double())).abs().max()
    small = c * 2.0**-100
    err_small = (sh_eval(small, d).double() - sh_eval(small.double(), d.double())).abs().max() * 2.0**100
    assert err <= 1.01 * err_small + 1e-30
    with pytest.raises(ValueError, match="exceed the torch.float32 range"):
        sh_eval(torch.full((1, 1, 9), 3e38), d)  # 1.4 x 3e38 at +Y
