"""The demo: a reflective horse lit by the embedded environment, from either map, with levels of detail.

The application layer: may import everything below it (core, render, io) and the references of ``testing``.
"""

from torchenv.demo.run import (
    DEMO_MODES,
    MODES,
    DemoMode,
    add_demo_commands,
    demo_camera,
    load_environment,
    run_demo,
    tonemap,
)

__all__ = ["DEMO_MODES", "MODES", "DemoMode", "tonemap", "demo_camera", "load_environment", "run_demo",
           "add_demo_commands"]
