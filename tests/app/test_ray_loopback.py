"""The Ray a job starts on this machine (``--engine ray`` without ``--address``) listens on loopback only.

Ray runs whatever a client that reaches it sends, without authentication by default: one listening on a
network address exposes the machine to its LAN for as long as the job lasts. The job runs in a fresh network
namespace that has a network address besides loopback (tests/app/ray_loopback_driver.py), so that Ray left to
itself would take that address and listen on all interfaces; no traffic is sent anywhere, and nothing could
leave the namespace. Skipped where Ray is not installed or such namespaces are not permitted.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DRIVER = Path(__file__).with_name("ray_loopback_driver.py")
ROOT = Path(__file__).resolve().parents[2]  # this checkout's torchenv, for the driver and Ray's workers
LAN = "10.200.0.2"  # the namespace's network address (on lo: no device leads out)
NETWORKED = f"ip link set lo up && ip addr add {LAN}/32 dev lo && ip route add default dev lo src {LAN}"


def _namespace(*args: str) -> list[str]:
    return ["unshare", "-n", "bash", "-c", " ".join([NETWORKED, "&&", sys.executable, *args])]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    # A cluster address where nothing runs (as a killed `ray start` leaves behind): the job-local node must
    # start its own, not try to join it.
    env["RAY_ADDRESS"] = "127.0.0.1:1"
    return env


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> dict:
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("unshare or ip not found: cannot make a network namespace")
    probe = subprocess.run(_namespace("-c", "pass"), capture_output=True, timeout=60)
    if probe.returncode != 0:
        pytest.skip(f"a network namespace with an address is not permitted here: "
                    f"{probe.stderr.decode(errors='replace').strip()[:200]}")
    out = tmp_path_factory.mktemp("ray-loopback") / "job.json"
    proc = subprocess.run(_namespace(str(DRIVER), str(out)), capture_output=True, timeout=240, env=_env())
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    return json.loads(out.read_text())


def test_the_host_looks_networked(job):
    # The control: here Ray's own choice of address is the network one, not loopback.
    assert job["host"] == LAN


def test_the_job_local_ray_node_is_on_loopback(job):
    assert job["ok"], job["error"]
    assert job["nodes"] == ["127.0.0.1"] and job["worker_ip"] == "127.0.0.1"


def test_every_listening_socket_of_the_job_is_on_loopback(job):
    found = job["listeners"]
    holders = [h for s in found for h in s["holders"]]
    # the scan sees Ray's servers: the GCS, the raylet's node and object managers, the driver's core worker
    assert "gcs_server" in holders and holders.count("raylet") >= 2 and "python" in holders, found
    exposed = [s for s in found if s["address"] not in ("127.0.0.1", "::ffff:127.0.0.1")]
    assert exposed == [], exposed
