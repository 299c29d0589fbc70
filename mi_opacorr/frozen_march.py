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
film and sampler change every frame). The walk is kept between frames (:class:`StateMemo`)
while every object it went through holds the same objects: a replayed frame checks
identities instead of walking and hashing again.

Dr.Jit 1.5 aborts the process when a recording frees or makes an array wrapping NumPy memory
("enqueue_host_func(): this function cannot be recorded"), so the march is frozen only where its
trace makes no such array: not ``dynamic = true`` (its tables come from NumPy each trace), and
with Python's cyclic garbage collector paused while recording (a collection could free one).
Dr.Jit refuses other marches with an error: a read back or an upload inside the trace (the
sample loop's offsets and the light volumes are therefore made before it), or a replay whose
sizes it cannot infer (an input of 2^31 entries: a 2048^3 grid's words, which are therefore
traced every frame, :data:`MAX_FROZEN_ENTRIES`). Such a march is traced from then on, with
one log line naming Dr.Jit's reason; the march's own errors are raised as traced.
"""

from __future__ import annotations

import dataclasses
import enum
import gc
import hashlib
import itertools
import operator
import sys
import types
import weakref
from collections import deque
from collections.abc import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

#: Recordings kept per integrator (views, film sizes, twins): the least recently used is
#: dropped beyond it (each holds its kernels and its own temporaries' layout).
RECORDINGS_KEPT = 16

#: A march whose key was new on more than this many frames in a row (an optimization's
#: transfer function, new every step: fit_transfer) is traced, not recorded, until a key
#: repeats: a recording that is never replayed costs a trace and more (Dr.Jit warns once
#: a function was recorded ``warn_after`` times), and would push out the views' recordings.
NEW_KEYS_RECORDED = 3

#: How many of the last frames' keys tell a repeated key from a new one.
KEYS_REMEMBERED = RECORDINGS_KEPT

#: Inputs of this many entries or more are not frozen: Dr.Jit 1.5's replay fails to size
#: them ("replay(): Error, determining size of variable!"), measured with a 2048^3 8-bit grid
#: (2^31 words; 2048^2 x 1040, 1.1e9 words, replays).
MAX_FROZEN_ENTRIES = 2**31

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
        self._state = StateMemo()
        self._recent_keys: deque[int] = deque(maxlen=KEYS_REMEMBERED)
        self._new_keys_in_a_row = 0

    def state_changed(self) -> None:
        """The integrator's state was replaced (new data or transfer function): the last
        walk's objects are let go now, not at the next frame's check."""
        self._state.forget()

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
        key, arrays = self._state.traced_state(state, dr.width(ray))
        if self._state.widest >= MAX_FROZEN_ENTRIES:
            return march(ray, offset)  # traced (MAX_FROZEN_ENTRIES)
        if not self._worth_recording(key):
            return march(ray, offset)  # a new key every frame: traced (NEW_KEYS_RECORDED)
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

    def _worth_recording(self, key: int) -> bool:
        """Whether a frame of ``key`` is frozen: not while the keys were new on more than
        :data:`NEW_KEYS_RECORDED` frames in a row (a key seen among the last
        :data:`KEYS_REMEMBERED`, recorded or traced, freezes again)."""
        repeated = key in self._recent_keys
        if not repeated:
            self._recent_keys.append(key)
        self._new_keys_in_a_row = 0 if repeated else self._new_keys_in_a_row + 1
        return self._new_keys_in_a_row <= NEW_KEYS_RECORDED


def _innermost(error: BaseException) -> str:
    """The first line of the innermost cause of ``error`` (Dr.Jit wraps its reasons)."""
    while error.__cause__ is not None:
        error = error.__cause__
    return str(error).splitlines()[0][:240] if str(error) else type(error).__name__


def traced_state(roots: list, width: int) -> tuple[int, list]:
    """``(key, arrays)`` of what a trace reads in ``roots``: a hash of every plain value,
    type and identity (and the ray count ``width``, which a trace may bake in), and every
    Dr.Jit array, in the order of the walk."""
    walk = _Walk(roots)
    return walk.key(width), walk.arrays


class StateMemo:
    """The last walk of one integrator's state, reused while every object it went through
    holds the same objects (:meth:`_Walk.unchanged`): a frame's walk of ~500 objects costs
    0.6-1.3 ms, most of a replayed small frame's host time; checking them costs a fraction."""

    def __init__(self) -> None:
        self._walk: _Walk | None = None
        self.keep = True  # False: walk every frame (benchmarks time the memo so)

    def traced_state(self, roots: list, width: int) -> tuple[int, list]:
        """As :func:`traced_state`, from the last walk where nothing in it changed."""
        if self._walk is None or not self.keep or not self._walk.unchanged(roots):
            self._walk = _Walk(roots)
        return self._walk.key(width), self._walk.arrays

    @property
    def widest(self) -> int:
        """The most entries of one Dr.Jit array in the last walk (found once a walk)."""
        if self._walk.widest is None:
            self._walk.widest = max((dr.width(a) for a in self._walk.arrays
                                     if dr.is_array_v(a)), default=0)
        return self._walk.widest

    def forget(self) -> None:
        """Drop the last walk (and what it holds: the arrays of a state replaced)."""
        self._walk = None


def jit_flags() -> int:
    """Dr.Jit's flags set now (a flag changes the kernels a trace makes)."""
    return sum(int(flag) for flag in JIT_FLAGS if dr.flag(flag))


#: Dr.Jit's flags (the enum's members once: its iteration is not free).
JIT_FLAGS = tuple(flag for flag in dr.JitFlag if int(flag) & (int(flag) - 1) == 0 and int(flag))


def code_identity() -> int:
    """A hash of the identities of this package's module globals and class attributes: the
    code and the constants a trace runs (a function or a constant replaced, as a test's
    monkeypatch does, records anew). Hashed again only where a value is not the last call's
    (comparing 2000 values costs a tenth of hashing their identities)."""
    values = [tuple(namespace.values()) for namespace in _code_namespaces()]
    last = _code["values"]
    # by identity: a global replaced by an equal value (16 by 16.0) is a change
    if last is None or len(last) != len(values) or \
            not all(map(same_objects, values, last)):
        _code.update(values=values,
                     identity=hash(tuple(map(id, itertools.chain.from_iterable(values)))))
    return _code["identity"]


#: The last :func:`code_identity`: the values it hashed and their hash.
_code: dict = {"values": None, "identity": 0}


_namespaces: dict = {}


def same_objects(a, b) -> bool:
    """Whether the sequences ``a`` and ``b`` hold the same objects in the same order (by
    identity: no ``__eq__`` runs, an equal copy differs)."""
    return len(a) == len(b) and all(map(operator.is_, a, b))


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


#: Python's plain values: they enter the key as themselves (their ``repr`` tells the types
#: apart: ``1``, ``1.0``, ``True``, ``'1'``); subclasses (enums, NumPy scalars) by isinstance.
_PLAIN_TYPES = frozenset((type(None), bool, int, float, str, bytes))
_PLAIN = (bool, int, float, str, bytes, enum.Enum)


class _Walk:
    """One walk of the traced state (:func:`traced_state`): ``tokens``, what goes into the key
    in the walk's order (gathered and hashed once: hashing each of ~500 objects on its own
    cost a millisecond), ``contents``, the small NumPy arrays' bytes, ``arrays``, the Dr.Jit
    arrays and Mitsuba objects found, and ``nodes``, every mutable object walked with what it
    held (:meth:`unchanged`)."""

    __slots__ = ("tokens", "contents", "arrays", "seen", "again", "nodes", "roots",
                 "fresh_roots", "widest", "_base", "_root_slots", "_root_kinds")

    def __init__(self, roots: list) -> None:
        self.tokens: list = []
        self.contents = hashlib.blake2b(digest_size=8)
        self.arrays: list = []
        self.widest: int | None = None  # StateMemo.widest, found at the first frame
        self.seen: dict = {}
        self.again: set = set()  # the objects met more than once
        # (object, how its contents are read, the contents then): the walk holds them, so
        # that no identity in ``seen`` is reused by a new object while the walk is kept
        self.nodes: list = []
        # the roots held weakly (the integrator holds this walk: a strong reference would
        # make a cycle, its grid and tables kept after the scene is dropped until Python's
        # cyclic collector runs); a node of a root names its place among them
        self.roots = tuple(map(_weakly, roots))
        self._root_slots = {id(root): _RootSlot(i) for i, root in enumerate(roots)}
        self._root_kinds = tuple((id(root), type(root)) for root in roots)
        self.tokens.append(("list", len(roots)))
        for root in roots:
            self.visit(root)
        # the roots met only as roots (a frame's copy of the plan)
        self.fresh_roots = [id(root) not in self.again for root in roots]
        self._base = hashlib.blake2b(repr(self.tokens).encode(), digest_size=8)
        self._base.update(self.contents.digest())

    def key(self, width: int) -> int:
        """The recording's key: the walk's, the ray count and what changes every kernel."""
        digest = self._base.copy()
        digest.update(f"width {width} flags {jit_flags()} code {code_identity()}".encode())
        return int.from_bytes(digest.digest(), "little")

    def unchanged(self, roots: list) -> bool:
        """Whether walking ``roots`` would give this walk's tokens and arrays: every node
        holds the same objects in the same order (small NumPy arrays the same bytes); a root
        may be another object of the same type holding the same objects (a frame's copy of
        the plan) where it was met as a root only and the new one is met nowhere else."""
        if len(roots) != len(self.roots):
            return False
        for held_root, (old_id, kind), new, fresh in zip(
                self.roots, self._root_kinds, roots, self.fresh_roots, strict=True):
            if held_root() is new:
                continue
            # another object (the old one may be gone, its identity the new one's): only
            # where the old one was met as a root only and the new one is met nowhere else
            if not fresh or type(new) is not kind or \
                    (id(new) in self.seen and id(new) != old_id):
                return False
        for obj, contents, held in self.nodes:
            now = contents(roots[obj.index] if type(obj) is _RootSlot else obj)
            if contents is _array_contents:
                if now != held:
                    return False
            elif not same_objects(now, held):
                return False
        return True

    def visit(self, obj) -> None:
        kind = type(obj)
        if kind in _PLAIN_TYPES or isinstance(obj, _PLAIN):
            self.tokens.append(obj)
            return
        if id(obj) in self.seen:  # by its place in the walk: a copy of the state walks alike
            self.tokens.append(("seen", self.seen[id(obj)]))
            self.again.add(id(obj))
            return
        self.seen[id(obj)] = len(self.seen)
        if isinstance(obj, (list, tuple)):
            self.tokens.append((kind.__name__, len(obj)))
            if not isinstance(obj, tuple):  # a tuple holds the same objects for ever
                self.nodes.append((obj, tuple, tuple(obj)))
            for item in obj:
                self.visit(item)
        elif isinstance(obj, dict):
            self.fields(self.node(obj, _flat_items))
        elif isinstance(obj, np.ndarray):
            self.ndarray(obj)
        elif dr.is_array_v(obj) or dr.is_struct_v(obj):
            self.tokens.append(("array", kind.__name__))
            if dr.is_jit_v(obj) or dr.is_struct_v(obj):
                self.arrays.append(obj)
            else:  # a scalar-variant value: a Python value
                self.tokens.append(repr(obj))
        elif kind.__module__.startswith("drjit") and "Texture" in kind.__name__:
            self.tokens.append(("texture", kind.__name__))
            self.arrays.append(obj)  # Dr.Jit traverses its tensor
        else:
            self.other(obj)

    def node(self, obj, contents: Callable) -> tuple:
        """``contents(obj)``, kept as a node."""
        held = contents(obj)
        self.nodes.append((self._root_slots.get(id(obj), obj), contents, held))
        return held

    def ndarray(self, obj: np.ndarray) -> None:
        """Small arrays by content, large ones by identity (:data:`HASHED_NUMPY_BYTES`)."""
        dtype, shape, content = self.node(obj, _array_contents)
        self.tokens.append(("ndarray", dtype, shape))
        if content is None:
            self.tokens.append(("id", id(obj)))
        else:
            self.contents.update(content)

    def fields(self, flat: tuple) -> None:
        """``(name, value, name, value, ...)`` of a mapping or an object, walked in place
        (the identities in ``seen`` must stay those of live objects)."""
        self.tokens.append("fields")
        for name, value in zip(flat[::2], flat[1::2], strict=True):
            if not isinstance(value, FrozenMarch):
                self.visit(name)
                self.visit(value)

    def other(self, obj) -> None:
        """Functions by identity and closure, this package's objects by their fields, anything
        else (Mitsuba's objects, callables of other packages) by identity."""
        kind = type(obj)
        self.tokens.append(f"{kind.__module__}.{kind.__qualname__}")
        if kind is types.FunctionType:  # its code, and what its closure holds
            code, *cells = self.node(obj, _function_contents)
            self.tokens.append((code.co_filename, code.co_firstlineno))
            for cell in cells:
                self.visit(cell)
        elif kind is types.MethodType:
            self.visit(obj.__func__)
            self.visit(obj.__self__)
        elif kind.__module__.startswith("mi_opacorr") or dataclasses.is_dataclass(obj):
            self.fields(self.node(obj, _object_fields))
        else:
            self.tokens.append(("id", id(obj)))
            if isinstance(obj, mi.Object):  # a Mitsuba object: Dr.Jit traverses its arrays
                self.arrays.append(obj)


@dataclasses.dataclass(frozen=True, slots=True)
class _RootSlot:
    """A walk's node that is one of its roots: the ``index``-th (held weakly)."""

    index: int


def _weakly(obj) -> Callable:
    """A weak reference to ``obj`` where it takes one, else a strong one (a call gives
    ``obj``)."""
    try:
        return weakref.ref(obj)
    except TypeError:
        return lambda: obj


def _flat_items(mapping: dict) -> tuple:
    return tuple(itertools.chain.from_iterable(mapping.items()))


def _object_fields(obj) -> tuple:
    """An object's attributes as ``(name, value, ...)``: its ``__dict__`` or its slots."""
    fields = getattr(obj, "__dict__", None)
    if fields is not None:  # not the integrator's FrozenMarch (it holds the walk: a cycle)
        return tuple(itertools.chain.from_iterable(
            item for item in fields.items() if not isinstance(item[1], FrozenMarch)))
    names = (name for name in getattr(type(obj), "__slots__", ()) if hasattr(obj, name))
    return tuple(itertools.chain.from_iterable((name, getattr(obj, name)) for name in names))


def _function_contents(function: types.FunctionType) -> tuple:
    """A function's code and what its closure holds (a cell can be rebound)."""
    return (function.__code__, *(cell.cell_contents for cell in function.__closure__ or ()))


def _array_contents(array: np.ndarray) -> tuple:
    """``(dtype, shape, bytes)``: the bytes of an array up to :data:`HASHED_NUMPY_BYTES` (a
    digest of them), None for a larger one (it enters the key by identity)."""
    content = None
    if array.nbytes <= HASHED_NUMPY_BYTES and not array.dtype.hasobject:
        flat = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        content = hashlib.blake2b(flat, digest_size=16).digest()
    return array.dtype.str, array.shape, content
