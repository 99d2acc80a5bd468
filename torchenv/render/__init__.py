"""Rendering: meshes, a z-buffer rasterizer to G-buffers, and deferred shading with an environment.

May import: ``torchenv.core`` (and below). Not the augmentations or the application.
"""
