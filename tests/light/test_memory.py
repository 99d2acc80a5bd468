"""Memory checks of torchenv.light under an address-space limit (RLIMIT_AS), in subprocesses.

Each case runs in a fresh interpreter whose RLIMIT_AS is what it already maps plus a small allowance: work
estimated beyond it must be refused up front with the "needs about X GiB" ValueError (before, the raw
DefaultCPUAllocator error or the OS's OOM killer), and work that fits must still run. Nothing here allocates
more than a few hundred MB.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import torchenv

resource = pytest.importorskip("resource")
if not Path("/proc/self/statm").exists():
    pytest.skip("needs /proc/self/statm (Linux)", allow_module_level=True)

_PRELUDE = """
import os, resource, torch
from torchenv.core._checks import available_memory

def limit(extra):
    with open("/proc/self/statm") as f:
        mapped = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    resource.setrlimit(resource.RLIMIT_AS, (mapped + extra, resource.getrlimit(resource.RLIMIT_AS)[1]))

def refused(fn, *words):
    try:
        fn()
    except ValueError as e:
        msg = str(e)
        assert "needs about" in msg and "available" in msg, msg
        for w in words:
            assert w in msg, (w, msg)
        return
    raise AssertionError("not refused")
"""


def _run(body: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(Path(torchenv.__file__).resolve().parents[1]), OMP_NUM_THREADS="1")
    code = _PRELUDE + textwrap.dedent(body) + "\nprint('ok')\n"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stdout + res.stderr


def test_available_memory_honours_rlimit_as() -> None:
    _run("""
        from torchenv.light import brdf_lut
        before = available_memory()
        limit(1 << 30)
        after = available_memory()
        assert after <= 1 << 30 and after >= (1 << 30) - (64 << 20), (before, after)
        x = torch.empty(256 << 20, dtype=torch.uint8)  # mapping more leaves less
        assert available_memory() <= after - (250 << 20)
    """)


def test_brdf_lut_refused_under_limit() -> None:
    _run("""
        from torchenv.light import brdf_lut
        from torchenv.light.brdf import check_lut_size
        limit(1 << 30)
        refused(lambda: brdf_lut(10**6), "size 1000000")   # was DefaultCPUAllocator: can't allocate memory
        refused(lambda: check_lut_size(100000), "size 100000", "GiB")
        assert check_lut_size(64) == 64 and brdf_lut(16).shape == (2, 16, 16)
    """)


def test_specular_refused_under_limit() -> None:
    _run("""
        from torchenv.light import SpecularPrefilter
        from torchenv.light.specular import check_prefilter_size
        limit(1 << 30)
        x = torch.rand(1, 3, 4, 8).expand(10**7, 3, 4, 8)   # passed the old check, OOM-killed at 24 GB
        refused(lambda: SpecularPrefilter()(x), "(10000000, 3, 4, 8)")
        refused(lambda: check_prefilter_size((1, 3, 4096, 8192)), "(1, 3, 4096, 8192)")
        check_prefilter_size((1, 3, 64, 128))
        from torchenv.light.specular import DEFAULT_ROUGHNESS
        assert len(SpecularPrefilter()(torch.rand(2, 3, 32, 64)).levels) == len(DEFAULT_ROUGHNESS)
    """)


def test_sh_refused_under_limit() -> None:
    _run("""
        from torchenv.light import sh_eval, sh_project, diffuse_irradiance
        limit(1 << 30)
        refused(lambda: sh_project(torch.rand(1, 1, 64, 128), 1000), "order 1000")
        c = torch.rand(1, 1, 191**2, requires_grad=True)   # autograd keeps every chunk's basis
        refused(lambda: sh_eval(c, torch.randn(1, 100, 1000, 3)), "order 190")
        assert torch.isfinite(sh_eval(c.detach(), torch.randn(1, 20, 20, 3))).all()
        n = torch.randn(1, 1, 1, 3).expand(1, 6000, 10000, 3)  # the output 720 MB, the normals' copy as much
        refused(lambda: diffuse_irradiance(torch.rand(1, 3, 8, 16), n), "60000000 directions")
    """)


def test_exact_irradiance_chunks_bounded() -> None:
    """method="exact" held about 7 KB per crossed texel-normal pair (2.9 GB at 32 x 64 texels x 2304 normals,
    about 40 GB at its pair limit): the chunks now stay near 256 MB, so it runs under a 1 GiB allowance."""
    _run("""
        from torchenv.light import diffuse_irradiance
        limit(1 << 30)
        e = diffuse_irradiance(torch.ones(1, 1, 32, 64), torch.randn(1, 48, 48, 3), method="exact")
        assert torch.allclose(e, torch.ones_like(e), atol=1e-9)
    """)


def test_sampler_and_shading_refused_under_limit() -> None:
    _run("""
        from torchenv.light import EnvironmentSampler, monte_carlo_shade
        limit(1 << 30)
        big = torch.ones(1, 1, 1, 1).expand(16, 3, 2048, 4096)
        refused(lambda: EnvironmentSampler(big), "16 maps of 2048 x 4096")
        env = torch.rand(1, 3, 16, 32)
        s = EnvironmentSampler(env)
        refused(lambda: s.sample(10**8), "100000000 samples")
        n = torch.tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1).expand(1, 3, 4, 4)
        rays = torch.tensor([0.0, -1.0, 0.0]).expand(1, 4, 4, 3)
        # shared draws are held for all pixels at once (independent ones are drawn per chunk: bounded memory)
        refused(lambda: monte_carlo_shade(s, env, n, torch.ones(1, 1, 4, 4), rays, samples=10**8, independent=False),
                "100000000 samples")
        out = monte_carlo_shade(s, env, n, torch.ones(1, 1, 4, 4), rays, samples=256,
                                generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(out).all()
    """)
