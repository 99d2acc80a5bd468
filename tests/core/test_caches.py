"""The caches of constants: one mechanism (``torchenv._runtime.constant_cache``), all cleared by
``torchenv.clear_caches()``, nothing stored while a graph is captured, and no private torch API in the package."""

from __future__ import annotations

import ast
import importlib
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import torchenv
import torchenv.core.mip as mip
import torchenv.core.sampling as sampling
from torchenv import _runtime
from torchenv._runtime import caches, constant_cache
from torchenv.augment.rotation import rotate_equirect, rotation_from_angles
from torchenv.core.conversion import cube_to_equirect, equirect_to_cube
from torchenv.core.mip import pole_aware_pyramid
from torchenv.core.sampling import CubeSample, cube_sample

PACKAGE = Path(torchenv.__file__).parent
DECORATION = re.compile(r"^\s*@(constant_cache|_device_cache)\(", re.M)
OTHER_CACHE = re.compile(r"^\s*@(functools\.)?(lru_cache|cache)\b", re.M)


def _sources() -> dict[str, str]:
    """``{module name: source}`` of every module of the package."""
    return {".".join(("torchenv", *p.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__"):
            p.read_text() for p in sorted(PACKAGE.rglob("*.py"))}


def _package_caches() -> list:
    return [c for c in caches() if c.__module__.startswith("torchenv.")]


@pytest.fixture
def local_cache():
    """``constant_cache`` for a test's own functions, taken out of the registry afterwards."""
    made = []

    def make(maxsize: int = 4, **kwargs):
        def decorate(fn):
            wrapper = constant_cache(maxsize, **kwargs)(fn)
            made.append(wrapper)
            return wrapper

        return decorate

    yield make
    for wrapper in made:
        _runtime._CACHES.remove(wrapper)


def _workload() -> list[torch.Tensor]:
    """Results of layers that fill the caches: pyramid tables, conversion grids, taps and area weights,
    cube-atlas indices, rotation directions."""
    g = torch.Generator().manual_seed(0)
    equi, cube = torch.rand(1, 3, 32, 64, generator=g), torch.rand(1, 6, 3, 8, 8, generator=g)
    d = torch.randn(1, 5, 5, 3, generator=g)
    rot = rotation_from_angles(torch.tensor([0.3]), torch.tensor([0.2]), torch.tensor([0.1]))
    out = [*pole_aware_pyramid(equi)[1:], cube_sample(cube, d), rotate_equirect(equi[..., :16, :32], rot)]
    for mode in ("bilinear", "area"):
        out += [cube_to_equirect(cube, 16, mode), equirect_to_cube(equi, 8, mode)]
    with torch.no_grad():  # the kernels' tables too, where the kernels run
        out += [cube_to_equirect(cube, 16), equirect_to_cube(equi, 8, "area")]
    return out


# --------------------------------------------------------------------------------------------- clear_caches


def test_clear_caches_empties_every_cache_and_results_stay() -> None:
    torchenv.clear_caches()
    first = _workload()
    held = {c.__qualname__ for c in _package_caches() if c.cache_info().currsize}
    # The pyramid's device and numpy tables, the cube atlas's indices, the conversions' and rotation's tables.
    assert {"_plan", "_plan_cpu", "_dense", "_dense_cpu", "_cube_border_ids", "_cube_atlas_border",
            "_output_dirs"} <= held
    assert len(held) >= 10
    again = _workload()
    assert sum(c.cache_info().hits for c in _package_caches()) > 0  # the second run was served from them
    torchenv.clear_caches()
    assert all(c.cache_info() == (0, 0, c.cache_info().maxsize, 0) for c in caches())
    for a, b, c in zip(first, again, _workload(), strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)


def test_every_cache_of_the_package_is_one_registered_constant_cache() -> None:
    sources = _sources()
    for name, text in sources.items():
        assert not OTHER_CACHE.search(text), name  # no cache outside the registry
        if DECORATION.search(text):
            importlib.import_module(name)
    decorated = sum(len(DECORATION.findall(text)) for text in sources.values())
    assert decorated >= 20 and len(_package_caches()) == decorated
    for fn in (mip._plan, mip._plan_cpu, mip._graph_plan, mip._graph_plan_cpu, mip._dense, mip._dense_cpu,
               sampling._cube_border_ids, sampling._cube_atlas_border):
        assert fn in caches()


def _private(parts: list[str]) -> bool:
    """Whether a dotted torch name (``torch.utils._python_dispatch``) goes through a private part."""
    return parts[:1] == ["torch"] and any(p.startswith("_") and not p.endswith("__") for p in parts[1:])


def _dotted(node: ast.AST) -> list[str]:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    return [node.id, *parts[::-1]] if isinstance(node, ast.Name) else []


def test_no_private_torch_api_in_the_package() -> None:
    """No code of the package reaches into torch's private modules or attributes (prose may name them)."""
    found = []
    for name, text in _sources().items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and node.module:
                uses = [_private([*node.module.split("."), a.name]) for a in node.names]
            elif isinstance(node, ast.Import):
                uses = [_private(a.name.split(".")) for a in node.names]
            elif isinstance(node, ast.Attribute):
                uses = [node.attr == "_version", _private(_dotted(node))]
            else:
                continue
            if any(uses):
                found.append(f"{name}:{node.lineno}: {ast.unparse(node)[:80]}")
    assert found == []


# --------------------------------------------------------------------------------------------- the rules


def test_nothing_is_stored_while_exporting_and_the_program_holds_real_constants() -> None:
    """torch.export: the index tables (built with data-dependent ops) are built outside the tracer, as real
    tensors that become the program's constants; no cache keeps anything of the export."""
    g = torch.Generator().manual_seed(1)
    cube, d = torch.rand(2, 6, 3, 4, 4, generator=g), torch.randn(2, 3, 5, 3, generator=g)
    module = CubeSample("bilinear")
    torchenv.clear_caches()
    program = torch.export.export(module, (cube, d))
    assert sum(c.cache_info().currsize for c in caches()) == 0
    assert program.constants and all(type(t) is torch.Tensor for t in program.constants.values())
    other = torch.rand(2, 6, 3, 4, 4, generator=g)
    torch.testing.assert_close(program.module()(other, d), module(other, d), rtol=0, atol=1e-6)
    torch.export.export(module, (cube, d))  # again, with warm caches from the eager call: the same program
    assert sampling._cube_border_ids.cache_info().currsize == 1


def test_capture_predicate_inference_mode_and_plain_tensors(local_cache) -> None:
    capturing = [False]
    calls = []

    @local_cache(capturing=lambda: capturing[0])
    def table(n: int) -> torch.Tensor:
        calls.append(n)
        return torch.arange(float(n))

    with torch.inference_mode():  # the first call under inference mode stores a normal tensor
        first = table(3)
    assert not first.is_inference() and table(3) is first and calls == [3]
    x = torch.ones(3, requires_grad=True)
    (x * table(3)).sum().backward()  # usable by autograd
    assert torch.equal(x.grad, first)
    capturing[0] = True  # while a graph is captured: built afresh, never stored
    assert table(4) is not table(4) and table.cache_info().currsize == 1 and calls == [3, 4, 4]
    assert table(3) is not first

    class Traced(torch.Tensor):  # a stand-in for a tracer's tensor subclass
        pass

    @dataclass
    class Plan:
        size: int
        weights: torch.Tensor

    @local_cache()
    def odd(kind: str):
        t = torch.zeros(2).as_subclass(Traced)
        return {"tensor": t, "tuple": (torch.zeros(1), t), "plan": Plan(2, t), "numpy": Plan(2, None)}[kind]

    for kind in ("tensor", "tuple", "plan"):
        assert odd(kind) is not odd(kind)
    assert odd("numpy") is odd("numpy") and odd.cache_info().currsize == 1


def test_least_recently_used_out_and_threads(local_cache) -> None:
    calls = []

    @local_cache(maxsize=2)
    def table(n: int) -> torch.Tensor:
        calls.append(n)
        return torch.full((n,), float(n))

    a, b = table(1), table(2)
    assert table(1) is a  # 1 is now the most recent
    table(3)  # evicts 2
    assert table(1) is a and table(2) is not b and table.cache_info()[1:] == (4, 2, 2)
    table.cache_clear()
    results: list = []
    barrier = threading.Barrier(8)

    def work() -> None:
        barrier.wait()
        results.extend(table(5) for _ in range(50))

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    info = table.cache_info()
    assert len(results) == 400 and info.hits + info.misses == 400 and info.currsize == 1
    assert all(r is results[0] for r in results) and table(5) is results[0]  # racing builds: the first stored
