"""Any roughness as accurate as a stored one: the default levels of ``SpecularPrefilter()`` against the exact GGX
integral (:func:`torchenv.testing.ggx.reference_specular`) of a sun-and-sky map, at every roughness.

The sweep (0 to 1 in steps of 0.025, and the midpoints in the interpolation variable between the default levels)
is held to the accuracy of the levels themselves: each roughness within 2 dB of the worse of the two stored levels
around it. The reference is cached per roughness for the module (about 70 of them); its node counts are reduced
to what the small direction set needs, and checked against the full ones below.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchenv.light.specular import (
    DEFAULT_ROUGHNESS,
    LEVEL_ALPHA0,
    PrefilteredSpecular,
    SpecularPrefilter,
    level_variable,
    specular_prefilter,
    specular_sample,
)
from torchenv.testing.ggx import reference_specular, sample_directions, sun_sky_map
from torchenv.testing.reference import psnr

F64 = torch.float64
HEIGHT = 128
# A quarter of the 12 x 24 grid, then the poles, the seam, the sun and the directions around it (all of them: they
# carry the error of a narrow lobe).
_ALL = sample_directions()
DIRS = torch.cat([_ALL[:288:4], _ALL[288:]])
_NODES = dict(n_psi=32, n_phi=32, n_sun=16, degree=384)
_REF: dict[float, torch.Tensor] = {}


def _ref(r: float) -> torch.Tensor:
    key = round(r, 9)
    if key not in _REF:
        _REF[key] = reference_specular(DIRS, r, **_NODES)
    return _REF[key]


def _db(p: PrefilteredSpecular, r: float) -> float:
    got = specular_sample(p, DIRS.float().view(1, 1, -1, 3), r)[0, :, 0].T.double()
    ref = _ref(r)
    return psnr(got, ref, peak=float(ref.max()))


def _midpoints(values: tuple[float, ...]) -> list[float]:
    """The roughness halfway in :func:`level_variable` between consecutive stored values."""
    s = [level_variable(v) for v in values]
    return [math.sqrt(math.exp((a + b) / 2) - LEVEL_ALPHA0) for a, b in zip(s, s[1:], strict=False)]


def _margins(p: PrefilteredSpecular) -> list[tuple[float, float, float]]:
    """``(r, dB at r, bar)`` over the sweep; the bar: the worse stored level around ``r``, less 2 dB."""
    values = p.roughness
    stored = [_db(p, v) for v in values]
    out = []
    for r in sorted({round(0.025 * i, 9) for i in range(41)} | set(_midpoints(values))):
        k = min(max(i for i, v in enumerate(values) if v <= r + 1e-12), len(values) - 2)
        out.append((r, _db(p, r), min(stored[k], stored[k + 1]) - 2.0))
    return out


@pytest.fixture(scope="module")
def sky() -> torch.Tensor:
    return sun_sky_map(HEIGHT).float()


def test_reference_nodes_converged() -> None:
    """The reduced node counts against twice as many, at small roughness too (the lobe far inside the sun)."""
    for r in (0.0125, 0.062, 0.3, 1.0):
        a = _ref(r)
        b = reference_specular(DIRS, r, n_psi=64, n_phi=64, n_sun=32, degree=512)
        assert float((a - b).abs().max()) <= 1e-7 * float(b.abs().max()), r


def test_default_levels_uniform_in_the_level_variable() -> None:
    s0, s1 = level_variable(0.0), level_variable(1.0)
    n = len(DEFAULT_ROUGHNESS) - 1
    want = [math.sqrt(math.exp(s0 + (s1 - s0) * k / n) - LEVEL_ALPHA0) for k in range(n + 1)]
    assert DEFAULT_ROUGHNESS[0] == 0.0 and DEFAULT_ROUGHNESS[-1] == 1.0
    # The same up to the cancellation in sqrt(exp(s) - alpha0) near r = 0; the steps in s equal (the fast index).
    assert max(abs(a - b) for a, b in zip(DEFAULT_ROUGHNESS, want, strict=True)) < 1e-8
    steps = [level_variable(b) - level_variable(a) for a, b in zip(DEFAULT_ROUGHNESS, DEFAULT_ROUGHNESS[1:],
                                                                    strict=False)]
    assert max(steps) - min(steps) <= 1e-12 * max(steps)
    # As the conventions list them.
    assert [round(v, 3) for v in DEFAULT_ROUGHNESS] == [0.0, 0.062, 0.097, 0.13, 0.165, 0.205, 0.25, 0.301, 0.36,
                                                         0.429, 0.51, 0.605, 0.716, 0.846, 1.0]


def test_any_roughness_as_accurate_as_a_stored_one(sky: torch.Tensor) -> None:
    p = SpecularPrefilter()(sky)
    assert p.roughness == DEFAULT_ROUGHNESS
    rows = _margins(p)
    bad = [f"r={r:.4f}: {got:.1f} dB < {bar:.1f}" for r, got, bar in rows if got < bar]
    assert not bad, bad
    # Every r also within 2 dB of the worst stored level (a bar the old six levels missed by 25 dB at r = 0.3).
    worst_stored = min(bar for _, _, bar in rows)
    assert min(got for _, got, _ in rows) >= worst_stored


def test_the_sweep_tells_old_levels_apart(sky: torch.Tensor) -> None:
    """The same criterion for six levels linear in r (the spacing 0.2): missed by far at r = 0.3 (a blend of
    two lobe widths is not the lobe in between)."""
    p = specular_prefilter(sky, (0.0, 0.2, 0.4, 0.6, 0.8, 1.0))
    worst = min(got - bar for _, got, bar in _margins(p))
    assert worst < -10.0, worst


def test_level_index_graph_form_matches_eager(monkeypatch) -> None:
    """The graph form of the level index (clamped ramps, no bucketize: ONNX) is the eager one, values and float64
    gradients, at the default levels, at the levels themselves, between them and at the ends; a number gives the
    same as a tensor."""
    import torchenv.light.specular as spec

    rounded = tuple(round(v, 3) for v in DEFAULT_ROUGHNESS)  # not uniform in s: bucketize, and ramps in graphs
    r = torch.cat([torch.linspace(0, 1, 97, dtype=F64), torch.tensor(DEFAULT_ROUGHNESS + rounded, dtype=F64)])
    x = torch.tensor([0.01, 0.08, 0.3, 0.55, 0.97], dtype=F64, requires_grad=True)  # not at a level (kinks)
    for values in (DEFAULT_ROUGHNESS, rounded):
        monkeypatch.undo()
        eager = spec._level_index(r, values).clamp(0, len(values) - 1)  # the lookup clamps
        # At a stored level the index is that level's; midway in s between two levels, half a level.
        at = spec._level_index(torch.tensor(values, dtype=F64), values)
        assert torch.allclose(at, torch.arange(len(values), dtype=F64), atol=1e-12)
        mid = _midpoints(values)
        assert torch.allclose(spec._level_index(torch.tensor(mid, dtype=F64), values),
                              torch.arange(len(mid), dtype=F64) + 0.5, atol=1e-12)
        assert all(abs(min(spec._level_index(float(v), values), len(values) - 1) - float(e)) < 1e-12
                   for v, e in zip(r.tolist(), eager.tolist(), strict=True))
        assert torch.autograd.gradcheck(lambda t, v=values: spec._level_index(t, v), (x,))
        monkeypatch.setattr(spec, "capturing_graph", lambda: True)
        assert torch.allclose(spec._level_index(r, values).clamp(0, len(values) - 1), eager, atol=1e-12)
        assert torch.autograd.gradcheck(lambda t, v=values: spec._level_index(t, v), (x,))
