"""The fused CPU kernels: the C source, its build, typed torch operators, their tables, and the one dispatch.

The no-gradient float32 lookups and conversions that eager torch cannot fuse, bottom to top:

* ``native.c``: the kernels; ``native.py``: compile on first use, verify the cached build, load (or do
  without: ``TORCHENV_NATIVE=0``, :func:`native.disabled`, no compiler);
* ``bindings.py``: each C entry point declared once as named parameters; every call named and checked;
* ``tables.py``: the layout of the area conversions' sparse rows (the bilinear conversions compute their taps
  on the fly), and the tables kept by name;
* ``ops.py``: the kernels as ``torch.library`` custom operators (``torchenv::...``) with fake
  implementations, so ``torch.compile`` and ``torch.export`` run them;
* ``dispatch.py``: the one predicate "kernel or torch path" and the operator of each lookup.

The torch code in :mod:`torchenv.core` and :mod:`torchenv.augment` stays the definition (autograd, CUDA,
float64, ONNX export, jit tracing); these are its fast path, and ``tests/kernels`` pins them to it.

May import: torch only (the bottom of the package, beside ``torchenv._runtime``). The layers above register
their tables here (:func:`tables.register`); nothing here imports them.
"""
