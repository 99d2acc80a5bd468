"""``SphericalConv2d``: exact equivariance to column rolls (turns about +Y), which zero padding breaks; the pad of
``padding="same"``; and kornia's battery (shapes, errors, gradcheck, module == function, B = 0, non-contiguous
inputs, ``nn.Conv2d`` weights, ``torch.compile``, ONNX parity, CUDA where there is one).

Equivariance is checked with integer-valued float64 inputs and weights: every sum is then exact, in any order.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.export import Dim

from torchenv.nn import SphericalConv2d, spherical_conv2d
from torchenv.nn.conv import same_padding

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _ints(shape: tuple[int, ...], seed: int = 0, lo: int = -4, hi: int = 5) -> Tensor:
    return torch.randint(lo, hi, shape, generator=_gen(seed)).to(F64)


def _integer_conv(*args, seed: int = 1, **kwargs) -> SphericalConv2d:
    conv = SphericalConv2d(*args, dtype=F64, **kwargs)
    with torch.no_grad():
        conv.weight.copy_(_ints(tuple(conv.weight.shape), seed))
        if conv.bias is not None:
            conv.bias.copy_(_ints(tuple(conv.bias.shape), seed + 1))
    return conv


def _rule_pad(x: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
    """The spherical pad by index arithmetic (not the layer's slices): rows reflected over the poles half a turn
    on, columns modulo W."""
    top, bottom, left, right = pads
    h, w = x.shape[-2:]
    i = torch.arange(-top, h + bottom).view(-1, 1)
    j = torch.arange(-left, w + right).view(1, -1)
    over = (i < 0) | (i >= h)
    rows = torch.where(i < 0, -1 - i, torch.where(i >= h, 2 * h - 1 - i, i))
    cols = (j + over * (w // 2)) % w
    return x[:, :, rows.expand_as(cols), cols]


KERNELS = [  # (kernel_size, dilation)
    (1, 1),
    (3, 1),
    (4, 1),  # even: one more at the bottom and the right
    ((3, 5), 1),
    ((2, 3), (2, 1)),
    (3, 2),
]


# ---------------------------------------------------------------------------------------- equivariance


@pytest.mark.parametrize(("kernel_size", "dilation"), KERNELS)
def test_column_rolls_commute_exactly(kernel_size, dilation) -> None:
    conv = _integer_conv(3, 4, kernel_size, dilation=dilation)
    x = _ints((2, 3, 6, 12), seed=7)
    y = conv(x)
    assert y.shape == (2, 4, 6, 12)
    for k in (1, 2, 5, 6, -3, 11):
        assert torch.equal(conv(torch.roll(x, k, -1)), torch.roll(y, k, -1))


def test_zero_padded_conv2d_breaks_the_equivariance() -> None:
    conv = _integer_conv(3, 4, 3)
    plain = nn.Conv2d(3, 4, 3, padding="same", dtype=F64)
    plain.load_state_dict(conv.state_dict())
    x = _ints((2, 3, 6, 12), seed=7)
    for k in (1, 5):
        assert torch.equal(conv(torch.roll(x, k, -1)), torch.roll(conv(x), k, -1))
        assert not torch.equal(plain(torch.roll(x, k, -1)), torch.roll(plain(x), k, -1))
    # They differ only where the kernel reaches past the border: the interior is the same convolution.
    assert torch.equal(conv(x)[..., 1:-1, 1:-1], plain(x)[..., 1:-1, 1:-1])


def test_strided_conv_commutes_with_rolls_by_the_stride() -> None:
    conv = _integer_conv(2, 3, 3, stride=2)
    x = _ints((1, 2, 8, 16), seed=3)
    y = conv(x)
    assert y.shape == (1, 3, 4, 8)  # (H / s, 2H / s): again an equirect map
    for k in (1, 3, -2):
        assert torch.equal(conv(torch.roll(x, 2 * k, -1)), torch.roll(y, k, -1))


@pytest.mark.parametrize(("kernel_size", "dilation"), KERNELS)
def test_equals_conv2d_of_the_rule_padded_map(kernel_size, dilation) -> None:
    conv = _integer_conv(3, 2, kernel_size, dilation=dilation)
    x = _ints((2, 3, 5, 10), seed=4)
    pads = same_padding(kernel_size, dilation)
    want = F.conv2d(_rule_pad(x, pads), conv.weight, conv.bias, 1, 0, conv.dilation)
    assert torch.equal(conv(x), want)


def test_same_padding_split() -> None:
    assert same_padding(1) == (0, 0, 0, 0)
    assert same_padding(3) == (1, 1, 1, 1)
    assert same_padding(4) == (1, 2, 1, 2)  # even: the extra texel at the bottom and right, as torch's "same"
    assert same_padding((5, 2)) == (2, 2, 0, 1)
    assert same_padding(3, dilation=(2, 3)) == (2, 2, 3, 3)
    assert SphericalConv2d(1, 1, (4, 3), dilation=(1, 2)).spherical_padding == (1, 2, 2, 2)


@pytest.mark.filterwarnings("ignore:Using padding='same' with even kernel lengths")
def test_same_split_matches_torch_same_padding_in_the_interior() -> None:
    """Even kernels: the same alignment as ``nn.Conv2d(padding="same")`` (compared away from the border)."""
    conv = _integer_conv(2, 2, 4)
    plain = nn.Conv2d(2, 2, 4, padding="same", dtype=F64)
    plain.load_state_dict(conv.state_dict())
    x = _ints((1, 2, 8, 16), seed=9)
    assert torch.equal(conv(x)[..., 2:-2, 2:-2], plain(x)[..., 2:-2, 2:-2])


# ---------------------------------------------------------------------------------------------- battery


@pytest.mark.parametrize(
    ("cin", "cout", "kernel_size", "stride", "dilation", "groups", "bias", "h", "out_hw"),
    [
        (1, 1, 1, 1, 1, 1, True, 1, (1, 2)),
        (3, 8, 3, 1, 1, 1, True, 4, (4, 8)),
        (4, 6, 3, 2, 1, 2, False, 4, (2, 4)),
        (2, 2, 5, 1, 2, 2, True, 8, (8, 16)),
        (3, 5, (3, 1), (1, 2), 1, 1, True, 3, (3, 3)),
    ],
)
def test_smoke_shapes(cin, cout, kernel_size, stride, dilation, groups, bias, h, out_hw) -> None:
    conv = SphericalConv2d(cin, cout, kernel_size, stride=stride, dilation=dilation, groups=groups, bias=bias)
    for b in (0, 1, 3):
        assert conv(torch.rand(b, cin, h, 2 * h)).shape == (b, cout, *out_hw)
    assert (conv.bias is not None) == bias


def test_module_equals_function_and_batches() -> None:
    conv = SphericalConv2d(4, 6, 3, stride=1, dilation=2, groups=2, dtype=F64)
    x = torch.rand(3, 4, 6, 12, generator=_gen(2), dtype=F64)
    y = conv(x)
    assert torch.equal(y, spherical_conv2d(x, conv.weight, conv.bias, 1, 2, 2))
    for k in range(3):
        assert torch.allclose(y[k:k + 1], conv(x[k:k + 1]), rtol=0, atol=1e-12)
    assert "spherical_padding=(2, 2, 2, 2)" in repr(conv)


def test_non_contiguous_inputs() -> None:
    conv = _integer_conv(3, 2, 3)
    x = _ints((2, 3, 4, 8), seed=5)
    want = conv(x)
    wide = x.new_zeros(2, 3, 4, 16)
    wide[..., ::2] = x
    for view in (wide[..., ::2], x.contiguous(memory_format=torch.channels_last)):
        assert not view.is_contiguous()
        assert torch.equal(conv(view), want)


def test_loads_conv2d_weights() -> None:
    plain = nn.Conv2d(3, 4, 3, padding=1)
    conv = SphericalConv2d(3, 4, 3)
    conv.load_state_dict(plain.state_dict())
    assert set(conv.state_dict()) == {"weight", "bias"}
    assert torch.equal(conv.weight, plain.weight)


def test_gradcheck() -> None:
    conv = SphericalConv2d(2, 2, (3, 2), dilation=(1, 2), dtype=F64)
    x = torch.rand(1, 2, 3, 6, generator=_gen(6), dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t, w, b: spherical_conv2d(t, w, b, 1, (1, 2)), (x, conv.weight, conv.bias))


def test_compiled_graph_matches_eager() -> None:
    conv = _integer_conv(2, 3, 3)
    x = _ints((2, 2, 4, 8), seed=8)
    compiled = torch.compile(conv, backend="eager", fullgraph=True)
    assert torch.equal(compiled(x), conv(x))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: SphericalConv2d(3, 4, 3)(torch.rand(1, 2, 4, 8)), r"C_in = 3 channels"),
        (lambda: SphericalConv2d(3, 4, 3)(torch.rand(1, 3, 4, 7)), r"\(B, C, H, 2H\)"),
        (lambda: SphericalConv2d(1, 1, 5, dilation=2)(torch.rand(1, 1, 4, 8)), r"reaches .* = 8 rows.*H = 4"),
        (lambda: SphericalConv2d(1, 1, 0), r"kernel_size must be an int >= 1"),
        (lambda: SphericalConv2d(1, 1, (3, 3, 3)), r"kernel_size must be an int >= 1 or a pair"),
        (lambda: SphericalConv2d(1, 1, 3, stride=0), r"stride must be an int >= 1"),
        (lambda: SphericalConv2d(1, 1, 3, dilation=True), r"dilation must be an int >= 1"),
        (lambda: spherical_conv2d(torch.rand(1, 1, 4, 8), torch.rand(1, 1, 3)), r"weight must be \(C_out"),
        (lambda: spherical_conv2d(torch.rand(1, 2, 4, 8), torch.rand(1, 1, 3, 3), groups=0), r"groups must be"),
    ],
)
def test_errors(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_type_errors() -> None:
    with pytest.raises(TypeError, match="floating tensor"):
        SphericalConv2d(1, 1, 3)(torch.zeros(1, 1, 4, 8, dtype=torch.int64))


def test_onnx_parity(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from torchenv.export import export_onnx, run_onnx

    conv = SphericalConv2d(3, 4, (3, 4), dilation=(2, 1)).eval()
    path = export_onnx(conv, (torch.rand(2, 3, 8, 16),), tmp_path / "conv.onnx", dynamic_shapes=({0: Dim("B")},))
    x = torch.rand(5, 3, 8, 16, generator=_gen(1))
    got = torch.from_numpy(run_onnx(path, x)[0])
    with torch.no_grad():
        want = conv(x)
    assert got.shape == want.shape
    assert (got - want).abs().max() <= 1e-5


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu() -> None:
    conv = _integer_conv(3, 4, 3)
    x = _ints((2, 3, 8, 16), seed=2)
    assert torch.equal(conv.cuda()(x.cuda()).cpu(), conv.cpu()(x))
