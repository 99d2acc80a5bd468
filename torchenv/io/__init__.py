"""Environment maps and images in files (OpenImageIO; the ``app`` extra): :mod:`~torchenv.io.images` reads and
writes images, :mod:`~torchenv.io.maps` equirect and cube maps in every layout and the other formats'
maps (:data:`~torchenv.io.maps.MAP_FORMATS`). Writes are published through
:mod:`torchenv._files`, the package's one file writer.

May import: the library layers and :mod:`torchenv._files`; never the application.
"""

from torchenv._files import write_json
from torchenv.io.images import (
    IMAGE_EXTS,
    image_shape,
    linear_to_srgb,
    read_image,
    set_threads,
    srgb_to_linear,
    verify_image,
    write_image,
    write_images,
)
from torchenv.io.maps import (
    CUBE_LAYOUTS,
    DEFAULT_ENV,
    MAP_FORMATS,
    AmbiguousFormatError,
    FixedNonFiniteWarning,
    cube_files,
    env_files,
    guess_format,
    layout_grid,
    load_env,
    map_files,
    peek_env,
    peek_map,
    read_cube,
    read_env,
    read_equirect,
    read_map,
    verify_map,
    write_cube,
    write_equirect,
    write_map,
)

__all__ = [
    "IMAGE_EXTS",
    "CUBE_LAYOUTS",
    "DEFAULT_ENV",
    "MAP_FORMATS",
    "AmbiguousFormatError",
    "FixedNonFiniteWarning",
    "cube_files",
    "env_files",
    "guess_format",
    "image_shape",
    "layout_grid",
    "linear_to_srgb",
    "load_env",
    "map_files",
    "peek_env",
    "peek_map",
    "read_cube",
    "read_env",
    "read_equirect",
    "read_image",
    "read_map",
    "set_threads",
    "srgb_to_linear",
    "verify_image",
    "verify_map",
    "write_cube",
    "write_equirect",
    "write_image",
    "write_images",
    "write_json",
    "write_map",
]
