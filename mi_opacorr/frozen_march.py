"""The tiled render's march recorded once and replayed (``dr.freeze``): no trace a frame.

A window frame of a small CT spends a fifth to a third of its time on the host
(bench_frame_cost): most of it tracing the march, the same trace every frame. A frozen
function records the march's kernels on the first frame of a configuration and replays them
on the next frames with the new inputs, bit for bit the traced frame's image.

What the trace reads decides what a replay may reuse: the march reads the integrator's Python
state (the plan, the transfer function's values baked into the kernel, the grid's sizes and
read strategy) and its Dr.Jit arrays (the grid's words, tables, empty-space cells).
:func:`traced_state` walks that state: every plain value, type and identity goes into the
recording's key (a change records anew), every Dr.Jit array becomes an input of the frozen
function (new values, same kernels). The scene's emitters are inputs too (not the scene: its
film and sampler change every frame).

Dr.Jit 1.5 aborts the process when a recording frees or makes an array wrapping NumPy memory
("enqueue_host_func(): this function cannot be recorded"), so the march is frozen only where its
trace makes no such array: not ``dynamic = true`` (its tables come from NumPy each trace), and
with Python's cyclic garbage collector paused while recording (a collection could free one).
Dr.Jit refuses other marches with an error: a read back or an upload inside the trace (the
sample loop's offsets and the light volumes are therefore made before it), or a replay whose
sizes it cannot infer (measured on a 2048^3 grid, bench_bricks). Such a march is traced from
then on, with one log line naming Dr.Jit's reason; the march's own errors are raised as traced.
"""

from __future__ import annotations

import dataclasses
import enum
import gc
import hashlib
import sys
import types
from collections.abc import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

#: Recordings kept per integrator (views, film sizes, twins): the least recently used is
#: dropped beyond it (each holds its kernels and its own temporaries' layout).
RECORDINGS_KEPT = 16

#: NumPy arrays up to this size enter the key by content, larger ones by identity (the march
#: reads none of them: they are the load's, uploaded before any trace).
HASHED_NUMPY_BYTES = 1 << 16

#: The march being recorded: what :func:`_recorded` calls (a module-level function, so that the
#: frozen function holds no reference to an integrator).
_PENDING: list[Callable] = []


def _pending() -> Callable:
    """The march being recorded (a function's result: Dr.Jit traverses the frozen function's
    globals, and a new march a frame in them would record anew every frame)."""
    return _PENDING[-1]


def _recorded(ray, offset, lights: list, key: int, arrays: list):
    """The frozen function: the pending march on the traversed inputs (``lights``: the
    scene's emitters, traversed for the values their lighting reads)."""
    return _pending()(ray, offset)


class FrozenMarch:
    """One integrator's frozen march: :meth:`__call__` replays a recording whose key matches
    the integrator's state, records one where none does, traces where freezing is off."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._function = dr.freeze(_recorded, limit=RECORDINGS_KEPT, warn_after=RECORDINGS_KEPT)

    @property
    def recordings(self) -> int:
        """How many recordings were made (replays make none)."""
        return self._function.n_recordings

    def __call__(self, march: Callable, state: list, ray: mi.Ray3f, offset, scene: mi.Scene):
        """``march(ray, offset) -> (L, T)`` of ``scene``, frozen on ``state`` (the objects whose
        Python values and Dr.Jit arrays the trace reads) and the scene's emitters (not the
        whole scene: its film and sampler change every frame)."""
        if not self.enabled:
            return march(ray, offset)
        key, arrays = traced_state(state, dr.width(ray))
        collecting = gc.isenabled()
        gc.disable()
        _PENDING.append(march)
        try:
            return self._function(ray, offset, list(scene.emitters()), key, arrays)
        except Exception as error:  # noqa: BLE001 (told apart by tracing the march)
            # the march's own error (a user's mistake found at trace time) raises here as
            # it would traced; else Dr.Jit could not record this march: trace it from now on
            try:
                traced = march(ray, offset)
            except Exception as own:
                raise own from None
            self.enabled = False
            mi.Log(mi.LogLevel.Warn, f"opacorr: the march is traced each frame from now on "
                                     f"(Dr.Jit could not record it: {_innermost(error)})")
            return traced
        finally:
            _PENDING.pop()
            if collecting:
                gc.enable()


def _innermost(error: BaseException) -> str:
    """The first line of the innermost cause of ``error`` (Dr.Jit wraps its reasons)."""
    while error.__cause__ is not None:
        error = error.__cause__
    return str(error).splitlines()[0][:240] if str(error) else type(error).__name__


def traced_state(roots: list, width: int) -> tuple[int, list]:
    """``(key, arrays)`` of what a trace reads in ``roots``: a hash of every plain value,
    type and identity (and the ray count ``width``, which a trace may bake in), and every
    Dr.Jit array, in the order of the walk."""
    digest = hashlib.blake2b(digest_size=8)
    arrays: list = []
    _walk(roots, digest, arrays, {})
    digest.update(f"width {width} flags {jit_flags()} code {code_identity()}".encode())
    return int.from_bytes(digest.digest(), "little"), arrays


def jit_flags() -> int:
    """Dr.Jit's flags set now (a flag changes the kernels a trace makes)."""
    return sum(int(flag) for flag in JIT_FLAGS if dr.flag(flag))


#: Dr.Jit's flags (the enum's members once: its iteration is not free).
JIT_FLAGS = tuple(flag for flag in dr.JitFlag if int(flag) & (int(flag) - 1) == 0 and int(flag))


def code_identity() -> int:
    """A hash of the identities of this package's module globals and class attributes: the
    code and the constants a trace runs (a function or a constant replaced, as a test's
    monkeypatch does, records anew)."""
    ids: list[int] = []
    for namespace in _code_namespaces():
        ids.extend(map(id, namespace.values()))
    return hash(tuple(ids))


_namespaces: dict = {}


def _code_namespaces() -> list:
    """The package's module and class namespaces (live views), found again when a module is
    imported."""
    if _namespaces.get("modules") != len(sys.modules):
        found = []
        for name, module in list(sys.modules.items()):
            if name == __package__ or name.startswith(f"{__package__}."):
                found.append(vars(module))
                found.extend(vars(value) for value in vars(module).values()
                             if isinstance(value, type) and value.__module__ == name)
        _namespaces.update(modules=len(sys.modules), found=found)
    return _namespaces["found"]


def _walk(obj, digest, arrays: list, seen: dict) -> None:
    """Feed ``obj`` into ``digest`` and ``arrays`` (:func:`traced_state`)."""
    if obj is None or isinstance(obj, (bool, int, float, str, bytes, enum.Enum)):
        digest.update(f"{type(obj).__name__}:{obj!r};".encode())
        return
    if id(obj) in seen:  # by its place in the walk: a copy of the state walks alike
        digest.update(f"seen {seen[id(obj)]};".encode())
        return
    seen[id(obj)] = len(seen)
    if dr.is_array_v(obj) or dr.is_struct_v(obj):
        digest.update(f"array {type(obj).__name__};".encode())
        if dr.is_jit_v(obj) or dr.is_struct_v(obj):
            arrays.append(obj)
        else:  # a scalar-variant value: a Python value
            digest.update(repr(obj).encode())
        return
    if type(obj).__module__.startswith("drjit") and "Texture" in type(obj).__name__:
        digest.update(f"texture {type(obj).__name__};".encode())
        arrays.append(obj)  # Dr.Jit traverses its tensor
        return
    if isinstance(obj, np.ndarray):
        digest.update(f"ndarray {obj.dtype} {obj.shape};".encode())
        digest.update(obj.tobytes() if obj.nbytes <= HASHED_NUMPY_BYTES else
                      f"{id(obj)}".encode())
        return
    if isinstance(obj, (list, tuple)):
        digest.update(f"{type(obj).__name__} {len(obj)};".encode())
        for item in obj:
            _walk(item, digest, arrays, seen)
        return
    if isinstance(obj, dict):
        _walk_fields(obj.items(), digest, arrays, seen)
        return
    _walk_object(obj, digest, arrays, seen)


def _walk_fields(items, digest, arrays: list, seen: dict) -> None:
    """A mapping's or an object's ``(name, value)`` pairs (walked in place: the identities in
    ``seen`` must stay those of live objects)."""
    digest.update(b"fields;")
    for name, value in items:
        if not isinstance(value, FrozenMarch):
            _walk(name, digest, arrays, seen)
            _walk(value, digest, arrays, seen)


def _walk_object(obj, digest, arrays: list, seen: dict) -> None:
    """Functions by identity and closure, this package's objects by their fields, anything
    else (Mitsuba's objects, callables of other packages) by identity."""
    kind = type(obj)
    digest.update(f"{kind.__module__}.{kind.__qualname__};".encode())
    if isinstance(obj, types.FunctionType):  # its code, and what its closure holds
        digest.update(f"{obj.__code__.co_filename}:{obj.__code__.co_firstlineno};".encode())
        for cell in obj.__closure__ or ():
            _walk(cell.cell_contents, digest, arrays, seen)
    elif isinstance(obj, types.MethodType):
        _walk(obj.__func__, digest, arrays, seen)
        _walk(obj.__self__, digest, arrays, seen)
    elif kind.__module__.startswith("mi_opacorr") or dataclasses.is_dataclass(obj):
        fields = getattr(obj, "__dict__", None)
        _walk_fields(fields.items() if fields is not None else
                     ((name, getattr(obj, name)) for name in getattr(kind, "__slots__", ())
                      if hasattr(obj, name)), digest, arrays, seen)
    else:
        digest.update(f"id {id(obj)};".encode())
        if isinstance(obj, mi.Object):  # a Mitsuba object: Dr.Jit traverses its arrays
            arrays.append(obj)
