"""Persistent store of traced and lowered computations (``jax.export``), beside the JAX cache.

Why. JAX's persistent compilation cache keeps compiled executables, but every new process still
traces each jitted function in Python and lowers it to StableHLO before it can look the
executable up. For the big top-level functions of a reprocess (the filter's epoch engine, the
smoother's linearisation and IMU preintegration) that is ~4 s of a worker's first mission
(measured with ``jax.monitoring``, 30-min mission, warm compilation cache, 2026-12-25): the
first-mission cost that bounds the speed-up of a batch on several worker processes (issue 5).
Here the traced computation is exported once (``jax.export.export``), serialized to disk and
later processes deserialize it and call it (``Exported.call``): no Python tracing, no lowering
of the function body, and the executable still comes from the compilation cache.

What. :class:`Persistent` wraps a ``jax.jit`` or ``equinox.filter_jit`` function (:func:`jit`,
:func:`persistent` build both at once). While a store
folder is set (:func:`enable`; :func:`jaxslam.batch.enable_compilation_cache` sets
``<cache>/exported``) a call from outside any trace looks up its *signature* - the argument
pytree's structure, its static parts and the shapes and dtypes of its arrays - first in this
process, then on disk (``<name>-<key>.jaxexp``), else exports and stores it. Every call of a
signature, the first one included, then runs the exported computation, so that a process that
exported and one that loaded compute the same executable (bit-identical batch results between
workers). Without a store folder, inside a trace, or for arguments it cannot key safely, the
call goes to the wrapped function unchanged.

Keys. The on-disk key hashes the store format, this package's source files, the versions of
jax, jaxlib, equinox, lineax, optimistix and numpy, ``jax_enable_x64``, the compile options,
and a *stable token* of the arguments' structure and static values: types and functions by
module, qualified name and code position (closures, defaults and ``functools.partial`` arguments
recursively), numbers and strings by value, numpy arrays by content. A static value without a
stable token (an object known only by its address) makes the call fall back to the wrapped
function: a key must never match a different computation. Module-level globals a function
reads while tracing are covered by the source hash, not by their run-time value: do not
monkeypatch them in a process that uses the store.

Executables. Beside each exported computation the store keeps its compiled executable for this
host (``<name>-<key>-<host>.jaxexe``, ``jax.experimental.serialize_executable``), keyed also on
the CPU (model and instruction-set flags: XLA compiles for the host's features), the XLA flags
and the backend's version. A process that finds it deserializes and loads it: no lowering of
the exported module, no hashing of it for the compilation cache, no cache lookup (measured on
a worker's first 5-min mission: ~1.6 s of lowering and ~1.8 s of cache retrieval for ~100
executables, 2026-12-25). It is the executable the compilation cache would have returned
(compiled from the same module with the same options), so the results are the same.

Writes are atomic (temporary file, then rename); an unreadable entry is traced (or compiled)
again and rewritten. ``JAXSLAM_EXPORTED=off`` turns the store off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import importlib
import importlib.metadata
import io
import logging
import os
import pickle
import sys
import types
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import numpy as np

__all__ = ["Persistent", "jit", "persistent", "enable", "disable", "store_dir", "stats", "ENV_VAR"]

ENV_VAR = "JAXSLAM_EXPORTED"
FORMAT = 1
SUFFIX = ".jaxexp"
EXE_SUFFIX = ".jaxexe"

log = logging.getLogger("jaxslam.exported")

_state: dict = {"dir": None}
_NAMES: dict[str, Callable] = {}
_stats = {"exported": 0, "loaded": 0, "fallback": 0, "unreadable": 0, "compiled": 0, "executables": 0}
_WRAPPERS: list = []  # every Persistent, for `forget_executables`


def enable(path: os.PathLike | str | None) -> None:
    """Use ``path`` as the store (created when needed); None turns it off."""
    if path is None or os.environ.get(ENV_VAR, "").lower() in ("0", "off", "false", "no"):
        _state["dir"] = None
        return
    _state["dir"] = Path(path)


def disable() -> None:
    _state["dir"] = None


def store_dir() -> Optional[Path]:
    """The current store folder, or None when off."""
    return _state["dir"]


@contextlib.contextmanager
def enabled(path: os.PathLike | str | None):
    """:func:`enable` for the block, the previous setting back afterwards."""
    prev = _state["dir"]
    enable(path)
    try:
        yield
    finally:
        _state["dir"] = prev


def stats() -> dict:
    """Counts of this process: signatures ``exported`` (traced and stored), ``loaded`` (from
    disk), ``fallback`` (calls sent to the wrapped function: no stable key), ``unreadable``
    entries replaced, executables ``compiled`` (and stored) and ``executables`` loaded."""
    return dict(_stats)


def forget_executables() -> None:
    """Drop the executables the wrappers hold in this process (with `jax.clear_caches`, so that
    `jaxslam.batch.jit_memory.release_compiled` frees their memory mappings); later calls load
    them from the store again."""
    for w in _WRAPPERS:
        w._mem.clear()


class Unkeyable(Exception):
    """A static value without a stable token: the call falls back to the wrapped function."""


# ----------------------------------------------------------------------------- stable tokens


@functools.lru_cache(maxsize=1)
def _host_digest() -> str:
    """What a compiled executable depends on beyond its module and options: the CPU (model and
    instruction-set flags, read from ``/proc/cpuinfo`` where there is one), the machine type,
    ``XLA_FLAGS`` and the CPU backend's platform version."""
    import platform

    h = hashlib.sha256(f"format {FORMAT}".encode())
    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("model name", "flags", "Features", "CPU implementer", "CPU part")):
                    cpu += line
                if line.strip() == "":  # the first processor's block is enough
                    break
    except OSError:
        cpu = platform.processor()
    client = jax.devices()[0].client
    for part in (platform.machine(), cpu, os.environ.get("XLA_FLAGS", ""), client.platform,
                 client.platform_version):
        h.update(repr(part).encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def _environment_digest() -> str:
    """Source files of this package and the versions the traced computation depends on."""
    h = hashlib.sha256(f"format {FORMAT}".encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    for dist in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy"):
        try:
            v = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            v = "-"
        h.update(f"{dist}={v}".encode())
    return h.hexdigest()


def _module_level(obj) -> Optional[str]:
    """``module:qualname`` when ``obj`` is what that name resolves to (a module-level function,
    class or singleton), else None."""
    mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not isinstance(mod, str) or not isinstance(qual, str) or "<locals>" in qual:
        return None
    target = sys.modules.get(mod)
    for part in qual.split("."):
        target = getattr(target, part, None)
        if target is None:
            return None
    return f"{mod}:{qual}" if target is obj else None


def _token(obj, depth: int = 0):
    """A value equal across processes exactly when ``obj`` stands for the same computation."""
    if depth > 40:
        raise Unkeyable("nested too deeply")
    d = depth + 1
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        return (type(obj).__name__, repr(obj))
    if obj is Ellipsis or obj is NotImplemented:  # constants of code (``x[..., 0]``)
        return ("const", repr(obj))
    if isinstance(obj, slice):
        return ("slice", _token(obj.start, d), _token(obj.stop, d), _token(obj.step, d))
    if isinstance(obj, (tuple, list)):
        return (type(obj).__name__, tuple(_token(x, d) for x in obj))
    if isinstance(obj, dict):
        return ("dict", tuple(sorted((repr(_token(k, d)), _token(v, d)) for k, v in obj.items())))
    if isinstance(obj, (frozenset, set)):
        return (type(obj).__name__, tuple(sorted(repr(_token(x, d)) for x in obj)))
    if isinstance(obj, enum.Enum):
        return ("enum", _token(type(obj), d), obj.name)
    if isinstance(obj, np.dtype):
        return ("dtype", str(obj))
    if isinstance(obj, (np.ndarray, np.generic)):
        a = np.asarray(obj)
        return ("ndarray", str(a.dtype), a.shape, hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest())
    if isinstance(obj, jax.Array):
        return _token(np.asarray(obj), d)
    if isinstance(obj, functools.partial):
        return ("partial", _token(obj.func, d), _token(obj.args, d), _token(obj.keywords, d))
    if isinstance(obj, types.MethodType):
        return ("method", _token(obj.__self__, d), _token(obj.__func__, d))
    if isinstance(obj, type):
        name = _module_level(obj)
        if name is None and obj.__module__ == "builtins":  # NoneType and the other unnamed ones
            name = f"builtins:{obj.__qualname__}"
        if name is None:
            raise Unkeyable(f"class {obj!r} is not module-level")
        return ("type", name)
    if isinstance(obj, types.CodeType):  # bytecode, constants (nested code too) and names
        return ("code", obj.co_qualname, obj.co_firstlineno, hashlib.sha256(obj.co_code).hexdigest()[:16],
                tuple(_token(c, d) for c in obj.co_consts), obj.co_names)
    if isinstance(obj, types.FunctionType):
        cells = tuple(_token(c.cell_contents, d) for c in (obj.__closure__ or ()))
        return ("function", obj.__module__, obj.__qualname__, _token(obj.__code__, d),
                _token(obj.__defaults__, d), _token(obj.__kwdefaults__, d), cells)
    name = _module_level(obj)
    if name is not None:  # module-level callables and singletons (jnp functions, builtins)
        return ("named", name)
    if dataclasses.is_dataclass(obj):  # equinox Modules and frozen dataclasses
        return ("dataclass", _token(type(obj), d),
                tuple((f.name, _token(getattr(obj, f.name, None), d)) for f in dataclasses.fields(obj)))
    wrapped = getattr(obj, "__wrapped__", None)  # jitted / wrapped functions
    if wrapped is not None and wrapped is not obj:
        return ("wrapped", _token(type(obj), d), _token(wrapped, d))
    r = repr(obj)
    if type(obj).__repr__ is not object.__repr__ and "0x" not in r and _module_level(type(obj)):
        return ("repr", _token(type(obj), d), r)  # value-like objects (sentinels)
    raise Unkeyable(f"no stable token for {type(obj).__qualname__} {r[:80]}")


def _tree_token(td):
    nd = td.node_data()
    if nd is None:
        return "*"
    typ, aux = nd
    return (_token(typ), _token(aux), tuple(_tree_token(c) for c in td.children()))


# ----------------------------------------------------------------------------- the wrapper


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


@dataclasses.dataclass
class _Entry:
    fn: Callable  # jax.jit(Exported.call)
    out_tree: Any


class Persistent:
    """A jitted function whose traced computation is kept in the store (see the module text).

    ``jitted``: a ``jax.jit`` (every argument leaf dynamic; Python scalars are weakly typed
    arrays) or ``equinox.filter_jit`` (``static_nonarrays=True``: non-array leaves static)
    function; ``name``: the store's file prefix; ``compiler_options``: the ones ``jitted`` was
    compiled with (they are applied to the exported call as well). Other attributes
    (``lower``, ``__wrapped__``, ...) are the wrapped function's."""

    def __init__(self, jitted: Callable, name: str, *, compiler_options: Optional[dict] = None,
                 static_nonarrays: bool = False):
        self.jitted = jitted
        self.name = name
        self.compiler_options = dict(compiler_options or {})
        self.static_nonarrays = static_nonarrays
        self._fun = jitted.__wrapped__
        self._mem: dict = {}
        # the on-disk key names the function by ``name`` only: one name, one function
        known = _NAMES.setdefault(name, self._fun)
        if known is not self._fun:
            raise ValueError(f"jaxslam.exported: the store name {name!r} is taken by {known!r}")
        functools.update_wrapper(self, self._fun)
        _WRAPPERS.append(self)

    def __getattr__(self, item):
        return getattr(self.jitted, item)

    def __call__(self, *args):
        folder = _state["dir"]
        if folder is None:
            return self.jitted(*args)
        leaves, treedef = jax.tree.flatten(args)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self.jitted(*args)
        if self.static_nonarrays:
            mask = tuple(_is_array(x) for x in leaves)
        else:
            mask = tuple(True for _ in leaves)
            if not all(_is_array(x) or isinstance(x, (bool, int, float, complex)) for x in leaves):
                return self.jitted(*args)
        dyn = [x for x, m in zip(leaves, mask) if m]
        statics = tuple(x for x, m in zip(leaves, mask) if not m)
        avals = tuple(jax.typeof(x) for x in dyn)
        try:
            mkey = (folder, treedef, statics, mask, avals)
            entry = self._mem.get(mkey)
        except TypeError:  # an unhashable static value
            _stats["fallback"] += 1
            return self.jitted(*args)
        if entry is None:
            entry = self._entry(folder, treedef, mask, statics, dyn, avals)
            self._mem[mkey] = entry
        if entry is False:
            _stats["fallback"] += 1
            return self.jitted(*args)
        return entry.out_tree.unflatten(entry.fn(*dyn))

    # -- building an entry

    def _key(self, treedef, mask, statics, avals) -> str:
        h = hashlib.sha256()
        for part in (self.name, _environment_digest(), bool(jax.config.jax_enable_x64),
                     sorted(self.compiler_options.items()), _tree_token(treedef), mask,
                     _token(statics), [(a.shape, str(a.dtype), a.weak_type) for a in avals]):
            h.update(repr(part).encode())
            h.update(b"\0")
        return h.hexdigest()[:40]

    def _entry(self, folder: Path, treedef, mask, statics, dyn, avals):
        try:
            key = self._key(treedef, mask, statics, avals)
        except Unkeyable as exc:
            log.debug("%s: not stored (%s)", self.name, exc)
            return False
        path = folder / f"{self.name}-{key}{SUFFIX}"
        rec = _read(path)
        if rec is not None:
            _stats["loaded"] += 1
        else:
            try:
                exp, out_tree = self._export(treedef, mask, statics, dyn)
                blob = _dumps({"format": FORMAT, "exported": bytes(exp.serialize()), "out_tree": out_tree})
                # the exporting process runs what the others will load (the round trip included)
                rec = _loads(blob)
            except Exception as exc:  # noqa: BLE001 - not exportable: the plain jit path
                log.debug("%s: not stored (%s: %s)", self.name, type(exc).__name__, exc)
                return False
            _write(path, blob)
            _stats["exported"] += 1
        exp, out_tree = rec
        return _Entry(self._executable(folder, key, exp, dyn), out_tree)

    def _executable(self, folder: Path, key: str, exp, dyn) -> Callable:
        """``exp.call`` compiled for ``dyn``: loaded from the store (``.jaxexe``), else compiled
        (from JAX's compilation cache when it is there) and stored; the plain ``jax.jit`` of
        ``exp.call`` when the executable cannot be serialized here."""
        call = jax.jit(exp.call, compiler_options=self.compiler_options or None)
        try:
            path = folder / f"{self.name}-{key}-{_host_digest()}{EXE_SUFFIX}"
        except Exception as exc:  # noqa: BLE001 - no CPU backend description: lower every time
            log.debug("%s: executable not stored (%s: %s)", self.name, type(exc).__name__, exc)
            return call
        try:
            blob = path.read_bytes()
        except FileNotFoundError:
            blob = None
        except OSError as exc:
            log.warning("executable %s unreadable (%s): compiling again", path, exc)
            _stats["unreadable"] += 1
            blob = None
        if blob is not None:
            try:
                compiled = _load_executable(blob)
                _stats["executables"] += 1
                return compiled
            except Exception as exc:  # noqa: BLE001 - a damaged entry is replaced, never fatal
                log.warning("executable %s unreadable (%s: %s): compiling again", path,
                            type(exc).__name__, exc)
                _stats["unreadable"] += 1
        try:
            from jax.experimental.serialize_executable import serialize

            with _fresh_compile():
                payload, in_tree, out_tree = serialize(call.lower(*dyn).compile())
            blob = _dumps({"format": FORMAT, "executable": payload, "in_tree": in_tree, "out_tree": out_tree})
            compiled = _load_executable(blob)  # what the other processes will run
        except Exception as exc:  # noqa: BLE001 - not serializable: lowered in every process
            log.debug("%s: executable not stored (%s: %s)", self.name, type(exc).__name__, exc)
            return call
        _write(path, blob)
        _stats["compiled"] += 1
        return compiled

    def _export(self, treedef, mask, statics, dyn):
        box = []

        def flat(*d):
            it, st = iter(d), iter(statics)
            out = self._fun(*treedef.unflatten([next(it) if m else next(st) for m in mask]))
            oleaves, otree = jax.tree.flatten(out)
            if not all(isinstance(x, jax.Array) for x in oleaves):
                raise Unkeyable("the function returns non-array leaves")
            box.append(otree)
            return oleaves

        opts = self.compiler_options or None
        exp = jax.export.export(jax.jit(flat, compiler_options=opts))(*dyn)
        return exp, box[0]


def jit(fun: Callable, name: str, *, compiler_options: Optional[dict] = None) -> Persistent:
    """``jax.jit(fun, compiler_options=...)`` kept in the store as ``name``: the compile options
    given once, for the plain and the exported path alike."""
    return Persistent(jax.jit(fun, compiler_options=compiler_options), name,
                      compiler_options=compiler_options)


def persistent(name: str, *, compiler_options: Optional[dict] = None, filter: bool = False):
    """Decorator form of :func:`jit` for a plain function; ``filter=True``: ``equinox.filter_jit``
    instead (non-array leaves static)."""
    if filter:
        if compiler_options:
            raise ValueError("equinox.filter_jit takes no compile options")
        import equinox as eqx

        return lambda fun: Persistent(eqx.filter_jit(fun), name, static_nonarrays=True)
    return lambda fun: jit(fun, name, compiler_options=compiler_options)


# ----------------------------------------------------------------------------- files


_PLAIN = (type(None), bool, int, float, complex, str, bytes, tuple, list, dict, type,
          types.FunctionType, types.ModuleType)


class _Pickler(pickle.Pickler):
    """Module-level singletons (equinox's ``MISSING`` field marker in a Module's treedef, which
    its unflatten compares by identity) are stored by name and resolve to the same object."""

    def persistent_id(self, obj):
        if isinstance(obj, _PLAIN) or isinstance(obj, (np.ndarray, np.generic)):
            return None
        mod = sys.modules.get(getattr(type(obj), "__module__", ""))
        if mod is None:
            return None
        for k, v in vars(mod).items():
            if v is obj:
                return f"{mod.__name__}:{k}"
        return None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        mod, _, name = str(pid).partition(":")
        return getattr(importlib.import_module(mod), name)


def _dumps(obj) -> bytes:
    buf = io.BytesIO()
    _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


def _read(path: Path):
    """(Exported, output treedef) from ``path``, None when absent or unreadable (counted)."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("exported computation %s unreadable (%s): tracing again", path, exc)
        _stats["unreadable"] += 1
        return None
    try:
        return _loads(blob)
    except Exception as exc:  # noqa: BLE001 - a damaged entry is replaced, never fatal
        log.warning("exported computation %s unreadable (%s: %s): tracing again", path,
                    type(exc).__name__, exc)
        _stats["unreadable"] += 1
        return None


def _loads(blob: bytes):
    rec = _Unpickler(io.BytesIO(blob)).load()
    if rec.get("format") != FORMAT:
        raise ValueError(f"format {rec.get('format')!r}")
    return jax.export.deserialize(bytearray(rec["exported"])), rec["out_tree"]


@contextlib.contextmanager
def _fresh_compile():
    """Compile without JAX's persistent compilation cache for the block: an executable the
    cache returned cannot be serialized again (jaxlib 0.10.2, XLA:CPU: the copy loads, then
    fails when run with ``NOT_FOUND: Function ... not found``; `tests/test_exported.py`). Uses
    JAX's private switch; without it no executable is stored (`_executable` falls back)."""
    from jax._src import compilation_cache as cc

    with cc._cache_initialized_mutex:
        saved = (cc._cache_checked, cc._cache_used)
        cc._cache_checked, cc._cache_used = True, False
    try:
        yield
    finally:
        with cc._cache_initialized_mutex:
            cc._cache_checked, cc._cache_used = saved


def _load_executable(blob: bytes):
    """A `jax.stages.Compiled` from a stored executable record."""
    from jax.experimental.serialize_executable import deserialize_and_load

    rec = _Unpickler(io.BytesIO(blob)).load()
    if rec.get("format") != FORMAT:
        raise ValueError(f"format {rec.get('format')!r}")
    return deserialize_and_load(rec["executable"], rec["in_tree"], rec["out_tree"])


def _write(path: Path, blob: bytes) -> None:
    """Atomically (`jaxslam.io.atomic`); a failure only costs the reuse."""
    from jaxslam.io.atomic import atomic_write_bytes

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, blob)
    except Exception as exc:  # noqa: BLE001
        log.warning("exported computation %s not stored (%s: %s)", path, type(exc).__name__, exc)
