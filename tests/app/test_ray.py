"""Issue 13, the Ray engine: ``torchenv convert DIR --engine ray`` on Ray started here and on a two-node cluster.

Ray starts slowly, so the jobs run once per module (tests/app/ray_driver.py, in a subprocess inside a fresh
network namespace with only loopback: ``unshare -n``; Ray then binds to 127.0.0.1 and no traffic leaves the
machine) and the tests check what they left. Skipped where Ray is not installed or namespaces are not permitted.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchenv import io
from torchenv.app.cli import main

DRIVER = Path(__file__).with_name("ray_driver.py")
N_EQUI = 6
BAKE = ["--roughness", "0", "1", "--lut-size", "8", "--quiet"]


def _namespace_cmd(*args: str) -> list[str]:
    inner = " ".join(["ip link set lo up &&", sys.executable, *args])
    return ["unshare", "-n", "bash", "-c", inner]


def _skip_reason() -> str | None:
    if importlib.util.find_spec("ray") is None:
        return "ray is not installed (pip install -e '.[ray]')"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not found: cannot make a loopback-only network namespace"
    try:
        probe = subprocess.run(_namespace_cmd("-c", "pass"), capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare -n failed: {e}"
    if probe.returncode != 0:
        return f"unshare -n is not permitted here: {probe.stderr.decode(errors='replace').strip()[:200]}"
    return None


def _tree(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def _stat(d: Path) -> dict[str, tuple[int, int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(d.iterdir())}


@pytest.fixture(scope="module")
def jobs(tmp_path_factory) -> dict:
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    work = tmp_path_factory.mktemp("ray")
    src = work / "in"
    src.mkdir()
    for i in range(N_EQUI):
        g = torch.Generator().manual_seed(i)
        io.write_equirect(src / f"e{i}.exr", torch.rand(1, 3, 32, 64, generator=g) * 4 + 0.01)
    io.write_cube(src / "c.exr", torch.rand(1, 6, 3, 16, 16, generator=torch.Generator().manual_seed(9)) + 0.1)
    (src / "bad.exr").write_bytes(b"not an image")
    before = (_tree(src), _stat(src))
    assert main(["convert", str(src), str(work / "out_local"), "--quiet"]) == 1  # bad.exr
    (work / "bake_in").mkdir()
    for name in ("e0.exr", "c.exr"):
        shutil.copy(src / name, work / "bake_in" / name)
    assert main(["bake", str(work / "bake_in"), str(work / "bake_local"), *BAKE]) == 0
    done = {}
    for scenario in ("embedded", "cluster"):
        proc = subprocess.run(_namespace_cmd(str(DRIVER), scenario, str(work)), capture_output=True, timeout=180)
        assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
        done[scenario] = json.loads((work / f"{scenario}.json").read_text())
    return {"work": work, "before": before, **done}


def _names() -> list[str]:
    return sorted(["c.exr"] + [f"e{i}.exr" for i in range(N_EQUI)])


def _same_as_local(jobs: dict, out: str, missing: tuple[str, ...] = ()) -> None:
    work = jobs["work"]
    local, ray_out = _tree(work / "out_local"), _tree(work / out)
    assert sorted(local) == _names()
    # no temporary file, and no journal (a hidden directory while the job runs), left behind
    assert sorted(p.name for p in (work / out).iterdir()) == [n for n in _names() if n not in missing]
    for name in ray_out:
        assert ray_out[name] == local[name], name  # byte for byte


def test_ray_outputs_are_byte_identical_a_killed_worker_is_retried_and_failures_stay_their_own(jobs: dict):
    """Two groups of four: [bad c e0 e1] and [e2 e3 e4 e5]; e3's worker dies once, e4's on every attempt."""
    got = jobs["embedded"]
    summary = got["stderr"].strip().splitlines()[-1]
    assert got["code"] == 1 and summary.startswith(f"converted {N_EQUI} of {N_EQUI + 2}; failed: ")
    assert "bad.exr" in summary and "e4.exr" in summary
    inputs = sorted(["bad.exr", *_names()])
    bad, e4 = ([r for r in got["results"] if r["index"] == inputs.index(n)][0] for n in ("bad.exr", "e4.exr"))
    assert not bad["ok"] and "cannot open" in bad["error"]  # its own one-line error
    assert not e4["ok"] and e4["error"].startswith("its Ray task failed 4 times: ") and "died" in e4["error"]
    assert sum(r["ok"] for r in got["results"]) == N_EQUI and len(got["results"]) == N_EQUI + 2
    by_input = {n: [r for r in got["results"] if r["index"] == inputs.index(n)][0] for n in inputs}
    attempts = {n: [a for a in got["attempts"] if a["input"] == n] for n in inputs}
    # One Ray task per group: the first attempts of a group's inputs share its Ray task, the groups do not.
    first_task = {n: a[0]["ray_task"] for n, a in attempts.items()}
    assert len({first_task[n] for n in ("bad.exr", "c.exr", "e0.exr", "e1.exr")}) == 1
    assert first_task["e2.exr"] == first_task["e3.exr"] != first_task["c.exr"]
    # The worker of e3.exr died (SIGKILL, its temporary file written) after e2.exr was published; Ray reran the
    # group in another worker, where the journal gave e2.exr's recorded result instead of a second run (which
    # would have refused to overwrite e2.exr's output) and e3.exr ran again.
    assert got["killed_pid"] is not None
    killed = int(got["killed_pid"])
    assert [a["pid"] for a in attempts["e2.exr"]] == [killed] and by_input["e2.exr"]["pid"] == killed
    assert [a["pid"] for a in attempts["e3.exr"]][0] == killed and len(attempts["e3.exr"]) == 2
    e3 = by_input["e3.exr"]
    assert e3["ok"] and e3["pid"] != killed
    # e4.exr killed its worker on each of its 4 attempts, then failed alone: e5.exr, after it in its group, ran once.
    assert len(attempts["e4.exr"]) == 4 and len({a["pid"] for a in attempts["e4.exr"]}) == 4
    assert by_input["e5.exr"]["ok"] and len(attempts["e5.exr"]) == 1
    assert all(len(attempts[n]) == 1 for n in ("bad.exr", "c.exr", "e0.exr", "e1.exr"))
    # The journal was in the output directory while the tasks ran (one for the job), and is gone now.
    assert {tuple(a["journal"]) for a in got["attempts"]} == {tuple(got["attempts"][0]["journal"])}
    assert len(got["attempts"][0]["journal"]) == 1
    _same_as_local(jobs, "out_ray", missing=("e4.exr",))
    assert (_tree(jobs["work"] / "in"), _stat(jobs["work"] / "in")) == jobs["before"]  # inputs untouched


def test_a_two_node_cluster_joined_by_address_runs_the_job_on_both_nodes(jobs: dict):
    got = jobs["cluster"]
    assert got["address"].startswith("127.0.0.1:")
    first = got["first"]
    assert first["code"] == 1 and len(first["results"]) == N_EQUI + 2
    ran = {r["node"] for r in first["results"]}
    assert ran == set(got["nodes"]) and len(ran) == 2, (ran, got["nodes"])
    _same_as_local(jobs, "out_cluster")
    # --resume: every complete output is skipped; only the bad input runs again (and fails again).
    again = got["resume"]
    assert again["code"] == 1 and len(again["results"]) == 1
    assert f"converted {N_EQUI + 1} of {N_EQUI + 2} ({N_EQUI + 1} already complete); failed: " in again["stderr"]
    assert (_tree(jobs["work"] / "in"), _stat(jobs["work"] / "in")) == jobs["before"]


def test_bake_runs_on_the_cluster_too_with_the_local_engines_results(jobs: dict):
    got = jobs["cluster"]["bake"]
    assert got["code"] == 0 and len(got["results"]) == 2 and all(r["ok"] for r in got["results"])
    work = jobs["work"]
    assert sorted(p.name for p in (work / "bake_cluster").iterdir()) == ["c", "e0"]  # no journal left behind
    for stem in ("c", "e0"):
        local, ray_out = work / "bake_local" / stem, work / "bake_cluster" / stem
        assert sorted(p.name for p in ray_out.iterdir()) == sorted(p.name for p in local.iterdir())
        for name in ("specular_r0.exr", "specular_r1.exr", "brdf_lut.exr"):
            # one torch thread per Ray task vs two here: sums may be ordered differently, to float rounding
            torch.testing.assert_close(io.read_image(ray_out / name), io.read_image(local / name), rtol=1e-6,
                                       atol=1e-6)
        a, b = (json.loads((d / "sh.json").read_text()) for d in (local, ray_out))
        torch.testing.assert_close(torch.tensor(a["irradiance"]), torch.tensor(b["irradiance"]), rtol=1e-6,
                                   atol=1e-7)
