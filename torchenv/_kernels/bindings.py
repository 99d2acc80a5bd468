"""The C entry points of ``native.c`` as Python: each signature declared once, every call named and checked.

A ``ctypes`` call with positional argument lists corrupts memory silently when one argument is out of place.
Here each entry point is declared once, as named ``(name, type)`` parameters in the order of its C prototype,
and called with keyword arguments only. Before the call every argument is checked: all names present and no
others; pointer arguments are CPU tensors of the declared dtype (or ``None`` where the C code accepts
``NULL``), dense in their trailing dimensions, and large enough for what the kernel reaches from their first
element, computed from the other arguments (``span``). Offsets that depend on table contents (the sparse rows
of the area conversions) are checked once, when :mod:`torchenv._kernels.tables` lays the table out.

May import: torch only.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

__all__ = ["Param", "CFunction", "Library", "SIGNATURES", "bind"]

_SCALARS = {"i64": ctypes.c_int64, "int": ctypes.c_int, "f64": ctypes.c_double, "f32": ctypes.c_float}
_POINTERS = {"f32*": torch.float32, "i32*": torch.int32, "i64*": torch.int64}


@dataclass(frozen=True)
class Param:
    """One C parameter: ``kind`` is a scalar (``i64``, ``int``, ``f64``, ``f32``) or a pointer (``f32*``,
    ``i32*``, ``i64*``); a pointer is ``optional`` where ``NULL`` is accepted, its tensor must be dense in its
    last ``dense`` dimensions, and ``span(args)`` is the number of elements the kernel may reach from it."""

    name: str
    kind: str
    span: Callable[[Mapping[str, Any]], int] | None = None
    dense: int = 0
    optional: bool = False

    @property
    def ctype(self) -> type:
        return ctypes.c_void_p if self.kind in _POINTERS else _SCALARS[self.kind]


def _last(a: Mapping[str, Any], per_map: str) -> int:
    """Index of the last map the range ``[q0, q1)`` touches (``per_map`` items per map)."""
    return (a["q1"] - 1) // max(a[per_map], 1)


def _maps(a: Mapping[str, Any], per_map: int) -> int:
    """Index of the last map the range ``[q0, q1)`` touches, ``per_map`` items per map."""
    return (a["q1"] - 1) // max(per_map, 1)


def _work(a: Mapping[str, Any]) -> bool:
    return a.get("q1", 1) > a.get("q0", 0)  # an entry point without a range always works


def _ptr(name: str, kind: str, span: Callable[[Mapping[str, Any]], int] | None = None, dense: int = 0,
         optional: bool = False) -> Param:
    return Param(name, kind, span, dense, optional)


def _i(name: str) -> Param:
    return Param(name, "i64")


def _n(name: str) -> Param:
    return Param(name, "int")


_RANGE = (_i("q0"), _i("q1"), _n("nt"))  # every kernel: the flattened (map, item) range and its threads

SIGNATURES: dict[str, tuple[Param, ...]] = {
    # void te_advise_huge(out, count): transparent huge pages for a fresh output, before it is written
    "te_advise_huge": (_ptr("out", "f32*", lambda a: a["count"]), _i("count")),
    # void te_radial_f32(tex, tbs, channels, ah, aw, table, levels, dirs, dbs, lod, lbs, lps, lod_scalar, bias,
    #                    mode, out, obs, ocs, n, q0, q1, nt)
    "te_radial_f32": (
        _ptr("tex", "f32*", lambda a: _last(a, "n") * a["tbs"] + a["channels"] * a["ah"] * a["aw"], dense=3),
        _i("tbs"), _n("channels"), _i("ah"), _i("aw"),
        _ptr("table", "f32*", lambda a: 4 * a["levels"], dense=1),
        _n("levels"),
        _ptr("dirs", "f32*", lambda a: _last(a, "n") * a["dbs"] + 3 * a["n"], dense=3),
        _i("dbs"),
        _ptr("lod", "f32*", lambda a: _last(a, "n") * a["lbs"] + (a["n"] - 1) * a["lps"] + 1, dense=2,
             optional=True),
        _i("lbs"), _i("lps"), Param("lod_scalar", "f64"), Param("bias", "f64"), _n("mode"),
        _ptr("out", "f32*", lambda a: _last(a, "n") * a["obs"] + (a["channels"] - 1) * a["ocs"] + a["n"], dense=2),
        _i("obs"), _i("ocs"), _i("n"), *_RANGE,
    ),
    # void te_equirect_f32(tex, tbs, cs, channels, h, w, dirs, dbs, rot, rbs, nearest, out, obs, ocs, alpha, add,
    #                      n, q0, q1, nt)
    # void te_sh2_f32(coef, cbs, channels, nk, dirs, dbs, out, obs, ocs, n, q0, q1, nt): pixel range of n per map
    "te_sh2_f32": (
        _ptr("coef", "f32*", lambda a: _last(a, "n") * a["cbs"] + a["channels"] * a["nk"], dense=2),
        _i("cbs"), _n("channels"), _n("nk"),
        _ptr("dirs", "f32*", lambda a: _last(a, "n") * a["dbs"] + 3 * a["n"], dense=3),
        _i("dbs"),
        _ptr("out", "f32*", lambda a: _last(a, "n") * a["obs"] + (a["channels"] - 1) * a["ocs"] + a["n"], dense=2),
        _i("obs"), _i("ocs"), _i("n"), *_RANGE,
    ),
    "te_equirect_f32": (
        _ptr("tex", "f32*", lambda a: _last(a, "n") * a["tbs"] + (a["channels"] - 1) * a["cs"] + a["h"] * a["w"],
             dense=2),
        _i("tbs"), _i("cs"), _n("channels"), _n("h"), _n("w"),
        _ptr("dirs", "f32*", lambda a: _last(a, "n") * a["dbs"] + 3 * a["n"], dense=3),
        _i("dbs"),
        _ptr("rot", "f32*", lambda a: _last(a, "n") * a["rbs"] + 9, dense=1, optional=True),
        _i("rbs"), _n("nearest"),
        _ptr("out", "f32*", lambda a: _last(a, "n") * a["obs"] + (a["channels"] - 1) * a["ocs"] + a["n"], dense=2),
        _i("obs"), _i("ocs"), Param("alpha", "f32"), _n("add"), _i("n"), *_RANGE,
    ),
    # void te_c2e_f32(cube, tbs, fs, cs, channels, size, height, out, obs, ocs, q0, q1, nt): texel range of
    # 2 height^2 per map
    "te_c2e_f32": (
        _ptr("cube", "f32*", lambda a: _maps(a, 2 * a["height"] ** 2) * a["tbs"] + 5 * a["fs"]
             + (a["channels"] - 1) * a["cs"] + a["size"] ** 2, dense=2),
        _i("tbs"), _n("fs"), _n("cs"), _n("channels"), _n("size"), _n("height"),
        _ptr("out", "f32*", lambda a: _maps(a, 2 * a["height"] ** 2) * a["obs"] + (a["channels"] - 1) * a["ocs"]
             + 2 * a["height"] ** 2, dense=2),
        _i("obs"), _i("ocs"), *_RANGE,
    ),
    # void te_e2c_f32(equi, tbs, cs, channels, height, width, size, out, obs, ofs, ocs, q0, q1, nt): texel range
    # of 6 size^2 per map
    "te_e2c_f32": (
        _ptr("equi", "f32*", lambda a: _maps(a, 6 * a["size"] ** 2) * a["tbs"] + (a["channels"] - 1) * a["cs"]
             + a["height"] * a["width"], dense=2),
        _i("tbs"), _i("cs"), _n("channels"), _n("height"), _n("width"), _n("size"),
        _ptr("out", "f32*", lambda a: _maps(a, 6 * a["size"] ** 2) * a["obs"] + 5 * a["ofs"]
             + (a["channels"] - 1) * a["ocs"] + a["size"] ** 2, dense=2),
        _i("obs"), _i("ofs"), _i("ocs"), *_RANGE,
    ),
    # void te_csr_f32(tex, tbs, channels, cs, rowptr, col, w, pos, rows, out, obs, ocs, q0, q1, nt)
    "te_csr_f32": (
        _ptr("tex", "f32*"), _i("tbs"), _n("channels"), _i("cs"),
        _ptr("rowptr", "i64*", lambda a: a["rows"] + 1, dense=1),
        _ptr("col", "i32*", dense=1), _ptr("w", "f32*", dense=1),
        _ptr("pos", "i32*", lambda a: a["rows"], dense=1, optional=True),
        _i("rows"), _ptr("out", "f32*"), _i("obs"), _i("ocs"), *_RANGE,
    ),
}


def _reach(t: Tensor) -> int:
    """Elements of ``t``'s storage from its first element on: what a C pointer to it may read."""
    return t.untyped_storage().nbytes() // t.element_size() - t.storage_offset()


def _dense(t: Tensor, k: int) -> bool:
    """Whether the last ``k`` dimensions of ``t`` are laid out row-major without gaps (size-1 dims aside)."""
    expected = 1
    for size, stride in zip(reversed(t.shape[t.dim() - k:]), reversed(t.stride()[t.dim() - k:]), strict=True):
        if size != 1 and stride != expected:
            return False
        expected *= size
    return True


class CFunction:
    """A checked, keyword-only call of one C entry point (see the module docstring).

    ``calls`` counts the calls that reached the C code (a diagnostic: whether, and how often, a kernel ran).
    """

    def __init__(self, fn: Any, name: str, params: tuple[Param, ...]) -> None:
        self._fn, self.name, self.params = fn, name, params
        self._names = frozenset(p.name for p in params)
        # per parameter: the exact Python types a scalar takes (bool excluded), or None for a pointer
        self._plan = [(p, None if p.kind in _POINTERS else (int, float) if p.kind in ("f64", "f32") else (int,))
                      for p in params]
        self.calls = 0
        fn.argtypes, fn.restype = [p.ctype for p in params], None

    def __call__(self, **args: Any) -> None:
        if args.keys() != self._names:
            missing, extra = sorted(self._names - args.keys()), sorted(args.keys() - self._names)
            raise TypeError(f"{self.name}: missing arguments {missing}, unexpected {extra}")
        values = []
        for p, number in self._plan:
            v = args[p.name]
            if number is None:
                values.append(self._pointer(p, v, args))
            elif type(v) in number:
                values.append(v)
            else:
                raise TypeError(f"{self.name}: {p.name} must be a {p.kind} number, got {type(v).__name__}")
        self.calls += 1
        self._fn(*values)

    def _pointer(self, p: Param, t: Any, args: Mapping[str, Any]) -> int | None:
        if t is None:
            if not p.optional:
                raise TypeError(f"{self.name}: {p.name} must be a tensor, got None")
            return None
        want = _POINTERS[p.kind]
        if not isinstance(t, Tensor) or t.dtype != want or not t.is_cpu:
            got = f"{t.dtype} on {t.device}" if isinstance(t, Tensor) else type(t).__name__
            raise TypeError(f"{self.name}: {p.name} must be a {want} CPU tensor, got {got}")
        if p.dense and not t.is_contiguous() and not _dense(t, min(p.dense, t.dim())):
            raise ValueError(f"{self.name}: {p.name} must be dense in its last {p.dense} dimensions, got strides "
                             f"{t.stride()} for shape {tuple(t.shape)}")
        if p.span is not None and _work(args) and p.span(args) > _reach(t):
            raise ValueError(f"{self.name}: {p.name} holds {_reach(t)} elements from its start, the call reaches "
                             f"{p.span(args)}")
        return t.data_ptr()


@dataclass
class Library:
    """The loaded kernels: one :class:`CFunction` per entry point, whether OpenMP threads them, and the path."""

    path: str
    openmp: bool
    functions: dict[str, CFunction]

    def __getattr__(self, name: str) -> CFunction:
        try:
            return self.__dict__["functions"][name]
        except KeyError:
            raise AttributeError(name) from None


def bind(dll: ctypes.CDLL) -> Library:
    """Bind every entry point of :data:`SIGNATURES` (an ``AttributeError`` if the library lacks one)."""
    functions = {name: CFunction(getattr(dll, name), name, params) for name, params in SIGNATURES.items()}
    dll.te_openmp.restype = ctypes.c_int
    return Library(dll._name, bool(dll.te_openmp()), functions)
