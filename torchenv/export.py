"""ONNX export of the torchenv layers, and a small onnxruntime runner to check the result.

:func:`export_onnx` wraps ``torch.onnx.export(..., dynamo=True)`` (``torch.export``, then the onnxscript
translation). The samplers and converters become one or two ``GridSample`` nodes (opset 16 and newer support
``padding_mode="border"`` with ``align_corners=0``; the dynamo exporter emits opset 18 at the least), their
index tables and sampling grids stored as constants. The exported graphs treat the poles, the seam with either
sign of zero, and zero or non-finite directions as eager torch does (see
:func:`torchenv.core.geometry.dir_to_lonlat`); ``mode="area"`` conversions export as a gather and a scatter-add.
:class:`~torchenv.core.mip.PoleAwareMipPyramid` exports with one graph output per level, its row filters as real
matmuls with DFT tables (ONNX graphs have no complex tensors), so the graph's tables and work per row grow as
``W^2``: about 14 MB of constants at 512 x 1024.

Example:
    >>> import torch
    >>> from torchenv.core.sampling import RadialSample
    >>> tex, dirs = torch.rand(1, 3, 8, 16), torch.randn(1, 4, 4, 3)
    >>> path = export_onnx(RadialSample(), (tex, dirs), "radial.onnx")  # doctest: +SKIP
    >>> run_onnx(path, tex, dirs)[0].shape  # doctest: +SKIP
    (1, 3, 4, 4)
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from torchenv._files import check_target, publish

__all__ = ["DEFAULT_OPSET", "MIN_OPSET", "export_onnx", "run_onnx"]

DEFAULT_OPSET = 18
MIN_OPSET = 18  # the dynamo exporter's operator library; it cannot convert these graphs to older opsets


def export_onnx(
    module: nn.Module,
    example_args: tuple[Any, ...],
    path: str | os.PathLike,
    dynamic_shapes: dict[str, Any] | tuple[Any, ...] | list[Any] | None = None,
    opset: int = DEFAULT_OPSET,
    *,
    overwrite: bool = False,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
) -> Path:
    """Export ``module`` to an ONNX file with the dynamo exporter.

    The module is exported in eval mode (its training flag is restored afterwards). The model is saved to a
    temporary file beside ``path`` and then renamed into place, so ``path`` never holds a partial model; all
    constants are stored inside the file (ONNX's protobuf limit of 2 GiB applies). A missing directory of
    ``path`` is created.

    Args:
        module: the layer, e.g. :class:`~torchenv.core.sampling.RadialSample` or
            :class:`~torchenv.core.conversion.CubeToEquirect`.
        example_args: positional inputs of ``forward``. Tensors become graph inputs; other values (and the
            sizes not declared dynamic) are fixed in the graph. A pyramid (a list of tensors) becomes one
            input per level.
        path: the ``.onnx`` file to write.
        dynamic_shapes: as in ``torch.export.export``, e.g. ``({0: Dim("B")}, {0: Dim("B"), 1: Dim("h")})``
            for ``forward(tex, dirs)``; ``None`` exports static shapes.
        opset: ONNX opset of the default domain, at least :data:`MIN_OPSET`.
        overwrite: replace an existing ``path`` instead of raising :class:`FileExistsError`.
        input_names, output_names: graph input and output names (default: the ``forward`` argument names,
            ``tex_0``, ``tex_1``... for a pyramid).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False.
        ValueError: ``opset`` is below :data:`MIN_OPSET`.
        torch.onnx.errors.OnnxExporterError: the export itself failed.
    """
    _need("onnxscript", "exporting to ONNX")
    if isinstance(opset, bool) or not isinstance(opset, int) or opset < MIN_OPSET:
        raise ValueError(f"opset must be an int >= {MIN_OPSET} (the dynamo exporter's lowest), got {opset!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    check_target(path, overwrite)  # before the export's work
    was_training = module.training
    module.eval()
    try:
        with warnings.catch_warnings():
            # One Dim shared by several inputs (the batch of tex and dirs) is intended, not worth a warning.
            warnings.filterwarnings("ignore", r"# The axis name: .* will not be used", UserWarning)
            # torch.export's own use of a deprecated pytree API.
            warnings.filterwarnings("ignore", r"`isinstance\(treespec, LeafSpec\)`", FutureWarning)
            program = torch.onnx.export(
                module,
                tuple(example_args),
                dynamo=True,
                opset_version=opset,
                dynamic_shapes=dynamic_shapes,
                input_names=input_names,
                output_names=output_names,
                verbose=False,
            )
    finally:
        module.train(was_training)
    # Published like every file of the package: complete in a temporary file beside the target, then moved
    # into place (exactly one of concurrent writers of a new path wins).
    publish(path, lambda tmp: program.save(tmp, external_data=False), overwrite=overwrite)
    return path


def _need(package: str, what: str) -> None:
    """Raise an ImportError naming the ``app`` extra unless ``package`` can be imported."""
    import importlib

    try:
        importlib.import_module(package)
    except ImportError as e:
        raise ModuleNotFoundError(f'{what} needs {package}, which comes with the app extra: '
                                  'pip install "torchenv[app]"', name=package) from e


def run_onnx(path: str | os.PathLike, *arrays: np.ndarray | torch.Tensor) -> list[np.ndarray]:
    """Run an ONNX model in onnxruntime (CPU execution provider) on positional inputs.

    Args:
        path: the ``.onnx`` file.
        arrays: one array (or tensor, copied to a CPU numpy array) per graph input, in order; a pyramid
            passes its levels one by one.

    Returns:
        The graph outputs as numpy arrays.

    Raises:
        ValueError: the number of arrays differs from the number of graph inputs.
    """
    _need("onnxruntime", "running an ONNX model")
    import onnxruntime as ort

    session = ort.InferenceSession(os.fspath(path), providers=["CPUExecutionProvider"])
    inputs = session.get_inputs()
    if len(arrays) != len(inputs):
        names = ", ".join(i.name for i in inputs)
        raise ValueError(f"{path} takes {len(inputs)} inputs ({names}), got {len(arrays)}")
    feeds = {
        i.name: a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        for i, a in zip(inputs, arrays, strict=True)
    }
    return session.run(None, feeds)
