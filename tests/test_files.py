"""The one file writer (:mod:`torchenv._files`), checked over every kind of file the package writes: images,
cube-face sets, JSON, raw bytes (the kernel library's path), ONNX models. For each: of concurrent writers of
one new path exactly one wins, a killed writer's temporary file is removed by the next write, a missing
directory is named as given, a FIFO or a directory where the file goes is refused without hanging, and a
failed write leaves nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from torchenv import _files

Writer = Callable[[Path, int, bool], None]  # (path, which writer, overwrite)


def _image(path: Path, k: int, overwrite: bool) -> None:
    from torchenv import io

    io.write_image(path, torch.full((3, 4, 4), float(k)), overwrite=overwrite)


def _faces(path: Path, k: int, overwrite: bool) -> None:
    from torchenv import io

    io.write_cube(path, torch.full((6, 1, 4, 4), float(k)), layout="faces", overwrite=overwrite)


def _json(path: Path, k: int, overwrite: bool) -> None:
    _files.write_json(path, {"writer": k}, overwrite=overwrite)


def _bytes(path: Path, k: int, overwrite: bool) -> None:
    _files.write_bytes(path, f"writer {k}".encode() * 1000, overwrite=overwrite, mode=0o644)


def _onnx(path: Path, k: int, overwrite: bool) -> None:
    from torchenv.export import export_onnx

    class Add(torch.nn.Module):
        def forward(self, x):
            return x + k

    export_onnx(Add(), (torch.ones(2),), path, overwrite=overwrite)


WRITERS: dict[str, tuple[Writer, str]] = {"image": (_image, "a.exr"), "faces": (_faces, "a_px.exr"),
                                           "json": (_json, "a.json"), "bytes": (_bytes, "a.so"),
                                           "onnx": (_onnx, "a.onnx")}


def _target(tmp_path: Path, kind: str) -> tuple[Path, list[Path]]:
    """The path a writer is given and the files it makes."""
    name = WRITERS[kind][1]
    if kind == "faces":
        return tmp_path / "a.exr", [tmp_path / f"a_{f}.exr" for f in ("px", "nx", "py", "ny", "pz", "nz")]
    return tmp_path / name, [tmp_path / name]


# One racer: a fresh interpreter (as a separate command would be) that writes ``path`` as soon as ``go`` exists.
_RACER = """
import os, sys, time
from pathlib import Path
import torch
kind, path, k, go = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
from torchenv import _files, io
def write():
    if kind == "image":
        io.write_image(path, torch.full((3, 4, 4), float(k)))
    elif kind == "faces":
        io.write_cube(path, torch.full((6, 1, 4, 4), float(k)), layout="faces")
    elif kind == "json":
        _files.write_json(path, {"writer": k})
    elif kind == "bytes":
        _files.write_bytes(path, f"writer {k}".encode() * 1000, mode=0o644)
    else:
        from torchenv.export import export_onnx
        class Add(torch.nn.Module):
            def forward(self, x):
                return x + k
        export_onnx(Add(), (torch.ones(2),), path)
print("ready", flush=True)
while not os.path.exists(go):
    time.sleep(0.001)
try:
    write()
    print("won")
except FileExistsError:
    print("refused")
"""


@pytest.mark.parametrize("kind", list(WRITERS))
def test_of_concurrent_writers_of_a_new_path_exactly_one_wins(tmp_path: Path, kind: str):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    path, made = _target(out_dir, kind)
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, kind, str(path), str(k), str(go)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(4)]
    for p in procs:  # every racer imported and ready: then they start at once
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
    go.touch()
    outcomes = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        outcomes.append(out.strip() or err[-2000:])
    assert outcomes.count("won") == 1 and outcomes.count("refused") == 3, outcomes
    assert sorted(os.listdir(out_dir)) == sorted(p.name for p in made)  # no temporary file left behind


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("kind", list(WRITERS))
def test_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path: Path, kind: str):
    write = WRITERS[kind][0]
    path, made = _target(tmp_path, kind)
    stem, ext = os.path.splitext(made[0].name)
    debris = tmp_path / f".{stem}.tmp-{_dead_pid()}-{_files._host_id()}-0123abcd{ext}"
    live = tmp_path / f".{stem}.tmp-{os.getppid()}-{_files._host_id()}-89abcdef{ext}"  # a running writer's
    debris.write_bytes(b"half a file")
    live.write_bytes(b"being written")
    write(path, 1, False)
    assert not debris.exists() and live.exists()
    assert sorted(os.listdir(tmp_path)) == sorted([live.name, *(p.name for p in made)])


@pytest.mark.parametrize("kind", list(WRITERS))
def test_a_missing_directory_is_named_as_given(tmp_path: Path, kind: str):
    if kind == "onnx":
        pytest.skip("export_onnx makes the directory of its model")
    write = WRITERS[kind][0]
    path = tmp_path / "missing" / WRITERS[kind][1].replace("_px", "")
    with pytest.raises(FileNotFoundError) as e:
        write(path, 1, False)
    assert str(tmp_path / "missing") in str(e.value) and ".tmp-" not in str(e.value)
    assert not (tmp_path / "missing").exists()


@pytest.mark.parametrize("what", ["fifo", "directory"])
@pytest.mark.parametrize("kind", list(WRITERS))
def test_a_fifo_or_a_directory_in_the_way_is_refused_without_hanging(tmp_path: Path, kind: str, what: str):
    write = WRITERS[kind][0]
    path, made = _target(tmp_path, kind)
    os.mkfifo(made[0]) if what == "fifo" else made[0].mkdir()
    with pytest.raises(OSError, match="a FIFO" if what == "fifo" else "a directory"):
        write(path, 1, True)
    assert os.listdir(tmp_path) == [made[0].name]


def test_a_failed_write_leaves_nothing_and_the_set_is_all_or_nothing(tmp_path: Path):
    def fails(tmp: str) -> None:
        Path(tmp).write_bytes(b"partial")
        raise RuntimeError("disk on fire")

    ok = _files._bytes_writer(b"fine", None, None)
    with pytest.raises(RuntimeError, match="disk on fire"):
        _files.publish_all([(tmp_path / "a.bin", ok), (tmp_path / "b.bin", fails)])
    assert os.listdir(tmp_path) == []
    (tmp_path / "b.bin").write_bytes(b"theirs")  # a concurrent writer got there first: a.bin is taken back
    with pytest.raises(FileExistsError):
        _files.publish_all([(tmp_path / "a.bin", ok), (tmp_path / "b.bin", ok)])
    assert os.listdir(tmp_path) == ["b.bin"] and (tmp_path / "b.bin").read_bytes() == b"theirs"


def test_a_write_interrupted_by_ctrl_c_leaves_nothing(tmp_path: Path):
    def interrupted(tmp: str) -> None:
        Path(tmp).write_bytes(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _files.publish(tmp_path / "a.json", interrupted)
    assert os.listdir(tmp_path) == []


def test_the_plan_refuses_an_output_that_is_an_input_through_any_link(tmp_path: Path):
    src = tmp_path / "in.exr"
    src.write_bytes(b"input")
    (tmp_path / "soft.exr").symlink_to(src)
    os.link(src, tmp_path / "hard.exr")
    for out in ("in.exr", "soft.exr", "hard.exr", "./in.exr"):
        plan = _files.OutputPlan(overwrite=True)
        plan.read(src)
        plan.write(tmp_path / out)
        with pytest.raises(_files.PlanError, match="is the input"):
            plan.check()
    assert src.read_bytes() == b"input"
