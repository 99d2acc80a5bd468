"""Input checks at the public boundary: each error names what was expected and what came."""

from __future__ import annotations

import math
import os

import torch
from torch import Tensor

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def check_float(t: object, name: str) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be a floating tensor (float16/bfloat16/float32/float64), got {t.dtype}")
    return t


def check_equirect(t: object, name: str = "equirect map") -> Tensor:
    t = check_float(t, name)
    if t.dim() != 4:
        raise ValueError(f"{name} must be (B, C, H, 2H), got shape {tuple(t.shape)}")
    _, c, h, w = t.shape
    if h < 1 or w != 2 * h or c < 1:  # B = 0 is a valid, empty batch
        raise ValueError(f"{name} must be (B, C, H, 2H) with H >= 1, C >= 1, got shape {tuple(t.shape)}")
    return t


def check_cube(t: object, name: str = "cube map") -> Tensor:
    t = check_float(t, name)
    if t.dim() != 5 or t.shape[1] != 6:
        raise ValueError(f"{name} must be (B, 6, C, S, S), got shape {tuple(t.shape)}")
    if t.shape[3] != t.shape[4] or t.shape[3] < 1:
        raise ValueError(f"{name} faces must be square (B, 6, C, S, S), got shape {tuple(t.shape)}")
    return t


def check_dirs(d: object, batch: int, device: torch.device, name: str = "dirs") -> Tensor:
    """Directions ``(B, h, w, 3)`` whose batch matches ``batch``, or either of them is 1 (it broadcasts)."""
    d = check_float(d, name)
    if d.dim() != 4 or d.shape[-1] != 3:
        raise ValueError(f"{name} must be (B, h, w, 3), got shape {tuple(d.shape)}")
    if d.shape[0] != batch and 1 not in (d.shape[0], batch):
        raise ValueError(f"{name} batch {d.shape[0]} does not match the texture batch {batch} (nor is either 1)")
    check_device(d, device, name)
    return d.expand(d.shape[0] if batch == 1 else batch, -1, -1, -1)  # 1 broadcasts, to 0 as well


def check_device(t: Tensor, device: torch.device, name: str) -> None:
    if t.device != device:
        raise ValueError(f"{name} is on {t.device} but the texture is on {device}: move them to one device")


def check_size(n: object, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{name} must be an int >= 1, got {n!r}")
    return n


def available_memory(device: torch.device | str | None = None) -> int:
    """Bytes that can still be allocated on ``device``: free GPU memory; on the CPU the OS's available RAM plus
    swap, or less where the process's address-space limit (``RLIMIT_AS``, e.g. ``ulimit -v`` or
    ``resource.setrlimit``) leaves less room than that beyond what the process already maps."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    return min(_system_available(), _address_space_left())


def _system_available() -> int:
    try:
        with open("/proc/meminfo") as f:
            info = {k: int(v.split()[0]) * 1024 for k, v in (line.split(":", 1) for line in f)}
        return info["MemAvailable"] + info.get("SwapFree", 0)
    except (OSError, KeyError, ValueError):
        try:
            return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):  # no way to know: do not refuse
            return 1 << 62


def _address_space_left() -> int:
    """``RLIMIT_AS``'s soft limit minus the process's mapped size (``VmSize``); unlimited: no bound.

    An allocation beyond it fails inside torch ("DefaultCPUAllocator: can't allocate memory") whatever RAM is
    free, so it bounds what can be allocated as much as the RAM does.
    """
    try:
        import resource
    except ImportError:  # not a POSIX system: no such limit
        return 1 << 62
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    if soft == resource.RLIM_INFINITY or soft < 0:
        return 1 << 62
    try:
        with open("/proc/self/statm") as f:
            mapped = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        mapped = 0  # the limit alone, as an upper bound of what is left
    return max(0, soft - mapped)


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_memory(nbytes: int, what: str, device: torch.device | str | None = None) -> None:
    """Refuse up front (``ValueError`` with the estimate) work whose memory cannot be allocated.

    A huge size would otherwise end deep inside torch ("can't allocate memory") after seconds of work, or be
    killed by the OS. Sizes are Python ints here; symbolic sizes (tracing) are not checked, nor anything while
    ``torch.compile`` traces (the OS cannot be asked from a graph: it would break it; eager calls check).
    """
    if not isinstance(nbytes, int) or torch.compiler.is_compiling():
        return
    limit = available_memory(device)
    if nbytes > limit:
        raise ValueError(f"{what} needs about {_gib(nbytes)} of memory, more than the {_gib(limit)} available "
                         f"on {torch.device(device) if device is not None else 'cpu'}: use a smaller size")


def check_number(value: object, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    """A finite real number in ``[lo, hi]`` (bools and strings refused), as a float."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or not lo <= value <= hi:
        where = "" if (lo, hi) == (-math.inf, math.inf) else f" in [{lo}, {hi}]"
        raise ValueError(f"{name} must be a finite number{where}, got {value!r}")
    return float(value)


def check_choice(value: str, choices: tuple[str, ...], name: str) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def compute_dtype(t: Tensor) -> torch.dtype:
    """Half types are filtered in float32 (CPU kernels and accumulation need it)."""
    return t.dtype if t.dtype in (torch.float32, torch.float64) else torch.float32
