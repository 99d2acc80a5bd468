"""The native kernels' build and cache under damage, hung compilers, opt-out and concurrent first use (issue 9).

Each case runs in a child process with its own ``TORCHENV_CACHE``: a truncated library kills the process that
maps it with SIGBUS, which must not take pytest with it, and the build happens once per process.
"""

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchenv._kernels import native

needs_native = pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")

# A lookup through the kernels, checked against the torch path it stands in for.
LOOKUP = """
import torch
import torchenv._kernels.native as n
from torchenv.core.sampling import radial_sample

tex, d = torch.rand(1, 3, 16, 32), torch.randn(1, 8, 8, 3)
out = radial_sample(tex, d)
with n.disabled():
    ref = radial_sample(tex, d)
assert torch.isfinite(out).all() and (out - ref).abs().max() < 1e-5
print(n.available(), n._lib.path if n._lib is not None else None)
"""


def _child(code: str, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if k not in ("TORCHENV_NATIVE", "TORCHENV_BUILD_TIMEOUT", "CC")}
    full.update(env)
    return subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, timeout=timeout)


def _record(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def _intact(lib: Path) -> bool:
    """The library matches the size and sha256 its build wrote beside it."""
    data = lib.read_bytes()
    return _record(lib).read_text().split() == [str(len(data)), hashlib.sha256(data).hexdigest()]


def _damage_truncated(lib: Path) -> None:
    with open(lib, "r+b") as f:  # a copy cut short: the program headers point past the end
        f.truncate(lib.stat().st_size // 2)


def _damage_tail(lib: Path) -> None:
    # Same size, the last 4 KiB zeroed (the section headers, which loading does not read): it still loads, so
    # only the recorded hash can tell.
    data = bytearray(lib.read_bytes())
    data[-4096:] = bytes(4096)
    lib.write_bytes(bytes(data))


def _damage_no_record(lib: Path) -> None:
    _record(lib).unlink(missing_ok=True)  # a cache written before records existed, or a copy of the library alone


@needs_native
@pytest.mark.parametrize("damage", [_damage_truncated, _damage_tail, _damage_no_record],
                         ids=["truncated", "same-size", "no-record"])
def test_damaged_cache_entry_is_rebuilt(tmp_path, damage):
    # The library this process uses, with its record, copied into a fresh cache (the same key): then damaged.
    src = Path(native.library().path)
    lib = tmp_path / src.name
    shutil.copy(src, lib)
    if _record(src).exists():
        shutil.copy(_record(src), _record(lib))
    damage(lib)
    bad = lib.read_bytes()
    r = _child(LOOKUP, TORCHENV_CACHE=str(tmp_path))
    assert r.returncode == 0, f"exit {r.returncode} (SIGBUS is {-signal.SIGBUS}):\n{r.stderr[-2000:]}"
    assert r.stdout.split() == ["True", str(lib)]
    assert "torchenv:" not in r.stderr  # mended silently: nothing for the user to do
    assert _intact(lib)
    if damage is not _damage_no_record:  # without a record the library itself may be whole (built again alike)
        assert lib.read_bytes() != bad
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([lib.name, _record(lib).name])


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # killed but not yet reaped (the container's init may never reap it)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in "ZX"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(sys.platform == "win32", reason="a POSIX shell script stands in for the compiler")
def test_hanging_compiler_falls_back_within_the_bound(tmp_path):
    # A compiler that never finishes, like one waiting on a lock or a network mount; its child ("cc1") too.
    pidfile = tmp_path / "child.pid"
    cc = tmp_path / "hung-cc"
    cc.write_text(f'#!/bin/sh\nsleep 120 &\necho $$ $! > "{pidfile}"\nwait\n')
    cc.chmod(0o755)
    code = """
import time, warnings
t0 = time.monotonic()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import torchenv._kernels.native as n
    ok = n.available()
dt = time.monotonic() - t0
""" + LOOKUP + """
print(f"{dt:.3f}")
print("|".join(str(w.message) for w in caught if "torchenv" in str(w.message)))
"""
    try:
        try:
            r = _child(code, timeout=40, CC=str(cc), TORCHENV_CACHE=str(tmp_path / "cache"),
                       TORCHENV_BUILD_TIMEOUT="2")
        except subprocess.TimeoutExpired:
            pytest.fail("the first lookup still waits on the hung compiler after 40 s")
        assert r.returncode == 0, r.stderr[-2000:]
        lines = r.stdout.splitlines()
        assert lines[0] == "False None"  # the torch path answered, and matched
        assert 1.9 <= float(lines[1]) < 10  # waited for the bound, not much longer (a loaded 2-core machine)
        assert "did not finish in the 2 s allowed" in lines[2] and "fall back to torch" in lines[2]
        # the compiler and its own child were killed, not left running
        pids = [int(w) for w in pidfile.read_text().split()]
        for _ in range(50):
            if all(map(_gone, pids)):
                break
            time.sleep(0.05)
        assert all(map(_gone, pids)), "the hung compiler or its child is still running"
        assert not list((tmp_path / "cache").iterdir())  # no partial library left behind
    finally:  # whatever happened, nothing of this test keeps running
        for pid in [int(w) for w in pidfile.read_text().split()] if pidfile.exists() else []:
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)

def test_build_timeout_setting(monkeypatch):
    assert native.BUILD_TIMEOUT == 60.0
    monkeypatch.delenv("TORCHENV_BUILD_TIMEOUT", raising=False)
    assert native._build_timeout() == 60.0
    monkeypatch.setenv("TORCHENV_BUILD_TIMEOUT", "2.5")
    assert native._build_timeout() == 2.5
    for bad in ("abc", "0", "-1", "nan"):
        monkeypatch.setenv("TORCHENV_BUILD_TIMEOUT", bad)
        with pytest.warns(UserWarning, match="TORCHENV_BUILD_TIMEOUT must be a positive number"):
            assert native._build_timeout() == 60.0


NO_WARNINGS = """
import warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
""" + "\n".join("    " + ln for ln in LOOKUP.strip().splitlines()) + """
print("|".join(str(w.message) for w in caught if "torchenv" in str(w.message)))
"""


def test_opt_out_is_silent():
    # TORCHENV_NATIVE=0 is the user's own choice: documented as silent (README, torchenv._kernels.native).
    r = _child(NO_WARNINGS, TORCHENV_NATIVE="0", CC="false")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.splitlines() == ["False None", ""]
    assert "torchenv" not in r.stderr


def test_missing_compiler_warns():
    r = _child(NO_WARNINGS, PATH="")
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert lines[0] == "False None" and "no C compiler found" in lines[1]


@needs_native
@pytest.mark.skipif(sys.platform == "win32", reason="a POSIX shell script wraps the compiler")
def test_first_lookup_from_many_threads_builds_once(tmp_path):
    log = tmp_path / "cc.log"
    cc = tmp_path / "logging-cc"
    cc.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\nexec "{shutil.which(native._compiler())}" "$@"\n')
    cc.chmod(0o755)
    cache = tmp_path / "cache"
    code = """
import threading, torch
import torchenv._kernels.native as n
from torchenv.core.sampling import radial_sample

k = 8
start = threading.Barrier(k)
errors = []

def work(i):
    g = torch.Generator().manual_seed(i)
    tex, d = torch.rand(1, 3, 16, 32, generator=g), torch.randn(1, 8, 8, 3, generator=g)
    start.wait()
    out = radial_sample(tex, d)  # the first lookup of the process, in k threads at once
    with n.disabled():
        ref = radial_sample(tex, d)
    if not (n.available() and (out - ref).abs().max() < 1e-5):
        errors.append(i)

threads = [threading.Thread(target=work, args=(i,)) for i in range(k)]
for t in threads: t.start()
for t in threads: t.join()
print(errors)
"""
    r = _child(code, CC=str(cc), TORCHENV_CACHE=str(cache))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"
    calls = log.read_text().splitlines()
    flag_sets = [" ".join(a for a in c.split() if not a.endswith(".so")) for c in calls]
    assert calls and len(set(flag_sets)) == len(flag_sets), calls  # each flag set tried once: one build
    assert len([p for p in cache.iterdir() if p.suffix == ".so"]) == 1

