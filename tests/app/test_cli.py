"""Issue 9, command line and file I/O: inputs never destroyed, NaN/inf maps refused or fixed, concurrent writers,
one-line errors, size options never silently ignored."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app.cli import main
from torchenv.core.finite import NonFiniteError, fix_nonfinite


def _equi(h=8, seed=0, c=3):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, c, h, 2 * h, generator=g) + 0.5


def _run(capsys, *args: str) -> tuple[int, str]:
    try:
        code = main(list(args))
    except KeyboardInterrupt:  # escaping, it would stop the whole test session
        pytest.fail("KeyboardInterrupt escaped the command line")
    return code, capsys.readouterr().err


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------- item 1


@pytest.fixture
def same_stem(tmp_path: Path) -> Path:
    c = tmp_path / "c"
    c.mkdir()
    io.write_equirect(c / "a.exr", _equi(seed=1))
    io.write_equirect(c / "a.png", _equi(seed=2) - 0.5)
    return c


def test_convert_into_its_own_directory_never_replaces_an_input(same_stem: Path, capsys):
    before = _tree(same_stem)
    code, err = _run(capsys, "convert", str(same_stem), str(same_stem), "--overwrite", "--quiet")
    line = _one_error_line(err)
    assert code == 2 and f"{same_stem / 'a.exr'}" in line and "is the input" in line
    assert _tree(same_stem) == before  # nothing written, nothing replaced


def test_two_inputs_with_one_output_are_refused_before_any_work(same_stem: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    code, err = _run(capsys, "convert", str(same_stem), str(out), "--overwrite", "--quiet")
    line = _one_error_line(err)
    assert code == 2 and str(same_stem / "a.exr") in line and str(same_stem / "a.png") in line
    assert str(out / "a.exr") in line
    assert not out.exists()  # not even the output directory


def test_an_output_that_is_one_face_file_of_the_input_is_refused(tmp_path: Path, capsys):
    io.write_cube(tmp_path / "f_{face}.exr", io.read_cube(_cube_file(tmp_path)), layout="faces")
    before = _tree(tmp_path)
    code, err = _run(capsys, "convert", str(tmp_path / "f_{face}.exr"), str(tmp_path / "f_px.exr"), "--to",
                     "equirect", "--overwrite", "--quiet")
    line = _one_error_line(err)
    assert code == 2 and str(tmp_path / "f_px.exr") in line and "f_{face}.exr" in line
    assert _tree(tmp_path) == before
    # and a face of a faces output that is the input (the plan holds every face file)
    io.write_equirect(tmp_path / "e_nz.exr", _equi())
    code, err = _run(capsys, "convert", str(tmp_path / "e_nz.exr"), str(tmp_path / "e.exr"), "--layout", "equirect",
                     "--out-layout", "faces", "--overwrite", "--quiet")
    assert code == 2 and str(tmp_path / "e_nz.exr") in _one_error_line(err)
    assert not (tmp_path / "e_px.exr").exists()


def _cube_file(d: Path) -> Path:
    io.write_cube(d / "src_cube.exr", torch.rand(1, 6, 3, 8, 8) + 0.1)
    return d / "src_cube.exr"


def test_a_symlinked_output_directory_is_seen_through(same_stem: Path, tmp_path: Path, capsys):
    (same_stem / "a.png").unlink()
    io.write_equirect(same_stem / "b.png", _equi(seed=3) - 0.5)
    link = tmp_path / "link"
    link.symlink_to(same_stem, target_is_directory=True)
    before = _tree(same_stem)
    code, err = _run(capsys, "convert", str(same_stem), str(link), "--ext", ".png", "--overwrite", "--quiet")
    assert code == 2 and str(same_stem / "b.png") in _one_error_line(err)
    assert _tree(same_stem) == before


# --------------------------------------------------------------------------------------------- item 2


def _with_bad(x: torch.Tensor, *where: tuple, value: float = float("inf")) -> torch.Tensor:
    x = x.clone()
    for w in where:
        x[w] = value
    return x


def test_readers_refuse_nonfinite_maps_naming_file_and_counts(tmp_path: Path):
    e = _with_bad(_equi(), (0, 0, 2, 3), (0, 1, 2, 3))
    e[0, 2, 5, 0] = float("nan")
    io.write_equirect(tmp_path / "sun.exr", e)
    for read in (io.read_equirect, io.read_env):
        with pytest.raises(NonFiniteError, match=r"sun\.exr.*1 NaN and 2 inf values \(in 2 texels\).*fix_nonfinite"):
            read(tmp_path / "sun.exr")
    cube = _with_bad(torch.rand(1, 6, 3, 8, 8), (0, 4, 0, 0, 0), value=float("nan"))
    io.write_cube(tmp_path / "c.exr", cube, layout="3x2")
    io.write_cube(tmp_path / "f_{face}.exr", cube, layout="faces")
    for path in ("c.exr", "f_{face}.exr", "f_px.exr"):
        for read in (io.read_cube, io.read_env):
            with pytest.raises(NonFiniteError, match=r"1 NaN and 0 inf values \(in 1 texel, face pz\)"):
                read(tmp_path / path)
    # A plain image (a G-buffer) is returned as stored.
    assert torch.isinf(io.read_image(tmp_path / "sun.exr")).sum() == 2


def test_readers_fix_nonfinite_and_report_how_many(tmp_path: Path):
    e = _with_bad(_equi(), (0, 0, 3, 0), (0, 0, 3, 15))  # both ends of a row: the fill must wrap in longitude
    e[0, 1, 7, 9] = float("nan")
    io.write_equirect(tmp_path / "sun.exr", e)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kind, got = io.read_env(tmp_path / "sun.exr", fix_nonfinite=True)
    assert kind == "equirect" and torch.isfinite(got).all()
    assert torch.equal(got, fix_nonfinite(e, wrap=True)[0])
    (w,) = [c.message for c in caught if isinstance(c.message, io.FixedNonFiniteWarning)]
    assert (w.count, w.nan, w.inf) == (3, 1, 2) and "sun.exr" in str(w)
    # Wrapped: the texel at column 0 took its value from column 14 too (clamped borders would not).
    assert got[0, 0, 3, 0] != fix_nonfinite(e, wrap=False)[0][0, 0, 3, 0]
    cube = _with_bad(torch.rand(1, 6, 3, 8, 8), (0, 0, 1, 0, 7), (0, 5, 0, 4, 4))
    io.write_cube(tmp_path / "c.exr", cube)
    with pytest.warns(io.FixedNonFiniteWarning, match=r"fixed 2 non-finite values in .*c\.exr"):
        got = io.read_cube(tmp_path / "c.exr", fix_nonfinite=True)
    assert torch.equal(got, fix_nonfinite(cube, wrap=False)[0])  # each face on its own


def test_convert_refuses_or_fixes_nonfinite_maps(tmp_path: Path, capsys):
    io.write_equirect(tmp_path / "sun.exr", _with_bad(_equi(), (0, 0, 2, 3)))
    code, err = _run(capsys, "convert", str(tmp_path / "sun.exr"), str(tmp_path / "o.exr"), "--quiet")
    line = _one_error_line(err)
    assert code == 1 and "sun.exr" in line and "0 NaN and 1 inf" in line and "--fix-nan" in line
    assert not (tmp_path / "o.exr").exists()
    code, err = _run(capsys, "convert", str(tmp_path / "sun.exr"), str(tmp_path / "o.exr"), "--fix-nan", "--quiet")
    assert code == 0 and "fixed 1 non-finite value in" in err and "sun.exr" in err
    assert torch.isfinite(io.read_cube(tmp_path / "o.exr")).all()


@pytest.fixture
def sun_env(tmp_path: Path) -> Path:
    env = _equi(16)
    env[0, :, 4, 7] = float("inf")  # a clipped sun
    io.write_equirect(tmp_path / "sun.exr", env)
    return tmp_path / "sun.exr"


def test_demo_with_an_inf_texel_errors_or_renders_finite(sun_env: Path, tmp_path: Path, capsys):
    base = ["demo", "--size", "16", "--views", "1", "--env", str(sun_env), "--quiet"]
    code, err = _run(capsys, *base, "--out", str(tmp_path / "a"))
    line = _one_error_line(err)
    assert code == 1 and "sun.exr" in line and "0 NaN and 3 inf values" in line and "--fix-nan" in line
    assert not (tmp_path / "a").exists()  # refused before any rendering
    code, err = _run(capsys, *base, "--out", str(tmp_path / "b"), "--fix-nan")
    assert code == 0 and "fixed 3 non-finite values" in err
    for f in sorted((tmp_path / "b" / "frames").glob("*.exr")):
        assert torch.isfinite(io.read_image(f)).all(), f
    from torchenv.core.procedural import default_cube_map

    assert torch.isfinite(default_cube_map(64)).all()  # the embedded map needs no check


def test_shade_with_an_inf_texel_errors_or_renders_finite(sun_env: Path, tmp_path: Path, capsys):
    n = torch.nn.functional.normalize(torch.randn(3, 12, 12), dim=0)
    io.write_image(tmp_path / "n.exr", n)
    io.write_image(tmp_path / "m.png", torch.ones(1, 12, 12))
    base = ["shade", "--normals", str(tmp_path / "n.exr"), "--mask", str(tmp_path / "m.png"), "--env", str(sun_env),
            "--lod", "pixel", "--quiet"]
    code, err = _run(capsys, *base, "--out", str(tmp_path / "a.exr"))
    assert code == 1 and "sun.exr" in _one_error_line(err) and not (tmp_path / "a.exr").exists()
    code, err = _run(capsys, *base, "--out", str(tmp_path / "b.exr"), "--fix-nan")
    assert code == 0 and "fixed 3 non-finite values" in err
    assert torch.isfinite(io.read_image(tmp_path / "b.exr")).all()


# --------------------------------------------------------------------------------------------- item 7

WRITERS, ROUNDS = 4, 4


def _racing_writer(k: int, src: str, out: str, barrier, results) -> None:
    import contextlib
    import io as pyio

    from torchenv import io as tio
    from torchenv.app.cli import main as cli_main

    for r in range(ROUNDS):
        err = pyio.StringIO()
        barrier.wait(timeout=120)
        with contextlib.redirect_stderr(err):
            code = cli_main(["convert", src, os.path.join(out, f"r{r}.exr"), "--quiet"])
        results.put(("convert", r, k, code, err.getvalue()))
        barrier.wait(timeout=120)
        try:  # a multi-file write: six faces, all from one writer or none
            tio.write_cube(os.path.join(out, f"f{r}_{{face}}.exr"), torch.full((6, 1, 4, 4), float(k)),
                           layout="faces")
            results.put(("faces", r, k, 0, ""))
        except FileExistsError as e:
            results.put(("faces", r, k, 1, str(e)))


def test_concurrent_writers_of_one_new_path_exactly_one_succeeds(tmp_path: Path):
    io.write_equirect(tmp_path / "src.exr", _equi())
    out = tmp_path / "out"
    out.mkdir()
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(WRITERS), ctx.Queue()
    procs = [ctx.Process(target=_racing_writer, args=(k, str(tmp_path / "src.exr"), str(out), barrier, results))
             for k in range(WRITERS)]
    for p in procs:
        p.start()
    got = [results.get(timeout=180) for _ in range(2 * WRITERS * ROUNDS)]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    for r in range(ROUNDS):
        conv = [g for g in got if g[:2] == ("convert", r)]
        # one wins; a loser that planned after the winner published is refused before any work (2), one that
        # lost the race to publish fails (1)
        codes = sorted(g[3] for g in conv)
        assert codes[0] == 0 and all(c in (1, 2) for c in codes[1:]), conv
        assert all("refusing to overwrite" in g[4] for g in conv if g[3])
        assert io.read_cube(out / f"r{r}.exr").shape == (1, 6, 3, 8, 8)
        faces = [g for g in got if g[:2] == ("faces", r)]
        (winner,) = [g[2] for g in faces if g[3] == 0]
        assert torch.equal(io.read_cube(out / f"f{r}_{{face}}.exr"), torch.full((1, 6, 1, 4, 4), float(winner)))
    assert not [f for f in os.listdir(out) if ".tmp-" in f]  # the losers left no temporary files


def _writer_stopped_before_publishing(path: str, how: str, ready) -> None:
    from torchenv import io as tio

    def stop(*args, **kwargs):
        if how == "killed":
            os._exit(9)  # as a SIGKILL would: the finished temporary file stays behind
        ready.set()
        time.sleep(600)  # a live writer, still between writing and publishing

    os.link = os.replace = stop
    tio.write_image(path, torch.zeros(3, 4, 8))


def test_next_write_removes_a_killed_writers_temporary_but_not_a_live_ones(tmp_path: Path):
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    dead = ctx.Process(target=_writer_stopped_before_publishing, args=(str(tmp_path / "a.exr"), "killed", ready))
    live = ctx.Process(target=_writer_stopped_before_publishing, args=(str(tmp_path / "b.exr"), "live", ready))
    dead.start()
    live.start()
    try:
        dead.join(timeout=120)
        assert dead.exitcode == 9 and ready.wait(timeout=120)
        leftover = [f for f in os.listdir(tmp_path) if f.startswith(".a.tmp-")]
        pending = [f for f in os.listdir(tmp_path) if f.startswith(".b.tmp-")]
        assert len(leftover) == 1 and len(pending) == 1
        (tmp_path / ".a.tmp-0123abcd.exr").write_bytes(b"x")  # an older naming, no pid: stale once old
        old = time.time() - 2 * 3600
        os.utime(tmp_path / ".a.tmp-0123abcd.exr", (old, old))
        (tmp_path / ".a.tmp-89abcdef.exr").write_bytes(b"x")  # the same, but fresh: kept
        (tmp_path / ".ab.tmp-0123abcd.exr").write_bytes(b"x")  # another file's: untouched
        os.utime(tmp_path / ".ab.tmp-0123abcd.exr", (old, old))
        io.write_image(tmp_path / "a.exr", torch.ones(3, 4, 8))
        io.write_image(tmp_path / "b.exr", torch.ones(3, 4, 8))
        names = set(os.listdir(tmp_path))
        assert leftover[0] not in names and ".a.tmp-0123abcd.exr" not in names
        assert {pending[0], ".a.tmp-89abcdef.exr", ".ab.tmp-0123abcd.exr", "a.exr", "b.exr"} <= names
    finally:
        live.kill()
        live.join(timeout=60)


def test_a_face_set_that_loses_a_race_takes_back_what_it_published(tmp_path: Path, monkeypatch):
    import torchenv.io as tio

    real = tio.images._oiio_write

    def another_writer_takes_py(tmp, arr, dtype, name):
        real(tmp, arr, dtype, name)
        if name.endswith("_nz.exr"):  # after the existence check, before publishing: a concurrent writer
            real(str(tmp_path / "e_py.exr"), arr[..., :1] * 0 + 7, dtype, "e_py.exr")

    monkeypatch.setattr(tio.images, "_oiio_write", another_writer_takes_py)
    with pytest.raises(FileExistsError, match="e_py.exr"):
        io.write_cube(tmp_path / "e.exr", torch.ones(6, 3, 4, 4), layout="faces")
    assert sorted(os.listdir(tmp_path)) == ["e_py.exr"]  # px and nx taken back, nothing half written
    assert torch.equal(io.read_image(tmp_path / "e_py.exr"), torch.full((1, 4, 4), 7.0))  # theirs, untouched


# --------------------------------------------------------------------------------------------- item 8


@pytest.mark.parametrize(
    "exc, code, words",
    [
        (RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: can't allocate memory:\n"
                      "you tried to allocate 24000000000000 bytes. Error code 12"), 1, "can't allocate memory"),
        (MemoryError(), 1, "out of memory"),
        (KeyboardInterrupt(), 130, "interrupted"),
        (AssertionError("internal"), 1, "AssertionError: internal"),
    ],
)
def test_any_error_is_one_line_and_a_nonzero_exit(tmp_path: Path, capsys, monkeypatch, exc, code, words):
    import torchenv.app.demo
    import torchenv.core.conversion

    def boom(*args, **kwargs):
        raise exc

    monkeypatch.setattr(torchenv.core.conversion, "equirect_to_cube", boom)
    monkeypatch.setattr(torchenv.app.demo, "run_demo", boom)
    io.write_equirect(tmp_path / "e.exr", _equi())
    got, err = _run(capsys, "convert", str(tmp_path / "e.exr"), str(tmp_path / "o.exr"), "--quiet")
    assert got == code and words in _one_error_line(err)
    got, err = _run(capsys, "demo", "--out", str(tmp_path / "d"), "--quiet")
    assert got == code and words in _one_error_line(err)


def test_one_input_that_crashes_does_not_stop_the_others(tmp_path: Path, capsys, monkeypatch):
    import torchenv.core.conversion

    real = torchenv.core.conversion.equirect_to_cube

    def crash_on_height_16(equi, *args, **kwargs):
        if equi.shape[-2] == 16:
            raise RuntimeError("CUDA error: an illegal memory access was encountered\nCompile with ...")
        return real(equi, *args, **kwargs)

    monkeypatch.setattr(torchenv.core.conversion, "equirect_to_cube", crash_on_height_16)
    d = tmp_path / "in"
    d.mkdir()
    io.write_equirect(d / "a.exr", _equi(16))
    io.write_equirect(d / "b.exr", _equi(8))
    code, err = _run(capsys, "convert", str(d), str(tmp_path / "out"), "--quiet")
    assert code == 1 and "illegal memory access" in err and "failed: " in err and "Traceback" not in err
    assert sorted(os.listdir(tmp_path / "out")) == ["b.exr"]


def test_a_size_that_cannot_be_allocated_is_one_line(tmp_path: Path, capsys):
    code, err = _run(capsys, "convert", "@default", str(tmp_path / "o.exr"), "--height", str(10**6), "--quiet")
    assert code == 1 and "memory" in _one_error_line(err).lower()
    assert not (tmp_path / "o.exr").exists()


# --------------------------------------------------------------------------------------------- item 9


def test_size_options_are_never_silently_ignored(tmp_path: Path, capsys):
    cube = tmp_path / "c.exr"
    io.write_cube(cube, torch.rand(1, 6, 3, 8, 8))
    io.write_equirect(tmp_path / "e.exr", _equi(8))
    refused = [
        ([str(cube), str(tmp_path / "o1.exr"), "--to", "cube", "--face-size", "16"],
         "already a cube map of face size 8"),
        ([str(tmp_path / "e.exr"), str(tmp_path / "o2.exr"), "--to", "equirect", "--height", "4"],
         "already an equirect map of height 8"),
        ([str(cube), str(tmp_path / "o3.exr"), "--face-size", "16"], "converts to an equirect map"),
        ([str(tmp_path / "e.exr"), str(tmp_path / "o4.exr"), "--height", "16"], "converts to a cube map"),
    ]
    for args, words in refused:
        code, err = _run(capsys, "convert", *args, "--quiet")
        assert code == 2 and words in _one_error_line(err), (args, err)
    assert sorted(os.listdir(tmp_path)) == ["c.exr", "e.exr"]
    # The same size is a relayout, not a resize; the embedded map is baked at the size asked for.
    assert main(["convert", str(cube), str(tmp_path / "v.exr"), "--to", "cube", "--face-size", "8",
                 "--out-layout", "vcross", "--quiet"]) == 0
    assert torch.equal(io.read_cube(tmp_path / "v.exr"), io.read_cube(cube))
    assert main(["convert", "@default", str(tmp_path / "d.exr"), "--to", "cube", "--face-size", "8", "--quiet"]) == 0
    assert io.read_cube(tmp_path / "d.exr").shape == (1, 6, 3, 8, 8)
