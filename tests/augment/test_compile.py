"""``torch.compile`` of the layers that are to compile (issue 10): ``RadialSample``, ``CubeToEquirect``,
``EquirectRotation`` and ``RandomEquirectRotation``, on tiny inputs.

Two properties each: the whole call compiles as one graph (``fullgraph=True``) and gives the eager result; and
the graph calls the fused CPU kernel as a ``torchenv`` custom operator rather than tracing the torch path
(``grid_sample``). The ``aot_eager`` backend runs Dynamo and AOTAutograd over fake tensors (the custom ops'
fake implementations included) without inductor's code generation, which would cost seconds per graph and adds
nothing for an opaque kernel call.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import Tensor, nn

from torchenv._kernels import native as _native
from torchenv.augment import EquirectRotation, RandomEquirectRotation, rotation_from_angles
from torchenv.core.conversion import CubeToEquirect
from torchenv.core.sampling import RadialSample

_NEEDS_KERNELS = pytest.mark.skipif(not _native.available(), reason="the CPU kernels are off or cannot be built")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rotation() -> Tensor:
    return rotation_from_angles(torch.tensor([30.0]), torch.tensor([-20.0]), torch.tensor([10.0]))


class _ReplayedRotation(nn.Module):
    """``RandomEquirectRotation`` on a fixed draw (``params=``): the same result eagerly and compiled."""

    def __init__(self, x: Tensor) -> None:
        super().__init__()
        self.aug = RandomEquirectRotation(yaw=180.0, pitch=30.0, p=1.0)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            self.aug(x)
        self.params = self.aug._params

    def forward(self, x: Tensor) -> Tensor:
        return self.aug(x, params=self.params)


# name -> (module factory from the inputs, inputs)
CASES: dict[str, tuple[Callable[..., nn.Module], Callable[[], tuple[Tensor, ...]]]] = {
    "RadialSample": (lambda *x: RadialSample(),
                     lambda: (torch.rand(1, 3, 8, 16, generator=_gen(1)), torch.randn(1, 4, 5, 3, generator=_gen(2)))),
    "CubeToEquirect": (lambda *x: CubeToEquirect(4), lambda: (torch.rand(1, 6, 3, 4, 4, generator=_gen(3)),)),
    "EquirectRotation": (lambda *x: EquirectRotation(_rotation()),
                         lambda: (torch.rand(2, 3, 8, 16, generator=_gen(4)),)),
    "RandomEquirectRotation": (_ReplayedRotation, lambda: (torch.rand(2, 3, 8, 16, generator=_gen(5)),)),
}


@pytest.fixture(autouse=True)
def _fresh_compiler():
    torch.compiler.reset()
    yield
    torch.compiler.reset()


@pytest.mark.parametrize("name", CASES)
def test_compiles_to_one_graph_and_equals_eager(name):
    make, inputs = CASES[name]
    x = inputs()
    module = make(*x)
    with torch.no_grad():
        want = module(*x)
        got = torch.compile(module, fullgraph=True, backend="aot_eager")(*x)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


@_NEEDS_KERNELS
@pytest.mark.parametrize("name", CASES)
def test_the_compiled_graph_calls_the_torchenv_kernel(name):
    make, inputs = CASES[name]
    x = inputs()
    graphs = []

    def record(gm: torch.fx.GraphModule, example_inputs):
        graphs.append(gm)
        return gm.forward

    with torch.no_grad():
        torch.compile(make(*x), fullgraph=True, backend=record)(*x)
    targets = [n.target for gm in graphs for n in gm.graph.nodes if n.op == "call_function"]
    assert any(getattr(t, "namespace", None) == "torchenv" for t in targets), targets
    assert not any("grid_sample" in str(t) for t in targets), targets
