"""Benchmark: what ``import torchenv`` costs beyond ``import torch``, each in a fresh interpreter.

    python scripts/bench_import.py             # 15 interleaved rounds (about a minute on 2 shared cores)
    python scripts/bench_import.py --rounds 5

Target: at most 0.3 s beyond ``import torch``, and Dynamo (``torch._dynamo``) not imported. Each round starts
``python -c "import torch"``, ``python -c "import torchenv"`` and ``torchenv --help`` (the command line's
start-up) in turn, so load on a shared machine hits all alike; reported are the medians and the median of the
per-round differences. Writes ``docs/bench_import.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 0.3
CASES = {
    "import torch": [sys.executable, "-c", "import torch"],
    "import torchenv": [sys.executable, "-c", "import torchenv"],
    "torchenv --help": [sys.executable, "-m", "torchenv.app.cli", "--help"],
}


def median(xs: list[float]) -> float:
    s = sorted(xs)
    return s[len(s) // 2] if len(s) % 2 else 0.5 * (s[len(s) // 2 - 1] + s[len(s) // 2])


def once(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=15)
    args = p.parse_args()
    for cmd in CASES.values():  # warm the page cache and the bytecode
        once(cmd)
    times: dict[str, list[float]] = {k: [] for k in CASES}
    for _ in range(args.rounds):
        for k, cmd in CASES.items():
            times[k].append(once(cmd))
    extra = [a - b for a, b in zip(times["import torchenv"], times["import torch"], strict=True)]
    dynamo = subprocess.run([sys.executable, "-c", "import sys, torchenv; print('torch._dynamo' in sys.modules)"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip() == "True"
    result = {
        "command": "python scripts/bench_import.py" + ("" if args.rounds == 15 else f" --rounds {args.rounds}"),
        "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
        "rounds": args.rounds,
        "median_s": {k: round(median(v), 3) for k, v in times.items()},
        "torchenv_beyond_torch_s": round(median(extra), 3),
        "target_s": TARGET_S,
        "dynamo_imported": dynamo,
        "met": median(extra) <= TARGET_S and not dynamo,
    }
    (ROOT / "docs" / "bench_import.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
