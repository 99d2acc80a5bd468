"""Training-pipeline example: panoramas from a folder, a DataLoader with workers, torchenv + kornia augments.

Streams equirect panoramas through ``DataLoader(num_workers=2)`` into a kornia ``AugmentationSequential``
holding :class:`torchenv.augment.RandomEquirectRotation` next to kornia's own brightness, contrast and
horizontal flip, once with the augmentations on whole batches in the main process and once inside the workers
(in ``collate_fn``), and prints images per second and the CPU utilisation of each. Then times
``RandomEquirectRotation`` on a 16x3x512x1024 batch side by side with one bare ``F.grid_sample`` of the same
size (a precomputed grid), median of several interleaved runs.

    python scripts/train_pipeline.py                   # synthetic panoramas in a temporary folder
    python scripts/train_pipeline.py --folder DIR      # your .exr/.hdr/.png/.jpg/.tif panoramas (2:1)

CPU utilisation is (user + system time of the main process and its workers, from /proc) / (wall time x cores)
over the timed batches (the first batches, which start the workers, are not timed); CPU s/image is that time
per image, which other load on the machine changes less than the wall time.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import kornia.augmentation as K
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_mip import interleaved_times, median, paired_ratio  # noqa: E402

from torchenv.augment import RandomEquirectRotation, rotate_equirect, rotation_from_angles  # noqa: E402
from torchenv.core.geometry import equirect_dirs  # noqa: E402
from torchenv.core.procedural import sky  # noqa: E402
from torchenv.io import read_equirect, write_equirect  # noqa: E402

SUFFIXES = (".exr", ".hdr", ".png", ".jpg", ".jpeg", ".tif", ".tiff")


def make_panoramas(folder: Path, count: int, height: int) -> None:
    """Write ``count`` synthetic HDR panoramas: the procedural sky, turned and tinted differently each."""
    g = torch.Generator().manual_seed(0)
    base = sky(equirect_dirs(height)).permute(2, 0, 1)[None]
    for k in range(count):
        yaw, pitch, roll = (torch.rand(count, generator=g) * 2 - 1) * torch.tensor([[180.0], [15.0], [10.0]])
        rot = rotation_from_angles(yaw[k:k + 1], pitch[k:k + 1], roll[k:k + 1])
        tint = 0.7 + 0.6 * torch.rand(1, 3, 1, 1, generator=g)
        write_equirect(folder / f"pano_{k:02d}.exr", rotate_equirect(base, rot) * tint, dtype="half")


class PanoramaFolder(Dataset):
    """Panoramas of a folder, cycled to ``length`` items ``(3, height, 2 height)``, tone mapped to [0, 1)."""

    def __init__(self, folder: Path, length: int, height: int = 512) -> None:
        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in SUFFIXES)
        if not self.files:
            raise FileNotFoundError(f"no panoramas ({', '.join(SUFFIXES)}) in {folder}")
        self.length, self.height = length, height

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> torch.Tensor:
        pano = read_equirect(self.files[i % len(self.files)])[:, :3]
        if pano.shape[-2] != self.height:
            pano = F.interpolate(pano, size=(self.height, 2 * self.height), mode="area" if pano.shape[-2] >
                                 self.height else "bilinear", align_corners=None)
        # Reinhard tone mapping: kornia's colour augmentations expect [0, 1].
        return (pano / (1 + pano))[0]


def augmentations() -> K.AugmentationSequential:
    # kornia's ColorJitter composes as well (see the tests), but its saturation and hue steps cost about 20x
    # the rotation on CPU batches this size; brightness and contrast are its cheap part.
    return K.AugmentationSequential(
        RandomEquirectRotation(yaw=180.0, pitch=15.0, roll=10.0, p=1.0),
        K.RandomBrightness((0.8, 1.2), p=0.8),
        K.RandomContrast((0.8, 1.2), p=0.8),
        K.RandomHorizontalFlip(p=0.5),
    )


class AugmentedCollate:
    """``collate_fn`` that stacks the samples and augments the batch, in the worker."""

    def __init__(self, aug: torch.nn.Module) -> None:
        self.aug = aug

    def __call__(self, samples: list[torch.Tensor]) -> torch.Tensor:
        with torch.no_grad():
            return self.aug(torch.stack(samples))


def _single_thread(_: int) -> None:
    torch.set_num_threads(1)  # workers share the cores with each other and the main process


def _cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds of processes, from /proc (0 for a process that has gone)."""
    tick, total = os.sysconf("SC_CLK_TCK"), 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def _children() -> list[int]:
    pids = []
    for task in Path("/proc/self/task").iterdir():
        pids += [int(p) for p in (task / "children").read_text().split()]
    return pids


def run(folder: Path, where: str, batches: int, batch: int, workers: int, height: int, warmup: int = 2
        ) -> dict[str, float]:
    """Stream ``warmup + batches`` batches and time the last ``batches``; ``where``: "main" or "workers"."""
    torch.manual_seed(0)
    aug = augmentations()
    data = PanoramaFolder(folder, (warmup + batches) * batch, height)
    loader = DataLoader(data, batch_size=batch, num_workers=workers, worker_init_fn=_single_thread,
                        collate_fn=AugmentedCollate(aug) if where == "workers" else None)
    batches_in = iter(loader)

    def step() -> float:
        x = next(batches_in)
        with torch.no_grad():
            x = aug(x) if where == "main" else x
        return float(x.mean())  # the "training step"

    for _ in range(warmup):
        step()
    pids = [os.getpid(), *_children()]
    cpu0, t0 = _cpu_seconds(pids), time.perf_counter()
    for _ in range(batches):
        step()
    # Read the workers' times before they exit (they do when the loader is exhausted).
    wall, cpu = time.perf_counter() - t0, _cpu_seconds(pids) - cpu0
    return {"images/s": batches * batch / wall, "cpu": cpu / (wall * os.cpu_count()), "wall": wall,
            "cpu s/image": cpu / (batches * batch)}


def _bare_grid(rot: torch.Tensor, height: int) -> torch.Tensor:
    """The sampling grid ``(B, H, 2H, 2)`` of rotations, precomputed for the bare ``grid_sample``."""
    d = equirect_dirs(height).view(1, -1, 3) @ rot  # rows (R^T d)^T
    lon = torch.atan2(-d[..., 2], -d[..., 0]) / math.pi
    colat = torch.atan2(d[..., [0, 2]].norm(dim=-1), d[..., 1]) * (2 / math.pi) - 1
    return torch.stack([lon, colat], -1).view(rot.shape[0], height, 2 * height, 2)


def ratio(reps: int, batch: int = 16, height: int = 512) -> dict[str, tuple[float, float, float]]:
    """``(rotation s, bare grid_sample s, median ratio)`` per case, from interleaved runs."""
    torch.manual_seed(0)
    x = torch.rand(batch, 3, height, 2 * height)
    ranges = {"yaw, pitch, roll": (180.0, 15.0, 10.0, False), "  same_on_batch": (180.0, 15.0, 10.0, True),
              "yaw only (default)": (180.0, 0.0, 0.0, False)}
    fns = {}
    for name, (yaw, pitch, roll, same) in ranges.items():
        aug = RandomEquirectRotation(yaw=yaw, pitch=pitch, roll=roll, same_on_batch=same, p=1.0)
        aug(x)  # warm the caches of the sampling tables
        # The baseline samples the grid of a draw from the same ranges (its memory access is as coherent).
        grid = _bare_grid(aug.transform_matrix, height)
        fns[f"{name} bare"] = lambda grid=grid: F.grid_sample(x, grid, align_corners=False)
        fns[name] = lambda aug=aug: aug(x)
    t = interleaved_times(fns, reps)
    return {name: (median(t[name]), median(t[f"{name} bare"]), paired_ratio(t, name, f"{name} bare"))
            for name in ranges}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folder", type=Path, help="folder of 2:1 panoramas (default: synthetic, in a temp dir)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--batches", type=int, default=6, help="timed batches per run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--height", type=int, default=512, help="panoramas are resized to height x 2 height")
    ap.add_argument("--where", choices=("main", "workers", "both"), default="both",
                    help="augment batches in the main process, in the workers (collate_fn), or compare both")
    ap.add_argument("--reps", type=int, default=7, help="runs of the rotation / grid_sample timing")
    args = ap.parse_args()
    start = time.perf_counter()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.folder
        if folder is None:
            folder = Path(tmp)
            make_panoramas(folder, 8, args.height)
            print(f"wrote 8 synthetic {args.height}x{2 * args.height} panoramas to {folder}")
        for where in ("main", "workers") if args.where == "both" else (args.where,):
            r = run(folder, where, args.batches, args.batch, args.workers, args.height)
            print(f"augment in {where:7s}: {r['images/s']:6.1f} images/s, CPU utilisation "
                  f"{100 * r['cpu']:5.1f}% of {os.cpu_count()} cores, {r['cpu s/image']:.3f} CPU s/image "
                  f"({args.batches} batches of {args.batch} in {r['wall']:.1f} s)")
    print(f"RandomEquirectRotation on {args.batch}x3x{args.height}x{2 * args.height} vs one bare "
          f"F.grid_sample of the same size, medians of {args.reps} interleaved runs "
          f"({torch.get_num_threads()} threads):")
    for name, (t, t_bare, rel) in ratio(args.reps, args.batch, args.height).items():
        print(f"  {name:19s} {1e3 * t:7.1f} ms   bare grid_sample {1e3 * t_bare:7.1f} ms   ratio {rel:4.2f}x")
    print(f"total {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
