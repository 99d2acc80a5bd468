"""What tests, benchmarks and users check results with: float64 references and shared fixtures.

Closed forms, area truths, brute-force levels and PSNR (``reference``). Independent of the fast paths they
check: they use only the conventions of ``torchenv.core.geometry``.

May import: ``torchenv.core`` and ``torchenv.render``.
"""

from torchenv.testing.fixtures import assert_in_range, assert_same_lookup, native_off, shared_data_dir, smooth_env

__all__ = ["assert_in_range", "assert_same_lookup", "native_off", "shared_data_dir", "smooth_env"]
