"""The Ray side of tests/app/test_ray_loopback.py: ``python ray_loopback_driver.py OUT.json``, run inside a fresh
network namespace whose one device is loopback but which has a network address as well (``10.200.0.2`` on
``lo``, and a default route through it), as a host on a LAN has; nothing can leave the namespace.

It runs a job of one task on a Ray started here (``run_tasks(engine="ray")`` without an address). The task,
while the job's Ray runs, lists every listening TCP socket of the namespace (``/proc/net/tcp`` and ``tcp6``)
with the processes that hold it (``/proc/<pid>/fd``) and the node addresses Ray reports. The namespace is new,
so every socket in it is the job's.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import sys


def _address(hex_ip: str) -> str:
    """An address of /proc/net/tcp{,6}: 32-bit words in the host's byte order (little-endian here)."""
    raw = bytes.fromhex(hex_ip)
    ip = ipaddress.ip_address(b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4)))
    mapped = getattr(ip, "ipv4_mapped", None)  # an IPv6 socket bound to an IPv4 address
    return f"::ffff:{mapped}" if mapped is not None else str(ip)


def listeners() -> list[dict]:
    holders: dict[str, list[str]] = {}  # socket inode -> the names of the processes holding it
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/comm") as f:
                comm = f.read().strip()
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:["):
                holders.setdefault(link[8:-1], []).append(comm)
    found = []
    for table in ("tcp", "tcp6"):
        with open(f"/proc/net/{table}") as f:
            rows = f.read().splitlines()[1:]
        for row in rows:
            cols = row.split()
            if cols[3] == "0A":  # TCP_LISTEN
                ip, port = cols[1].split(":")
                found.append({"table": table, "address": _address(ip), "port": int(port, 16),
                              "holders": sorted(set(holders.get(cols[9], [])))})
    return found


def probe(task: dict) -> dict:
    """The job's one task (defined in ``__main__``, so Ray sends it to the worker by value)."""
    import ray

    return {"listeners": listeners(), "nodes": [n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]],
            "worker_ip": ray.util.get_node_ip_address()}


if __name__ == "__main__":
    from torchenv.app.engine import run_tasks

    # The address this host would be reached at, as Ray finds it when left to itself (a UDP "connect" only
    # picks the route: no packet is sent).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("192.0.2.1", 9))
        host = s.getsockname()[0]
    [res] = run_tasks([{}], probe, engine="ray", num_cpus=1)
    with open(sys.argv[1], "w") as f:
        json.dump({"host": host, "ok": res.ok, "error": res.error, **res.record}, f)
