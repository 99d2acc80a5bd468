"""The kernels as torch operators: opcheck, checked C calls, the one dispatch predicate, and graph capture.

``torch.compile`` (fullgraph) and ``torch.export`` run the kernels as custom operators; jit tracing and ONNX
export take the torch definition (ONNX: tests/app/test_onnx.py).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchenv._kernels import bindings, dispatch, native, ops, tables
from torchenv.augment import EquirectRotation, RandomEquirectRotation, rotation_from_angles
from torchenv.core.conversion import CubeToEquirect
from torchenv.core.sampling import RadialSample, pad_equirect, prepare_texture

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")


def _calls(*names: str) -> dict[str, int]:
    return {n: native.library().functions[n].calls for n in names}


def _ran(before: dict[str, int]) -> dict[str, int]:
    """How often each kernel of ``before`` ran since."""
    now = _calls(*before)
    return {n: now[n] - before[n] for n in before}


# --------------------------------------------------------------------------------------------- opcheck


def _op_samples() -> list:
    g = torch.Generator().manual_seed(0)
    tex, d = torch.rand(2, 3, 5, 10, generator=g), torch.randn(2, 4, 6, 3, generator=g)
    env = prepare_texture([torch.rand(2, 3, 8, 16, generator=g), torch.rand(2, 3, 4, 8, generator=g)])
    table = torch.tensor(env.layout, dtype=torch.float32)
    rot = rotation_from_angles(torch.tensor([30.0, 5.0]), torch.tensor([10.0, 3.0]), torch.tensor([0.0, 1.0]))
    c, s, h = 3, 5, 4
    return [
        pytest.param(ops.equirect_sample, (tex, d, "nearest"), id="equirect_sample-nearest"),
        pytest.param(ops.equirect_sample, (tex[:1], d, "bilinear"), id="equirect_sample-broadcast"),
        pytest.param(ops.atlas_sample, (pad_equirect(tex), torch.tensor([[0.0, 0.0, 10.0, 5.0]]), d, "bilinear",
                                        None, 0.0, 0.0), id="atlas_sample-bilinear"),
        pytest.param(ops.atlas_sample, (env.atlas, table, d, "linear-mipmap-linear",
                                        torch.rand(2, 4, 6, generator=g), 0.0, 0.25), id="atlas_sample-trilinear"),
        pytest.param(ops.atlas_sample, (env.atlas, table, d, "linear-mipmap-nearest", None, 0.7, 0.0),
                     id="atlas_sample-mip-nearest"),
        pytest.param(ops.equirect_rotate, (torch.rand(2, c, 8, 16, generator=g), rot, "bilinear", "rotation_strata",
                                           [8, 2]), id="equirect_rotate"),
        pytest.param(ops.cube_to_equirect, (torch.rand(2, 6, c, s, s, generator=g), h), id="cube_to_equirect"),
        pytest.param(ops.cube_to_equirect, (torch.rand(1, 6, c, s, s, generator=g).expand(2, -1, -1, -1, -1), 7),
                     id="cube_to_equirect-broadcast"),
        pytest.param(ops.equirect_to_cube, (torch.rand(2, c, h, 2 * h, generator=g), s), id="equirect_to_cube"),
        pytest.param(ops.equirect_to_cube, (torch.rand(2, c, h, 2 * h + 3, generator=g)[..., :2 * h], 3),
                     id="equirect_to_cube-strided-rows"),
        pytest.param(ops.convert_rows, (torch.rand(2, 6, c, s, s, generator=g), "c2e_area", [h, s, c],
                                        [c, h, 2 * h]), id="convert_rows-c2e"),
        pytest.param(ops.convert_rows, (torch.rand(2, c, h, 2 * h, generator=g), "e2c_area", [s, h, c],
                                        [6, c, s, s]), id="convert_rows-e2c"),
        pytest.param(ops.sh_eval, (torch.randn(2, c, 9, generator=g), d), id="sh_eval-order2"),
        pytest.param(ops.sh_eval, (torch.randn(1, c, 4, generator=g), d), id="sh_eval-order1-broadcast"),
    ]


@pytest.mark.parametrize("op, args", _op_samples())
def test_opcheck(op, args):
    # schema, fake (meta) implementation, autograd registration, and AOT dispatch with dynamic shapes
    result = torch.library.opcheck(op, args)
    assert set(result.values()) == {"SUCCESS"}, result


def test_every_kernel_is_an_operator():
    names = {"equirect_sample", "atlas_sample", "equirect_rotate", "cube_to_equirect", "equirect_to_cube",
             "convert_rows", "sh_eval"}
    assert names <= set(dir(torch.ops.torchenv)) - {"name"}
    for n in names:
        assert getattr(torch.ops.torchenv, n).default._schema.name == f"torchenv::{n}"


def test_operators_refuse_what_the_kernel_cannot_take():
    tex, d = torch.rand(1, 3, 4, 8), torch.randn(1, 2, 2, 3)
    before = _calls("te_equirect_f32", "te_c2e_f32", "te_e2c_f32", "te_csr_f32")
    with pytest.raises(ValueError, match="float32"):
        ops.equirect_sample(tex.double(), d, "bilinear")
    with pytest.raises(ValueError, match="do not broadcast"):
        ops.equirect_sample(torch.rand(2, 3, 4, 8), torch.randn(3, 2, 2, 3), "bilinear")
    with pytest.raises(ValueError, match="mode"):
        ops.equirect_sample(tex, d, "linear-mipmap-linear")
    with pytest.raises(ValueError, match="reads"):  # the table of other sizes than the source
        ops.convert_rows(torch.rand(1, 6, 3, 5, 5), "c2e_area", [4, 6, 3], [3, 4, 8])
    with pytest.raises(KeyError, match="no table 'nope'"):
        ops.convert_rows(torch.rand(1, 6, 3, 5, 5), "nope", [4, 5, 3], [3, 4, 8])
    with pytest.raises(ValueError, match=r"cube must be \(B, 6, C, S, S\)"):
        ops.cube_to_equirect(torch.rand(1, 6, 3, 5, 4), 4)
    with pytest.raises(ValueError, match=r"equi must be \(B, C, H, 2H\)"):
        ops.equirect_to_cube(torch.rand(1, 3, 5, 9), 4)
    with pytest.raises(ValueError, match="float32"):
        ops.equirect_to_cube(torch.rand(1, 3, 5, 10, dtype=torch.float64), 4)
    with pytest.raises(ValueError, match="size must be >= 1"):
        ops.cube_to_equirect(torch.rand(1, 6, 3, 5, 5), 0)
    assert not any(_ran(before).values())


def test_no_autograd_formula_so_dispatch_keeps_gradients_on_torch():
    tex = torch.rand(1, 2, 4, 8, requires_grad=True)
    d = torch.randn(1, 3, 3, 3)
    with pytest.raises(RuntimeError):
        ops.equirect_sample(tex, d, "bilinear").sum().backward()
    assert not dispatch.use_kernel(tex, d) and dispatch.use_kernel(tex.detach(), d)


# --------------------------------------------------------------------------------------------- bindings

_C_KINDS = {"const float *": "f32*", "float *": "f32*", "const int32_t *": "i32*", "const int64_t *": "i64*",
            "int64_t": "i64", "int": "int", "int32_t": "int", "double": "f64", "float": "f32"}


def test_signatures_match_the_c_prototypes():
    # Each entry point is declared once in bindings.SIGNATURES: its names and types are those of native.c.
    src = (Path(native.__file__).with_name("native.c")).read_text()
    for name, params in bindings.SIGNATURES.items():
        proto = re.search(rf"^void {name}\(([^)]*)\)", src, re.M)
        assert proto, name
        declared = []
        for arg in " ".join(proto.group(1).split()).split(", "):
            ctype, pname = re.fullmatch(r"(.*?)\s*\b(\w+)", arg).groups()
            declared.append((pname, _C_KINDS[ctype.strip()]))
        assert declared == [(p.name, p.kind) for p in params], name


def test_c_calls_are_named_and_checked_before_they_run():
    fn = native.library().te_equirect_f32
    tex, d, out = torch.rand(1, 2, 4, 8), torch.randn(1, 3, 3), torch.empty(1, 2, 3)
    args = dict(tex=tex, tbs=64, cs=32, channels=2, h=4, w=8, dirs=d, dbs=9, rot=None, rbs=0, nearest=0, out=out,
                obs=6, ocs=3, alpha=1.0, add=0, n=3, q0=0, q1=3, nt=1)
    before = fn.calls
    fn(**args)  # the reference call is fine
    assert fn.calls == before + 1
    bad = [
        ({k: v for k, v in args.items() if k != "alpha"}, TypeError, "missing arguments \\['alpha'\\]"),
        ({**args, "extra": 1}, TypeError, "unexpected \\['extra'\\]"),
        ({**args, "tex": tex.double()}, TypeError, "tex must be a torch.float32 CPU tensor"),
        ({**args, "dirs": None}, TypeError, "dirs must be a tensor"),
        ({**args, "channels": True}, TypeError, "channels must be a int number"),
        ({**args, "n": 3.0}, TypeError, "n must be a i64 number"),
        ({**args, "channels": 3}, ValueError, "tex holds 64 elements from its start, the call reaches 96"),
        ({**args, "q1": 6}, ValueError, "reaches"),  # a second map: past the end of every tensor
        ({**args, "tex": torch.rand(1, 2, 8, 4).transpose(2, 3)}, ValueError, "dense in its last 2"),
    ]
    for kwargs, exc, match in bad:
        with pytest.raises(exc, match=match):
            fn(**kwargs)
    assert fn.calls == before + 1  # none reached the C code


def test_tables_refuse_offsets_outside_the_maps():
    layout = dict(channels=1, src_shape=(1, 2, 2), src_channel_stride=4, out_shape=(1, 1, 2), out_channel_stride=2)
    with pytest.raises(ValueError, match="column offsets"):
        tables.row_table(torch.tensor([0, 1, 2]), torch.tensor([0, 4]), torch.ones(2), torch.tensor([0, 1]),
                         **layout)
    with pytest.raises(ValueError, match="output offsets"):
        tables.row_table(torch.tensor([0, 1, 2]), torch.tensor([0, 3]), torch.ones(2), torch.tensor([0, 2]),
                         **layout)
    with pytest.raises(ValueError, match="registered already"):
        tables.register("c2e_area")(lambda *key: None)


def test_sorted_rows_keep_every_row_where_it_goes():
    # row_table sorts rows by their first column; each row still lands on its own output offset.
    g = torch.Generator().manual_seed(1)
    dense = torch.rand(7, 12, generator=g) * (torch.rand(7, 12, generator=g) < 0.4)
    dense[3] = 0  # an empty row
    csr = dense.to_sparse_csr()
    pos = torch.randperm(7, generator=g)
    t = tables.row_table(csr.crow_indices(), csr.col_indices(), csr.values(), pos, channels=1, src_shape=(1, 3, 4),
                         src_channel_stride=12, out_shape=(1, 1, 7), out_channel_stride=7)
    assert t.rowptr.dtype == torch.int64 and t.col.dtype == torch.int32
    firsts = [int(t.col[a]) for a, b in zip(t.rowptr[:-1], t.rowptr[1:], strict=True) if b > a]
    assert firsts == sorted(firsts)
    src = torch.rand(12, generator=g)
    got = torch.zeros(7)
    for r in range(7):
        k = slice(int(t.rowptr[r]), int(t.rowptr[r + 1]))
        got[int(t.pos[r])] = (t.w[k] * src[t.col[k].long()]).sum()
    want = torch.zeros(7)
    want[pos] = dense @ src
    assert torch.allclose(got, want, atol=1e-6)


# --------------------------------------------------------------------------------------------- dispatch


def test_one_predicate_owns_every_condition():
    x = torch.rand(1, 3, 4, 8)
    assert dispatch.use_kernel(x, 1.0, None)
    assert not dispatch.use_kernel()  # nothing to read
    assert not dispatch.use_kernel(x.double())
    assert not dispatch.use_kernel(x, torch.rand(2).half())
    assert not dispatch.use_kernel(x.to("meta"))
    grad = x.clone().requires_grad_()
    assert not dispatch.use_kernel(grad)
    with torch.no_grad():
        assert dispatch.use_kernel(grad)  # no graph to record
    assert not dispatch.use_kernel(x, extent=2**31) and dispatch.use_kernel(x, extent=2**31 - 1)
    assert not dispatch.use_kernel(x, table_bytes=dispatch.TABLE_BUDGET + 1)
    with native.disabled():
        assert not dispatch.use_kernel(x)


def test_int32_offsets_guard_the_conversions():
    cube = torch.rand(1, 6, 1, 4, 4)
    assert dispatch.convert_bilinear(cube, "equirect", 3) is not None
    assert dispatch.convert(cube, "c2e_area", (3, 4, 1), (1, 3, 6)) is not None
    # an output of 2^31 texels per map: the torch path (no kernel runs, no table is built)
    assert dispatch.convert_bilinear(cube, "equirect", 32768) is None
    assert dispatch.convert(cube, "c2e_area", (32768, 4, 1), (1, 32768, 65536)) is None


# --------------------------------------------------------------------------------------------- capture


class _Pipeline(nn.Module):
    """A cube map to an equirect map, randomly rotated, looked up along directions (bilinear and trilinear)."""

    def __init__(self) -> None:
        super().__init__()
        self.to_equirect = CubeToEquirect(8)
        self.rotate = RandomEquirectRotation(yaw=90.0, pitch=30.0, p=1.0)
        self.sample = RadialSample()
        self.sample_mip = RadialSample("linear-mipmap-linear")

    def forward(self, cube: Tensor, dirs: Tensor, params: dict[str, Tensor]) -> Tensor:
        e = self.rotate(self.to_equirect(cube), params=params)
        pyramid = [e, F.avg_pool2d(e, 2)]
        return torch.cat([self.sample(e, dirs), self.sample_mip(pyramid, dirs, lod=0.5)], 1)


KERNELS = ("te_c2e_f32", "te_equirect_f32", "te_radial_f32")


def _pipeline_inputs():
    g = torch.Generator().manual_seed(2)
    cube, dirs = torch.rand(2, 6, 3, 8, 8, generator=g), torch.randn(2, 5, 7, 3, generator=g)
    m = _Pipeline()
    m.rotate(torch.rand(2, 3, 8, 16, generator=g))  # draw the rotations once: replayed by params
    return m, cube, dirs, m.rotate._params


def test_compiled_model_runs_the_kernels_with_no_graph_break():
    m, cube, dirs, params = _pipeline_inputs()
    compiled = torch.compile(m, fullgraph=True, dynamic=False)  # fullgraph: a graph break is an error
    before = _calls(*KERNELS)
    out = compiled(cube, dirs, params)
    ran = _ran(before)
    assert all(ran.values()), ran
    with native.disabled():
        ref = m(cube, dirs, params)
    assert out.shape == (2, 6, 5, 7) and float((out - ref).abs().max()) <= 1e-5


def test_exported_program_holds_and_runs_the_operators():
    rot = rotation_from_angles(torch.tensor([30.0]), torch.tensor([10.0]), torch.tensor([5.0]))
    m = nn.Sequential(CubeToEquirect(8), EquirectRotation(rot, "area", 2))
    cube = torch.rand(1, 6, 3, 8, 8)
    ep = torch.export.export(m, (cube,))
    targets = {str(n.target) for n in ep.graph.nodes if n.op == "call_function"}
    assert {"torchenv.cube_to_equirect.default", "torchenv.equirect_rotate.default"} <= targets
    assert not any("grid_sampler" in t for t in targets)
    before = _calls(*KERNELS)
    out = ep.module()(cube)
    assert _ran(before)["te_c2e_f32"] and _ran(before)["te_equirect_f32"]
    with native.disabled():
        assert float((out - m(cube)).abs().max()) <= 1e-5


def test_jit_trace_takes_the_torch_definition():
    m = RadialSample()
    tex, d = torch.rand(1, 3, 8, 16), torch.randn(1, 4, 4, 3)
    before = _calls(*KERNELS)
    traced = torch.jit.trace(m, (tex, d), check_trace=False)  # (the check would rerun the module eagerly)
    assert not any(_ran(before).values())
    assert "grid_sampler" in str(traced.graph) and "torchenv::" not in str(traced.graph)
    with native.disabled():
        assert torch.allclose(traced(tex, d), m(tex, d), atol=1e-6)
