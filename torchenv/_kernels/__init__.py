"""The fused CPU kernels: the C source, its build and load, and their bindings.

``native.c`` holds the no-gradient float32 lookups that eager torch cannot fuse; ``native.py`` compiles it on
first use and binds it. The torch code in ``torchenv.core`` stays the definition; these are its fast path.

May import: torch and ``torchenv._runtime`` only (the bottom of the package).
"""
