"""Issue 13, batch jobs without starting Ray: the engine interface, the local engine, --resume, and bad input
(refused before any work, or failing only its own task). The Ray runs are in test_ray.py."""

from __future__ import annotations

import os
import socket
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app import engine, jobs
from torchenv.app import journal as jn
from torchenv.app import ray as rayeng
from torchenv.app.cli import main


def _equi(h=8, seed=0):
    return torch.rand(1, 3, h, 2 * h, generator=torch.Generator().manual_seed(seed)) + 0.5


def _run(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    got = capsys.readouterr()
    return code, got.out, got.err


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _snapshot(d: Path) -> dict[str, tuple[bytes, int, int]]:
    return {str(p.relative_to(d)): (p.read_bytes(), p.stat().st_ino, p.stat().st_mtime_ns)
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def maps(tmp_path: Path) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        io.write_equirect(d / f"e{i}.exr", _equi(8, i))
    return d


# --------------------------------------------------------------------------------------------- the engine


def _double(task: dict) -> dict:
    if task["x"] < 0:
        raise ValueError(f"negative x\n  {task['x']}")
    return {"y": 2 * task["x"]}


def test_run_tasks_local_gives_one_result_per_task_in_order_and_a_failure_stays_its_own():
    seen = []
    got = engine.run_tasks([{"x": 1}, {"x": -1}, {"x": 3}], _double, on_result=seen.append)
    assert [(r.index, r.ok, r.record, r.error) for r in got] == [
        (0, True, {"y": 2}, ""), (1, False, {}, "negative x -1"), (2, True, {"y": 6}, "")]
    assert seen == got and {r.node for r in got} == {"local"} and {r.pid for r in got} == {os.getpid()}
    assert engine.run_tasks([], _double) == []


def _path_result(task: dict) -> dict:
    return {"out": Path(task["x"])}


def test_tasks_and_results_must_be_json_on_either_engine():
    with pytest.raises(TypeError, match="not JSON serializable"):
        engine.run_tasks([{"x": Path("a")}], _double)  # refused before any task runs
    (got,) = engine.run_tasks([{"x": "a"}], _path_result)
    assert not got.ok and "Path is not JSON serializable" in got.error


def test_run_tasks_refuses_unknown_engines_and_ray_options_on_the_local_engine():
    with pytest.raises(ValueError, match="unknown engine 'spark'; use one of local, ray"):
        engine.run_tasks([], _double, engine="spark")
    with pytest.raises(ValueError, match="options of the ray engine"):
        engine.run_tasks([], _double, address="auto")
    with pytest.raises(ValueError, match="num_cpus must be >= 1, got 0"):
        engine.run_tasks([], _double, engine="ray", num_cpus=0)
    with pytest.raises(ValueError, match="max_retries must be an int >= 0, got -1"):  # not Ray's "forever"
        engine.run_tasks([], _double, engine="ray", max_retries=-1)


def test_group_sizes_shrink_to_single_tasks_and_cover_every_task_once():
    assert rayeng.group_sizes(64, 2) == [8, 8, 8, 8, 8, 6, 5, 4, 3, 2, 1, 1, 1, 1]  # the benchmark's job
    # test_ray's cluster job: its first two groups go to the two nodes at once
    assert rayeng.group_sizes(8, 2) == [2, 2, 1, 1, 1, 1]
    assert rayeng.group_sizes(0, 2) == [] and rayeng.group_sizes(5, 0.5) == [3, 1, 1]  # a fraction of a CPU: one
    for n in range(1, 300):
        for cpus in (1, 2, 3, 16):
            sizes = rayeng.group_sizes(n, cpus)
            assert sum(sizes) == n and sizes == sorted(sizes, reverse=True), (n, cpus)
            assert 1 <= min(sizes) and max(sizes) <= rayeng.MAX_GROUP
            # a job that fits GROUP_SHARE tasks per CPU goes one task per Ray task; a bigger one ends with at least
            # GROUP_SHARE * cpus - 1 single tasks (the CPUs finish together)
            share = rayeng.GROUP_SHARE * cpus
            tail = n if n <= share else share - 1
            assert sizes[-tail:] == [1] * tail, (n, cpus)


def _publish(task: dict) -> dict:
    """Write the task's output as the commands do: refusing an existing one; die first where the task says so."""
    import signal

    if task.get("die") and not os.path.exists(task["die"]):
        Path(task["die"]).write_text("")
        os.kill(os.getpid(), signal.SIGKILL)
    with open(task["out"], "x") as f:  # "x": an existing output is refused, as without --overwrite
        f.write(str(task["x"]))
    if task["x"] < 0:
        raise ValueError(f"negative x {task['x']}")
    return {"y": 2 * task["x"]}


def test_a_group_rerun_after_its_process_was_killed_runs_only_what_did_not_finish(tmp_path: Path):
    import multiprocessing

    journal = tmp_path / "journal"
    journal.mkdir()
    items = [(0, {"x": 1, "out": str(tmp_path / "0")}), (1, {"x": -1, "out": str(tmp_path / "1")}),
             (2, {"x": 3, "out": str(tmp_path / "2"), "die": str(tmp_path / "died")}),
             (3, {"x": 4, "out": str(tmp_path / "3")})]
    # The first attempt dies (SIGKILL) in task 2, after tasks 0 and 1 published their outputs.
    child = multiprocessing.get_context("fork").Process(target=jn.run_group,
                                                        args=(items, _publish, jn.Journal(str(journal)), 4))
    child.start()
    child.join(60)
    assert child.exitcode == -9 and (tmp_path / "died").exists() and not (tmp_path / "3").exists()
    got = jn.run_group(items, _publish, jn.Journal(str(journal)), 4)  # the rerun, as Ray makes it
    assert [(r.index, r.ok, r.record, r.error) for r in got] == [
        (0, True, {"y": 2}, ""), (1, False, {}, "negative x -1"), (2, True, {"y": 6}, ""), (3, True, {"y": 8}, "")]
    # tasks 0 and 1 were not run again (they would have met their own outputs): their results are the first run's
    assert got[0].pid == got[1].pid == child.pid != got[2].pid == got[3].pid == os.getpid()
    assert [(tmp_path / str(i)).read_text() for i in range(4)] == ["1", "-1", "3", "4"]
    assert jn.run_group(items, _never, jn.Journal(str(journal)), 4) == got  # a third run: everything recorded


def _never(task: dict) -> dict:
    raise AssertionError(f"ran {task} again")


def test_a_task_whose_attempts_all_died_fails_alone_without_another_and_the_group_goes_on(tmp_path: Path):
    (tmp_path / "0.tries").write_text("4")  # four attempts began, none finished: each killed its process
    (tmp_path / "1.tries").write_text("1")  # one began and died: it runs again
    ran = []

    def fn(task: dict) -> dict:
        ran.append(task["x"])
        warnings.warn(f"x is {task['x']}", stacklevel=1)
        return {"y": task["x"]}

    got = jn.run_group([(0, {"x": 0}), (1, {"x": 1}), (2, {"x": 2})], fn, jn.Journal(str(tmp_path)), 4)
    assert ran == [1, 2] and [r.ok for r in got] == [False, True, True]
    assert got[0].error == "its Ray task failed 4 times: " + jn.WORKER_DIED
    assert [r.notes for r in got] == [[], ["x is 1"], ["x is 2"]]  # a task's warnings travel in its result
    assert (tmp_path / "1.tries").read_text() == "2" and (tmp_path / "2.tries").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.json", "0.tries", "1.json", "1.tries", "2.json",
                                                          "2.tries"]  # no temporary file left
    assert jn.run_group([(0, {"x": 0})], fn, None, 4)[0].ok and ran == [1, 2, 0]  # no journal: it just runs


def test_the_local_engine_runs_each_task_once_and_leaves_the_journal_directory_alone(tmp_path: Path, monkeypatch):
    got = engine.run_tasks([{"x": 1}, {"x": -1}], _double, journal=tmp_path)
    assert [r.ok for r in got] == [True, False] and list(tmp_path.iterdir()) == []
    seen = {}

    def fake(tasks, fn, **kwargs):
        seen.update(kwargs)
        return []

    monkeypatch.setattr(jobs, "run_tasks", fake)
    args = type("Args", (), {"engine": "ray", "address": None, "num_cpus": 2, "quiet": True})()
    assert jobs.run_job("convert", [], _double, args, names=[], verb="converted", many=False,
                         journal=tmp_path) == (0, [])
    assert seen["journal"] == tmp_path and seen["engine"] == "ray"  # run_job hands it on


def test_an_interrupt_stops_the_local_engine():
    def interrupted(task: dict) -> dict:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        engine.run_tasks([{"x": 1}], interrupted)


@pytest.mark.parametrize("address, words", [
    ("head", "is not auto, host:port or ray://host:port"),
    ("ray://head:99999", "is not auto, host:port or ray://host:port"),
    ("http://head:6379", "is not auto, host:port or ray://host:port"),
])
def test_parse_address_refuses_malformed_addresses(address: str, words: str):
    with pytest.raises(engine.EngineError, match=words):
        rayeng.parse_address(address)
    assert rayeng.parse_address("[::1]:6379") == ("", "::1", 6379)


# --------------------------------------------------------------------------------------------- convert, local


def test_local_engine_is_the_default_and_converts_a_directory(maps: Path, tmp_path: Path, capsys):
    before = _snapshot(maps)
    code, out, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"))
    assert code == 0 and "converted 3 of 3" in out and err.count("->") == 0
    assert out.count("equirect -> cube 8^2 (hcross) -> ") == 3
    assert sorted(os.listdir(tmp_path / "out")) == ["e0.exr", "e1.exr", "e2.exr"]
    from torchenv.core.conversion import equirect_to_cube

    got = io.read_cube(tmp_path / "out" / "e1.exr")
    assert torch.equal(got, equirect_to_cube(io.read_equirect(maps / "e1.exr"), 8))
    assert _snapshot(maps) == before


def test_resume_skips_complete_outputs_and_redoes_missing_and_incomplete_ones(maps: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    io.write_cube(maps / "f.exr", torch.rand(1, 6, 3, 4, 4) + 0.1)  # a cube input: its outputs are equirect
    assert main(["convert", str(maps), str(out), "--quiet", "--out-layout", "faces"]) == 0
    assert len(os.listdir(out)) == 3 * 6 + 1
    kept = _snapshot(out)
    (out / "e0_px.exr").unlink()  # a face set whose writer was killed between two faces
    data = (out / "e1_nz.exr").read_bytes()
    (out / "e1_nz.exr").write_bytes(data[: len(data) // 2])  # truncated by another program
    io.write_equirect(out / "f.exr", _equi(2), overwrite=True)  # another size than planned (4 high)
    code, out_text, _ = _run(capsys, "convert", str(maps), str(out), "--out-layout", "faces", "--resume")
    assert code == 0 and "converted 4 of 4 (1 already complete)" in out_text
    assert "e2.exr" not in out_text.replace("converted", "")  # skipped: its outputs are complete
    now = _snapshot(out)
    assert all(now[f] == kept[f] for f in kept if f.startswith("e2_"))  # not even rewritten
    fresh = tmp_path / "fresh"
    assert main(["convert", str(maps), str(fresh), "--quiet", "--out-layout", "faces"]) == 0
    for name in ("e0_{face}.exr", "e1_{face}.exr"):
        assert torch.equal(io.read_cube(out / name), io.read_cube(fresh / name))
    assert torch.equal(io.read_equirect(out / "f.exr"), io.read_equirect(fresh / "f.exr"))
    assert sorted(os.listdir(out)) == sorted(os.listdir(fresh))  # no temporary files
    # Without --resume an existing output is refused before any work; with it all is complete now.
    assert main(["convert", str(maps), str(out), "--out-layout", "faces", "--quiet"]) == 2
    code, out_text, _ = _run(capsys, "convert", str(maps), str(out), "--out-layout", "faces", "--resume")
    assert code == 0 and "converted 4 of 4 (4 already complete)" in out_text


def test_report_names_every_input_its_status_and_where_it_ran(maps: Path, tmp_path: Path, capsys):
    import json

    (maps / "bad.exr").write_bytes(b"x")
    report = tmp_path / "report.json"
    report.write_text("old")  # replaced
    assert _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--quiet", "--report", str(report))[0] == 1
    got = json.loads(report.read_text())
    assert (got["command"], got["engine"], got["total"], got["failed"]) == ("convert", "local", 4, 1)
    assert [t["input"] for t in got["tasks"]] == [str(maps / f) for f in ("bad.exr", "e0.exr", "e1.exr", "e2.exr")]
    assert [t["ok"] for t in got["tasks"]] == [False, True, True, True] and "cannot open" in got["tasks"][0]["error"]
    assert {t["node"] for t in got["tasks"]} == {"local"} and all(t["seconds"] > 0 for t in got["tasks"])
    assert [f for f in os.listdir(tmp_path) if ".tmp-" in f] == []
    before = _snapshot(maps)
    for bad in (maps / "e1.exr", tmp_path / "out2" / "e0.exr"):
        code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out2"), "--report", str(bad))
        assert code == 2 and f"--report {bad} is " in _error_line(err)
    assert _snapshot(maps) == before and not (tmp_path / "out2").exists()


# --------------------------------------------------------------------------------------------- bad input


def test_unreadable_files_fail_only_their_own_task(maps: Path, tmp_path: Path, capsys):
    (maps / "garbage.exr").write_bytes(b"not an image at all")
    (maps / "empty.png").write_bytes(b"")
    (maps / "wide.exr").unlink(missing_ok=True)
    io.write_image(maps / "wide.exr", torch.rand(3, 5, 7))  # neither 2:1 nor a cube layout
    (maps / "sub.exr").mkdir()  # a directory named like an image is not an input
    before = _snapshot(maps)
    code, out, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--quiet")
    summary = err.strip().splitlines()[-1]
    assert code == 1 and summary.startswith("converted 3 of 6; failed: ")
    for name in ("empty.png", "garbage.exr", "wide.exr"):
        assert str(maps / name) in summary
        assert sum(f"error: {maps / name}: " in line for line in err.splitlines()) == 1
    assert "sub.exr" not in err and "Traceback" not in err
    assert sorted(os.listdir(tmp_path / "out")) == ["e0.exr", "e1.exr", "e2.exr"]
    assert _snapshot(maps) == before


def test_an_empty_directory_is_refused(tmp_path: Path, capsys):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "notes.txt").write_text("no maps here")
    for name in ("local", "ray"):
        code, _, err = _run(capsys, "convert", str(tmp_path / "in"), str(tmp_path / "out"), "--engine", name)
        assert code == 2 and "no images (" in _error_line(err) and str(tmp_path / "in") in err
    assert not (tmp_path / "out").exists()


def test_an_output_directory_inside_the_input_directory_is_refused(maps: Path, capsys):
    before = _snapshot(maps)
    for out in (maps / "cubes", maps / "a" / "b"):
        code, _, err = _run(capsys, "convert", str(maps), str(out), "--engine", "ray")
        line = _error_line(err)
        assert code == 2 and f"output directory {out} is inside the input directory {maps}" in line
        assert not out.exists()
    (maps.parent / "link").symlink_to(maps, target_is_directory=True)  # seen through links too
    code, _, err = _run(capsys, "convert", str(maps), str(maps.parent / "link" / "cubes"))
    assert code == 2 and "is inside the input directory" in _error_line(err)
    assert _snapshot(maps) == before


def test_two_inputs_with_one_output_name_are_refused_before_ray_starts(maps: Path, tmp_path: Path, capsys):
    io.write_equirect(maps / "e0.hdr", _equi(8, 7))
    start = time.perf_counter()
    code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--engine", "ray")
    line = _error_line(err)
    assert code == 2 and str(maps / "e0.exr") in line and str(maps / "e0.hdr") in line
    assert str(tmp_path / "out" / "e0.exr") in line and not (tmp_path / "out").exists()
    assert time.perf_counter() - start < 30  # planned and refused, no cluster started (that takes seconds)


def test_ray_options_need_the_ray_engine(maps: Path, tmp_path: Path, capsys):
    for extra in (["--address", "auto"], ["--num-cpus", "2"]):
        code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), *extra)
        assert code == 2 and f"{extra[0]} is an option of --engine ray" in _error_line(err)
    with pytest.raises(SystemExit):
        main(["convert", str(maps), str(tmp_path / "out"), "--engine", "ray", "--num-cpus", "0"])
    assert not (tmp_path / "out").exists()


def test_a_missing_ray_is_a_clear_error_naming_the_extra(maps: Path, tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--engine", "ray")
    line = _error_line(err)
    assert code == 1 and "--engine ray needs Ray Data" in line and 'pip install "torchenv[ray]"' in line
    assert not (tmp_path / "out").exists()
    assert main(["convert", str(maps), str(tmp_path / "out"), "--quiet"]) == 0  # the local engine needs no Ray


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_address_is_a_clear_error_in_bounded_time(maps: Path, tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setattr(rayeng, "CONNECT_TIMEOUT_S", 0.5)
    port = _free_port()  # nothing listens there: refused at once
    silent = socket.socket()  # accepts connections, never answers: ray.init would wait forever
    silent.bind(("127.0.0.1", 0))
    silent.listen(8)
    try:
        for address, words in [
            (f"127.0.0.1:{port}", f"cannot reach a Ray cluster at 127.0.0.1:{port}: "),
            (f"ray://127.0.0.1:{port}", "cannot reach a Ray cluster at ray://127.0.0.1:"),
            (f"127.0.0.1:{silent.getsockname()[1]}", "did not answer within 0.5 s"),
            ("nonsense", "is not auto, host:port or ray://host:port"),
        ]:
            start = time.perf_counter()
            code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--engine", "ray",
                                "--address", address)
            assert code == 1 and words in _error_line(err), (address, err)
            assert time.perf_counter() - start < 20, address  # mostly importing Ray
    finally:
        silent.close()
    assert not (tmp_path / "out").exists()


def test_address_auto_without_a_running_cluster_is_a_clear_error(maps: Path, tmp_path: Path, capsys,
                                                                  monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path / "no-ray-here"))
    code, _, err = _run(capsys, "convert", str(maps), str(tmp_path / "out"), "--engine", "ray", "--address", "auto")
    assert code == 1 and "--address auto found no running Ray cluster" in _error_line(err)
    assert not (tmp_path / "out").exists()


def test_a_http_server_is_not_taken_for_a_ray_cluster(tmp_path: Path):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def answer() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.recv(64)
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        with pytest.raises(engine.EngineError, match="answered, but not as a Ray cluster"):
            rayeng.check_reachable(f"127.0.0.1:{srv.getsockname()[1]}", timeout=5)
    finally:
        t.join(timeout=5)
        srv.close()
