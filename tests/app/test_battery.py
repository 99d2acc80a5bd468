"""One battery of hostile file cases run against every command: each is refused before any work, with exit
status 2 and a one-line message, and every input is left byte-identical.

The guarantee lives in one place (:class:`torchenv._files.OutputPlan`, used by every command's plan); this
battery checks that it holds for every command and every output option (``--out``, ``--report``, ``--resume``,
``--overwrite``, directory outputs, symbolic and hard links to an input).
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app.cli import main
from torchenv.core.conversion import cube_to_equirect


@dataclass
class Files:
    """The inputs every case starts from, in a fresh directory."""

    root: Path
    env: Path  # an equirect map 8 x 16
    normals: Path  # a G-buffer 8 x 8
    mask: Path
    maps: Path  # a directory of two maps

    def snapshot(self) -> dict[str, bytes]:
        """Every regular file under the root, by path: the inputs and whatever a case planted."""
        out = {}
        for dirpath, _, names in os.walk(self.root):
            for n in names:
                p = os.path.join(dirpath, n)
                if os.path.isfile(p) and not os.path.islink(p):
                    out[p] = Path(p).read_bytes()
        return out


@pytest.fixture
def files(tmp_path: Path) -> Files:
    torch.manual_seed(0)
    env = tmp_path / "sky.exr"
    io.write_equirect(env, torch.rand(1, 3, 8, 16) + 0.1)
    n = torch.nn.functional.normalize(torch.randn(3, 8, 8), dim=0)
    io.write_image(tmp_path / "n.exr", n)
    io.write_image(tmp_path / "m.png", torch.ones(1, 8, 8))
    maps = tmp_path / "maps"
    maps.mkdir()
    for k in range(2):
        io.write_equirect(maps / f"e{k}.exr", torch.rand(1, 3, 8, 16) + 0.1)
    return Files(tmp_path, env, tmp_path / "n.exr", tmp_path / "m.png", maps)


DEMO = ["--size", "16", "--views", "1", "--env-size", "16", "--quiet"]


@dataclass(frozen=True)
class Command:
    """How one command names its input (``src``) and its output (``out``) on the command line."""

    name: str
    argv: Callable[[Files, Path | str, Path | str], list[str]]  # (files, src, out) -> argv
    src: Callable[[Files], Path]  # its default input
    out_is_dir: bool  # the output is a directory (bake, demo, a directory convert)
    file_in_out: str | None  # for a directory output: one of the files it writes there
    options: tuple[str, ...] = ()  # the batch options it has (--report, --resume)


COMMANDS = [
    Command("convert", lambda f, s, o: ["convert", str(s), str(o), "--to", "cube", "--quiet"],
            lambda f: f.env, False, None, ("--report", "--resume")),
    Command("convert-dir", lambda f, s, o: ["convert", str(s), str(o), "--quiet"], lambda f: f.maps, True,
            "e0.exr", ("--report", "--resume")),
    # a square image read as a perspective mirror ball through a mask: the mask is an input as well
    Command("convert-ball", lambda f, s, o: ["convert", str(s), str(o), "--from", "mirrorball", "--ball-fov", "30",
                                             "--mask", str(f.mask), "--to", "cube", "--quiet"],
            lambda f: f.normals, False, None, ("--report", "--resume")),
    Command("bake", lambda f, s, o: ["bake", str(s), str(o), "--roughness", "0", "1", "--lut-size", "4",
                                     "--quiet"], lambda f: f.env, True, "brdf_lut.exr", ("--report", "--resume")),
    Command("demo", lambda f, s, o: ["demo", "--env", str(s), "--out", str(o), *DEMO], lambda f: f.env, True,
            "summary.json"),
    Command("shade", lambda f, s, o: ["shade", "--normals", str(s), "--mask", str(f.mask), "--out", str(o),
                                      "--env-size", "16", "--quiet"], lambda f: f.normals, False, None),
]
IDS = [c.name for c in COMMANDS]


class _Hung(BaseException):  # not an Exception: the command line's catch-all must not swallow it
    pass


def _run(capsys, argv: list[str]) -> tuple[int, str]:
    """``torchenv ARGV`` in this process, bounded: a command that blocks (on a FIFO) fails the test."""
    def hung(signum, frame):
        raise _Hung(f"torchenv {' '.join(argv)} hung")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    return code, capsys.readouterr().err


def _refused(capsys, files: Files, argv: list[str], *words: str) -> str:
    before = files.snapshot()
    code, err = _run(capsys, argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (argv, err)
    assert len(lines) == 1 and lines[0].startswith("torchenv ") and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    after = files.snapshot()
    assert {p: after.get(p) for p in before} == before  # every input, and every planted file, byte-identical
    assert set(after) == set(before), sorted(set(after) - set(before))  # and nothing written
    return lines[0]


def _target(cmd: Command, files: Files, where: Path) -> tuple[Path, Path]:
    """``(out argument, the file the command would write)`` for an output placed at ``where``'s directory."""
    if cmd.out_is_dir:
        planted = where / ("frames/v0_radial.exr" if cmd.name == "demo" else cmd.file_in_out)
        return where, planted
    return where / "out.exr", where / "out.exr"


# --------------------------------------------------------------------------------------------- the cases


@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
@pytest.mark.parametrize("link", ["same", "symlink", "hardlink"])
def test_an_output_that_is_an_input_is_refused_even_with_overwrite(cmd: Command, link: str, files: Files, capsys):
    out_dir = files.root / "out"
    out_dir.mkdir()
    out, planted = _target(cmd, files, out_dir)
    src = cmd.src(files)
    if cmd.name == "convert-dir":  # the directory's input e0.exr is linked into the output directory
        victim = files.maps / "e0.exr"
    elif link == "same":  # the input lies where the command writes
        planted.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, planted)
        src = victim = planted
    else:
        victim = src
    if link == "same" and cmd.name == "convert-dir":
        out = files.maps  # the output directory is the input directory: e0.exr would be written over itself
    elif link != "same":
        planted.parent.mkdir(parents=True, exist_ok=True)
        if link == "symlink":
            planted.symlink_to(victim)
        else:
            os.link(victim, planted)
    if cmd.name != "convert-dir" and link == "same" and not cmd.out_is_dir:
        out = src
    _refused(capsys, files, [*cmd.argv(files, src, out), "--overwrite"], "is the input", "never overwritten")


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if "--report" in c.options], ids=lambda c: c.name)
def test_a_report_that_is_an_input_or_an_output_is_refused(cmd: Command, files: Files, capsys):
    src = cmd.src(files)
    victim = files.maps / "e1.exr" if cmd.name == "convert-dir" else src
    out = files.root / ("out" if cmd.out_is_dir else "out.exr")
    _refused(capsys, files, [*cmd.argv(files, src, out), "--report", str(victim)], f"--report {victim}", "input")
    inside, _ = _target(cmd, files, files.root / "o2")
    written = (files.root / "o2" / cmd.file_in_out) if cmd.out_is_dir else files.root / "o2" / "out_px.exr"
    argv = [*cmd.argv(files, src, inside), "--report", str(written)]
    if not cmd.out_is_dir:
        argv += ["--out-layout", "faces"]
        (files.root / "o2").mkdir()
    _refused(capsys, files, argv, f"--report {written}", "is the output")


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if "--resume" in c.options], ids=lambda c: c.name)
def test_resume_never_takes_an_input_for_an_output(cmd: Command, files: Files, capsys):
    # torchenv bake d/brdf_lut.exr d --resume: the input is one of the outputs
    out_dir = files.root / "d"
    out_dir.mkdir()
    out, planted = _target(cmd, files, out_dir)
    if cmd.name == "convert-dir":
        src, out = files.maps, files.maps
    else:
        shutil.copy(cmd.src(files), planted)
        src = planted
        out = out if cmd.out_is_dir else planted
    _refused(capsys, files, [*cmd.argv(files, src, out), "--resume"], "is the input")


@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
def test_an_existing_output_without_overwrite_is_refused_before_any_work(cmd: Command, files: Files, capsys):
    out_dir = files.root / "out"
    out_dir.mkdir()
    out, planted = _target(cmd, files, out_dir)
    planted.parent.mkdir(parents=True, exist_ok=True)
    planted.write_bytes(b"someone else's file")
    _refused(capsys, files, cmd.argv(files, cmd.src(files), out), "refusing to overwrite", str(planted))


@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
def test_a_missing_output_directory_names_the_path_given(cmd: Command, files: Files, capsys):
    if cmd.out_is_dir:  # an output directory is made with its parents; a file output's directory is not
        out, option = files.root / "new" / "deeper", [] if "--report" not in cmd.options else ["--report"]
        if not option:
            pytest.skip(f"{cmd.name} writes only into the directory it makes")
        report = files.root / "missing" / "r.json"
        line = _refused(capsys, files, [*cmd.argv(files, cmd.src(files), out), "--report", str(report)],
                        str(report), "does not exist")
    else:
        out = files.root / "missing" / "out.exr"
        line = _refused(capsys, files, cmd.argv(files, cmd.src(files), out), str(out), "does not exist")
    assert ".tmp-" not in line


@pytest.mark.parametrize("kind", ["fifo", "directory"])
@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
def test_a_fifo_or_a_directory_where_an_output_file_goes_is_refused_without_hanging(cmd: Command, kind: str,
                                                                                     files: Files, capsys):
    out_dir = files.root / "out"
    out_dir.mkdir()
    out, planted = _target(cmd, files, out_dir)
    planted.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(planted) if kind == "fifo" else planted.mkdir()
    word = "a FIFO" if kind == "fifo" else "a directory"
    _refused(capsys, files, [*cmd.argv(files, cmd.src(files), out), "--overwrite"], str(planted), word)


@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
def test_a_fifo_or_a_directory_as_the_input_is_refused_without_hanging(cmd: Command, files: Files, capsys):
    if cmd.name == "convert-dir":  # in a directory a FIFO is not an image: left out, the maps are converted
        os.mkfifo(files.maps / "pipe.exr")
        code, err = _run(capsys, cmd.argv(files, files.maps, files.root / "out"))
        assert code == 0 and sorted(os.listdir(files.root / "out")) == ["e0.exr", "e1.exr"], err
        return
    # convert and bake take a directory of inputs; where a command reads a file, a directory is refused too
    for kind in ("fifo",) if cmd.name.split("-")[0] in ("convert", "bake") else ("fifo", "directory"):
        src = files.root / f"in_{kind}.exr"
        os.mkfifo(src) if kind == "fifo" else src.mkdir()
        out = files.root / ("out" if cmd.out_is_dir else "out.exr")
        _refused(capsys, files, cmd.argv(files, src, out), str(src), "a FIFO" if kind == "fifo" else "a directory")


def _read_only_dir(path: Path) -> list[str] | None:
    """A command prefix that runs with ``path`` read-only, or None where this cannot be arranged: as root
    (who writes into a mode-0555 directory) a read-only bind mount in a private mount namespace."""
    if os.geteuid() != 0:
        path.chmod(0o555)
        return []
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return None
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        return None
    return ["unshare", "-m", "sh", "-c", f'mount --bind "{path}" "{path}" && mount -o remount,ro,bind "{path}" '
            f'"{path}" && exec "$@"', "sh"]


@pytest.mark.parametrize("cmd", COMMANDS, ids=IDS)
def test_a_read_only_output_directory_is_refused_before_any_work(cmd: Command, files: Files):
    ro = files.root / "ro"
    ro.mkdir()
    prefix = _read_only_dir(ro)
    if prefix is None:
        pytest.skip("no way to make a directory read-only for root here (unshare -m)")
    out = ro if cmd.out_is_dir else ro / "out.exr"
    before = files.snapshot()
    try:
        r = subprocess.run([*prefix, sys.executable, "-m", "torchenv.app.cli",
                            *cmd.argv(files, cmd.src(files), out)], capture_output=True, text=True, timeout=120)
    finally:
        ro.chmod(0o755)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "not writable" in lines[0] and str(ro) in lines[0], r.stderr
    assert files.snapshot() == before and os.listdir(ro) == []


def test_the_battery_covers_every_command():
    from torchenv.app.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert {c.name.split("-")[0] for c in COMMANDS} == set(sub.choices)


def test_no_command_writes_through_anything_but_the_plan(files: Files, capsys):
    """A successful run of each command, for contrast: what the plan allows is written, and no temporary
    file is left behind."""
    for cmd in COMMANDS:
        out, _ = _target(cmd, files, files.root / f"ok_{cmd.name}")
        if not cmd.out_is_dir:
            out.parent.mkdir()
        code, err = _run(capsys, cmd.argv(files, cmd.src(files), out))
        assert code == 0, (cmd.name, err)
    leftovers = [p for p in files.snapshot() if ".tmp-" in os.path.basename(p)]
    assert leftovers == []
    assert all(stat.S_ISREG(os.stat(p).st_mode) for p in files.snapshot())


# --------------------------------------------------------------------------------------------- issue 20 items


def _damage_middle(path: Path) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)  # zeroed inside the compressed pixel data, size unchanged
    path.write_bytes(bytes(data))


def test_resume_redoes_an_output_damaged_in_the_middle(files: Files, capsys):
    big = files.root / "big"
    big.mkdir()
    for k in range(2):
        io.write_equirect(big / f"e{k}.exr", torch.rand(1, 3, 64, 128) + 0.1)
    out = files.root / "out"
    assert _run(capsys, ["convert", str(big), str(out), "--quiet"])[0] == 0
    fresh = {p: p.read_bytes() for p in out.iterdir()}
    _damage_middle(out / "e1.exr")
    assert io.verify_image(out / "e1.exr") is not None  # what --resume verifies: every pixel decodes, finite
    stamp = (out / "e0.exr").stat().st_mtime_ns
    assert main(["convert", str(big), str(out), "--resume"]) == 0
    assert "converted 2 of 2 (1 already complete)" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in out.iterdir()} == fresh  # redone, byte for byte
    assert (out / "e0.exr").stat().st_mtime_ns == stamp  # the complete one not even rewritten


def test_a_directory_holding_one_cube_face_set_is_one_input(files: Files, capsys):
    faces = files.root / "faces"
    faces.mkdir()
    cube = torch.rand(1, 6, 3, 8, 8) + 0.1
    io.write_cube(faces / "sky.exr", cube, layout="faces")
    io.write_equirect(faces / "other.exr", torch.rand(1, 3, 8, 16))
    out = files.root / "out"
    code, _ = _run(capsys, ["convert", str(faces), str(out), "--quiet"])
    assert code == 0 and sorted(os.listdir(out)) == ["other.exr", "sky.exr"]  # not six outputs
    assert torch.equal(io.read_equirect(out / "sky.exr"), cube_to_equirect(cube, 8))


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_shade_refuses_an_exposure_that_would_blacken_the_image(files: Files, capsys, value: str):
    out = files.root / "o.png"
    _refused(capsys, files, ["shade", "--normals", str(files.normals), "--mask", str(files.mask), "--out",
                             str(out), "--env-size", "16", "--exposure", value], "--exposure", value)


def test_bake_refuses_a_table_or_a_map_it_has_no_memory_for_before_any_work(files: Files, capsys):
    _refused(capsys, files, ["bake", str(files.env), str(files.root / "out"), "--lut-size", "100000"],
             "--lut-size", "needs about", "GiB")
    # A map whose prefilter needs more than this process may map (RLIMIT_AS): refused from its header alone.
    big = files.root / "big.exr"
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(8192, 4096, 3, "half")
    spec.tile_width = spec.tile_height = 64
    out = oiio.ImageOutput.create(str(big))
    assert out.open(str(big), spec)
    out.close()  # no tiles written: a small file with a large header
    code = f"""
import resource, sys
from torchenv.app.cli import main
vm = next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status") if ln.startswith("VmSize"))
resource.setrlimit(resource.RLIMIT_AS, (vm + (1 << 30), resource.RLIM_INFINITY))
sys.exit(main(["bake", {str(big)!r}, {str(files.root / "out2")!r}, "--quiet"]))
"""
    before = files.snapshot()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "big.exr" in lines[0] and "needs about" in lines[0], r.stderr
    assert files.snapshot() == before and not (files.root / "out2").exists()
