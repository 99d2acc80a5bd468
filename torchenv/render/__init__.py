"""Rendering: meshes, a z-buffer rasterizer to G-buffers, and deferred shading with an environment (the mirror,
and image-based PBR: split-sum specular plus SH diffuse).

May import: ``torchenv.core`` and ``torchenv.light`` (and below). Not the augmentations or the application.
"""
