"""The core: conventions and the sampling math every other layer builds on.

Owns the geometry of directions, equirect and cube maps (``geometry``, the one statement of the conventions in
``docs/conventions.md``), input checks (``_checks``), the non-finite policy (``finite``), lookups
(``sampling``), conversions (``conversion``), mip pyramids (``mip``), levels of detail (``lod``) and the
embedded procedural environment (``procedural``).

May import: torch, numpy, ``torchenv._runtime`` and ``torchenv._kernels``. Nothing above it (render, augment,
the application) is imported here.
"""
