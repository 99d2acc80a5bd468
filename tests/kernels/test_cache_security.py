"""The kernel cache never loads a library that another user could have written (the reliability issue).

A library's constructors run inside ``dlopen``, before any check of its entry points, so a library planted in
the cache runs its code in whichever process loads it. Each case plants a real shared library whose constructor
writes a marker file, with a record that matches it (the record proves nothing: its writer wrote both), in a
cache of its own (``TORCHENV_CACHE`` in a temporary directory; the shared ``~/.cache/torchenv`` is never
touched). A child process then looks the kernels up in each cache in turn: the marker must stay absent, and the
kernels must answer, built in a directory of this user's own, or the torch path must, after one warning.

The child's compiler is a script that logs its call and copies the library this process already built (each
case then costs no compile); that the lookup through it matches the torch path shows the copy is the real one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchenv._kernels import native

pytestmark = [
    pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable"),
    pytest.mark.skipif(sys.platform == "win32", reason="POSIX ownership and modes"),
]

NOBODY = 65534

PLANTED_C = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen(MARKER, "w");
    if (f) { fputs("the planted library ran", f); fclose(f); }
}
"""

# One child process runs every case in turn, each with its own TORCHENV_CACHE (the build is looked for once per
# process, so that is forgotten between cases): a child costs seconds on a loaded machine, the cases do not.
CHILD = """
import json, os, sys, warnings
from pathlib import Path
import torch
import torchenv._kernels.native as n
from torchenv.core.sampling import radial_sample

cases, marker, log, out = json.loads(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
got = {}
for case, cache in cases.items():
    os.environ["TORCHENV_CACHE"] = cache
    n._tried, n._lib = False, None
    log.unlink(missing_ok=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tex, d = torch.rand(1, 3, 16, 32), torch.randn(1, 8, 8, 3)
        lookup = radial_sample(tex, d)
        with n.disabled():
            ref = radial_sample(tex, d)
    got[case] = {"ran": marker.exists(), "available": n.available(), "path": n._lib and n._lib.path,
                 "kernels_used": n._lib is not None and sum(f.calls for f in n._lib.functions.values()) > 0,
                 "match": bool(torch.isfinite(lookup).all() and (lookup - ref).abs().max() < 1e-5),
                 "warnings": [str(w.message) for w in caught if "torchenv" in str(w.message)],
                 "cc_calls": len(log.read_text().splitlines()) if log.exists() else 0}
    marker.unlink(missing_ok=True)
Path(out).write_text(json.dumps(got))
"""


class Setup:
    """The planted library, the copying compiler and the name the child's build will have."""

    def __init__(self, root: Path):
        self.root = root
        self.marker = root / "constructor-ran"
        self.planted = root / "planted.so"
        src = root / "planted.c"
        src.write_text(PLANTED_C)
        cc = shutil.which(native._compiler())
        subprocess.run([cc, "-shared", "-fPIC", f'-DMARKER="{self.marker}"', "-o", str(self.planted), str(src)],
                       check=True, capture_output=True)
        self.log = root / "cc.log"
        self.cc = root / "copying-cc"
        real = native.library().path
        # "-o OUT": copy the real library there; every call is logged
        self.cc.write_text(f'#!/bin/sh\necho "$@" >> "{self.log}"\nwhile [ $# -gt 0 ]; do\n'
                           f'  if [ "$1" = "-o" ]; then cp "{real}" "$2"; exit 0; fi\n  shift\ndone\nexit 1\n')
        self.cc.chmod(0o755)
        self.name = native._name(str(self.cc), time.monotonic() + 30)

    def plant(self, folder: Path, owner: int | None = None) -> tuple[Path, Path]:
        """The planted library and its matching record as ``folder/<name>``, owned by ``owner`` if given."""
        lib, rec = folder / self.name, folder / (self.name + ".sha256")
        shutil.copy(self.planted, lib)
        data = lib.read_bytes()
        rec.write_text(f"{len(data)} {hashlib.sha256(data).hexdigest()}")
        for p in (lib, rec):
            p.chmod(0o644)
            if owner is not None:
                os.chown(p, owner, -1)
        return lib, rec

    def run(self, cases: dict[str, Path]) -> dict[str, dict]:
        env = {k: v for k, v in os.environ.items() if k not in ("TORCHENV_NATIVE", "TORCHENV_BUILD_TIMEOUT")}
        env["CC"] = str(self.cc)
        out = self.root / "results.json"
        r = subprocess.run([sys.executable, "-c", CHILD, json.dumps({k: str(v) for k, v in cases.items()}),
                            str(self.marker), str(self.log), str(out)], env=env, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(out.read_text())


def _can_chown(root: Path) -> bool:
    probe = root / "chown-probe"
    probe.touch()
    try:
        os.chown(probe, NOBODY, -1)
    except PermissionError:
        return False
    return True


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> Setup:
    s = Setup(tmp_path_factory.mktemp("planted"))
    # The marker works: loading the planted library runs its constructor (so its absence below means something).
    subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(s.planted)!r})"], check=True)
    assert s.marker.read_text() == "the planted library ran"
    s.marker.unlink()
    return s


@pytest.fixture(scope="module")
def cases(setup, tmp_path_factory) -> dict:
    """Each case's cache, prepared, then the child's findings: ``{case: (cache, what_was_planted, result)}``."""
    root = tmp_path_factory.mktemp("caches")
    chown = _can_chown(root)
    made: dict[str, tuple[Path, dict]] = {}

    if chown:  # the case: another user's library, recorded, in a world-writable TORCHENV_CACHE
        shared = root / "shared"
        shared.mkdir()
        shared.chmod(0o777)
        os.chown(shared, NOBODY, -1)
        lib, rec = setup.plant(shared, owner=NOBODY)
        made["planted"] = (shared, {"lib": lib, "rec": rec})

    for case, mode in (("group-writable", 0o770), ("other-writable", 0o707)):
        # this user's own files, in a directory others may write: someone else could have renamed them in
        cache = root / case
        cache.mkdir()
        cache.chmod(mode)
        setup.plant(cache)
        made[case] = (cache, {})

    # a private cache whose library is a link to a library elsewhere (owned by this user even, and recorded)
    elsewhere, cache = root / "elsewhere", root / "symlinked"
    elsewhere.mkdir()
    cache.mkdir(mode=0o700)
    target, _ = setup.plant(elsewhere)
    (cache / setup.name).symlink_to(target)
    shutil.copy(elsewhere / (setup.name + ".sha256"), cache / (setup.name + ".sha256"))
    made["symlinked"] = (cache, {"target": target})

    if chown:  # this user's own library file in a private cache; only the record is someone else's
        cache = root / "foreign-record"
        cache.mkdir(mode=0o700)
        _, rec = setup.plant(cache)
        os.chown(rec, NOBODY, -1)
        made["foreign-record"] = (cache, {"rec": rec})

    # a private cache below a world-writable directory without the sticky bit: anyone could rename the cache
    # away and put their own in its place
    above = root / "open"
    above.mkdir()
    above.chmod(0o777)
    cache = above / "cache"
    cache.mkdir(mode=0o700)
    setup.plant(cache)
    made["swappable-above"] = (cache, {"above": above})

    got = setup.run({case: cache for case, (cache, _) in made.items()})
    return {case: (cache, extra, got[case]) for case, (cache, extra) in made.items()}


def _case(cases: dict, name: str) -> tuple[Path, dict, dict]:
    if name not in cases:
        pytest.skip("chown to another user is not permitted here")
    return cases[name]


def _built_privately(got: dict, path: Path) -> None:
    """The planted library did not run, and the kernels answered the lookup from a build of this process's
    own at ``path`` (one call of the compiler), silently: the user has nothing to do."""
    assert not got["ran"], "the planted library's constructor ran"
    assert got["available"] and got["path"] == str(path) and got["kernels_used"] and got["match"]
    assert got["cc_calls"] == 1 and got["warnings"] == []


def _private_subdir(cache: Path) -> Path:
    sub = cache / str(os.geteuid())
    st = sub.lstat()
    assert stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and stat.S_IMODE(st.st_mode) == 0o700
    return sub


def test_a_library_of_another_user_in_a_world_writable_cache_is_not_loaded(setup, cases):
    shared, planted, got = _case(cases, "planted")
    _built_privately(got, _private_subdir(shared) / setup.name)  # in the per-user directory, created 0700
    lib, rec = planted["lib"], planted["rec"]  # left as they were
    assert lib.stat().st_uid == rec.stat().st_uid == NOBODY and lib.read_bytes() == setup.planted.read_bytes()


@pytest.mark.parametrize("case", ["group-writable", "other-writable"])
def test_a_cache_writable_by_others_is_not_trusted_even_with_this_users_files(setup, cases, case):
    cache, _, got = _case(cases, case)
    _built_privately(got, _private_subdir(cache) / setup.name)


def test_a_symlinked_library_is_not_followed(setup, cases):
    cache, planted, got = _case(cases, "symlinked")
    _built_privately(got, cache / setup.name)
    # built again in its place: the link itself was replaced by a regular file; its target is untouched
    assert stat.S_ISREG((cache / setup.name).lstat().st_mode)
    assert planted["target"].read_bytes() == setup.planted.read_bytes()


def test_a_record_of_another_owner_is_not_trusted(setup, cases):
    cache, planted, got = _case(cases, "foreign-record")
    _built_privately(got, cache / setup.name)
    assert planted["rec"].stat().st_uid == os.geteuid()  # the build wrote its own record


def test_a_swappable_directory_above_the_cache_leaves_the_torch_path_with_one_warning(setup, cases):
    cache, planted, got = _case(cases, "swappable-above")
    assert not got["ran"], "the planted library's constructor ran"
    assert not got["available"] and got["path"] is None and got["match"] and got["cc_calls"] == 0
    assert len(got["warnings"]) == 1
    assert f"({planted['above']} is writable by its group and others (mode 777))" in got["warnings"][0]
    assert "set TORCHENV_CACHE to a directory of your own" in got["warnings"][0]
    assert "fall back to torch" in got["warnings"][0]
    assert sorted(p.name for p in cache.iterdir()) == sorted([setup.name, setup.name + ".sha256"])


# The checks themselves, in this process (no build).

def test_only_regular_files_of_this_user_writable_by_no_one_else_pass(tmp_path):
    data = b"\x7fELF not really a library, but recorded"
    (tmp_path / "lib.so").write_bytes(data)
    (tmp_path / "lib.so.sha256").write_text(f"{len(data)} {hashlib.sha256(data).hexdigest()}")
    (tmp_path / "lib.so").chmod(0o644)
    (tmp_path / "lib.so.sha256").chmod(0o644)
    folder = os.open(tmp_path, os.O_RDONLY)
    try:
        fd = native._open_checked(folder, "lib.so")
        assert fd is not None
        assert os.fstat(fd).st_ino == (tmp_path / "lib.so").stat().st_ino
        os.close(fd)
        for p, mode in [("lib.so", 0o664), ("lib.so", 0o646), ("lib.so.sha256", 0o666)]:
            (tmp_path / p).chmod(mode)
            assert native._open_checked(folder, "lib.so") is None, (p, oct(mode))
            (tmp_path / p).chmod(0o644)
        (tmp_path / "lib.so").write_bytes(data[:-1] + b"!")  # the same size, another hash
        assert native._open_checked(folder, "lib.so") is None
        (tmp_path / "lib.so").unlink()
        os.mkfifo(tmp_path / "lib.so", 0o600)  # not a regular file (and opening it must not block)
        assert native._open_checked(folder, "lib.so") is None
    finally:
        os.close(folder)


def test_the_cache_directory_is_private_or_a_private_subdirectory_or_refused(tmp_path):
    euid = os.geteuid()
    own = tmp_path / "own" / "deeper"  # created missing, 0700
    fd, where = native._private_dir(own)
    os.close(fd)
    assert where == own and stat.S_IMODE(own.stat().st_mode) == 0o700
    sticky = tmp_path / "sticky"  # a shared cache, as /tmp is: this user's part of it
    sticky.mkdir()
    sticky.chmod(0o1777)
    fd, where = native._private_dir(sticky)
    os.close(fd)
    assert where == sticky / str(euid) and stat.S_IMODE(where.stat().st_mode) == 0o700
    fd, where = native._private_dir(sticky / "below")  # a sticky directory above is no risk
    os.close(fd)
    assert where == sticky / "below"
    # a per-user directory that is not private itself (someone made it first, or opened it up)
    (sticky / str(euid)).chmod(0o755 | 0o002)
    with pytest.raises(native._NotPrivate, match=r"per-user directory .* is writable by others \(mode 757\)$"):
        native._private_dir(sticky)
    group = tmp_path / "group"
    group.mkdir()
    group.chmod(0o775)
    with pytest.raises(native._NotPrivate, match=rf"^{group} is writable by its group \(mode 775\)$"):
        native._private_dir(group / "cache")
    # the configured path may be a link (the user's choice): the directory it resolves to is checked
    (tmp_path / "link").symlink_to(own)
    fd, where = native._private_dir(tmp_path / "link")
    os.close(fd)
    assert where == own
