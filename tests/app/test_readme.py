"""The README's Python example runs as written (its shapes are the ones its comments give)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_example_runs_and_its_shapes_hold():
    text = README.read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)
    assert tuple(scope["rgb"].shape) == (1, 3, 480, 640)
    assert tuple(scope["diffuse"].shape) == tuple(scope["glossy"].shape) == (1, 3, 480, 640)
    assert tuple(scope["dirs"].shape) == (1, 4096, 3) and tuple(scope["pdf"].shape) == (1, 4096)
    assert tuple(scope["view"].shape) == (1, 3, 256, 256)
