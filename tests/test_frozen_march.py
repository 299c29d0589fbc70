"""The tiled render's frozen march (:mod:`mi_opacorr.frozen_march`): a replayed frame is the
traced frame bit for bit, across seeds, views, twins, jitter, film sizes and shading; what
changes the trace (a new transfer function, new data through mi.traverse, a moved light, a
replaced function) is seen; a march Dr.Jit cannot record is traced, with one log line."""

from __future__ import annotations

import dataclasses
import gc
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw, scene_dict, volume_dict

from mi_opacorr import corner_cache, frozen_march, load_volume, ray_axes
from mi_opacorr.volume_scenes import volume_scene

pytestmark = pytest.mark.usefixtures("llvm")  # the tiled render is the LLVM variants'

DIMS = (20, 13, 27)
RESOLUTION = (24, 20)


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    path = empty_cornered_raw(tmp_path_factory.mktemp("frozen"), DIMS, 37, (10, 6))
    return load_volume(path, dims=DIMS, dtype="uint8")


def scene_pair(volume, view: str = "+x", resolution=RESOLUTION, **integrator) -> dict:
    """The same scene loaded twice: its march frozen and traced."""
    scenes = {}
    for frozen in (True, False):
        scenes[frozen] = mi.load_dict(volume_scene(volume, view, resolution, **integrator))
        scenes[frozen].integrator()._frozen_march.enabled = frozen
    return scenes


def assert_frames_equal(scenes: dict, seed: int = 0) -> np.ndarray:
    frozen, traced = (np.asarray(mi.render(scenes[f], seed=seed)) for f in (True, False))
    np.testing.assert_array_equal(frozen, traced)
    march = scenes[True].integrator()._frozen_march
    assert march.enabled and march.recordings >= 1  # recorded, not fallen back to tracing
    return frozen


@pytest.mark.parametrize("transfer", ["gray", "shaded"])
def test_replayed_frames_are_the_traced_frames_across_seeds_and_views(volume, transfer):
    scenes = scene_pair(volume, "+x", transfer=transfer, correction="lacroute", oversampling=2,
                        jitter=True)
    frozen = scenes[True].integrator()._frozen_march
    for seed in (0, 1, 0):
        assert_frames_equal(scenes, seed=seed)
    assert frozen.recordings == 1


@pytest.mark.parametrize("view", ["-z", "-y", "30,20"])
def test_each_view_records_once_twins_included(volume, view):
    """-y and -z march the grid re-stored along the rays (a twin, made on the first frame)."""
    scenes = scene_pair(volume, view, oversampling=2)
    for _ in range(3):
        assert_frames_equal(scenes)
    assert scenes[True].integrator()._frozen_march.recordings <= 2  # the twin's frame, then


def test_a_new_transfer_function_records_anew(volume):
    scenes = scene_pair(volume, oversampling=2)
    before = assert_frames_equal(scenes)
    for scene in scenes.values():
        scene.integrator().set_transfer(opacity_points="0 0 120 0 255 0.9")
    after = assert_frames_equal(scenes)
    assert not np.array_equal(before, after)
    assert scenes[True].integrator()._frozen_march.recordings == 2


def test_a_transfer_function_new_every_frame_is_traced_until_one_repeats(volume):
    """An optimization's loop: a new transfer function each frame records the first
    NEW_KEYS_RECORDED frames, then traces (the same images); a repeated one freezes again."""
    scenes = scene_pair(volume, oversampling=2)
    frozen = scenes[True].integrator()._frozen_march
    recorded = frozen_march.NEW_KEYS_RECORDED
    for step in range(recorded + 3):
        for scene in scenes.values():
            scene.integrator().set_transfer(opacity_points=f"0 0 {100 + step} 0 255 0.9")
        assert_frames_equal(scenes)
    assert frozen.recordings == recorded
    for _ in range(2):  # the last function again: recorded once, then replayed
        assert_frames_equal(scenes)
    assert frozen.recordings == recorded + 1


@pytest.mark.parametrize("view", ["+x", "-z"])
def test_a_dropped_scene_frees_its_integrator_without_the_cyclic_collector(volume, view):
    """The kept walk holds the integrator weakly: dropping the scene frees the integrator
    (its grid, tables and twins) at once, not when Python's cyclic collector next runs."""
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, oversampling=2))
    for _ in range(2):  # recorded, then replayed from the kept walk
        mi.render(scene)
    integrator = weakref.ref(scene.integrator())
    assert scene.integrator()._frozen_march.recordings >= 1
    collecting = gc.isenabled()
    gc.disable()
    try:
        del scene
        assert integrator() is None
    finally:
        if collecting:
            gc.enable()


def test_new_data_through_mi_traverse_is_read(write_grid):
    """A float grid (gridvolume) written through mi.traverse: new values, read by the replay."""
    data = (20.0 + 180.0 * np.random.default_rng(5).random((6, 7, 8))).astype(np.float32)
    scenes = {}
    for frozen in (True, False):
        d = scene_dict(volume_dict(write_grid(data)), width=12, height=10, max_value=255.0,
                       transfer="shaded")
        d["light"] = {"type": "directional", "direction": [0.3, -0.5, -1.0]}
        scenes[frozen] = mi.load_dict(d)
        scenes[frozen].integrator()._frozen_march.enabled = frozen
    before = assert_frames_equal(scenes)
    for scene in scenes.values():
        params = mi.traverse(scene)
        params["integrator.volume.data"] = mi.TensorXf(data[::-1].copy()[..., None])
        params.update()
    after = assert_frames_equal(scenes)
    assert not np.array_equal(before, after)


@pytest.mark.parametrize("self_shadows", ["off", "light_volume"])
def test_a_moved_light_is_read(volume, self_shadows):
    """The light's direction is an input; a light volume (built for the direction before
    the march) is state: a moved light replays, or records anew with its new volume."""
    scenes = scene_pair(volume, transfer="shaded", oversampling=2, self_shadows=self_shadows)
    before = assert_frames_equal(scenes)
    for scene in scenes.values():
        params = mi.traverse(scene)
        params["key_light.to_world"] = mi.Transform4f().rotate([0, 1, 0], 60.0)
        params.update()
    after = assert_frames_equal(scenes)
    assert not np.array_equal(before, after)
    recordings = scenes[True].integrator()._frozen_march.recordings
    assert recordings == (1 if self_shadows == "off" else 2)  # new inputs; a new volume


def test_two_film_sizes_each_replay(volume):
    scenes = {f: mi.load_dict({**volume_scene(volume, "+x", RESOLUTION),
                               "wide": volume_scene(volume, "+x", (40, 28))["sensor"]})
              for f in (True, False)}
    scenes[False].integrator()._frozen_march.enabled = False
    frozen_march_ = scenes[True].integrator()._frozen_march
    for sensor in (0, 1, 0, 1, 0):
        recordings = frozen_march_.recordings
        frozen, traced = (np.asarray(mi.render(scenes[f], sensor=sensor)) for f in (True, False))
        np.testing.assert_array_equal(frozen, traced)
    # a size each, and once more where the rays' literals became inputs: then replays only
    assert frozen_march_.recordings == recordings <= 3


def test_a_replaced_function_records_anew(volume, monkeypatch):
    """The code a trace runs is part of the key: a function replaced between frames (as this
    suite's monkeypatches do) is traced, not a stale recording replayed."""
    scenes = scene_pair(volume, "+x", oversampling=1)
    assert_frames_equal(scenes)
    calls = []
    original = corner_cache.shifted_faces

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(corner_cache, "shifted_faces", counted)
    assert_frames_equal(scenes)
    assert calls and scenes[True].integrator()._frozen_march.recordings == 2


def test_the_code_identity_follows_identities_not_equal_values(monkeypatch):
    """A constant replaced by an equal value of another type (6 by 6.0) may trace another
    kernel: the code's identity changes; put back, it is the first one again."""
    first = frozen_march.code_identity()
    assert frozen_march.code_identity() == first
    monkeypatch.setattr(ray_axes, "BITS_PER_GRID", float(ray_axes.BITS_PER_GRID))
    assert frozen_march.code_identity() != first
    monkeypatch.undo()
    assert frozen_march.code_identity() == first


def test_a_march_dr_jit_cannot_record_is_traced_with_one_log_line(capfd):
    """A march reading an evaluated array that is not among the state's inputs cannot be
    recorded: the march is traced, from then on, and says so once."""
    outside = dr.arange(mi.Float, 8)
    dr.eval(outside)
    frozen = frozen_march.FrozenMarch(True)

    def march(ray, offset):
        return ray.o.x + dr.gather(mi.Float, outside, mi.UInt32(3)), ray.o.y

    ray = mi.Ray3f(mi.Point3f(dr.arange(mi.Float, 4), 0.0, 0.0), mi.Vector3f(1, 0, 0))
    capfd.readouterr()
    for _ in range(2):
        L, _ = frozen(march, [], ray, None, mi.load_dict({"type": "scene"}))
        np.testing.assert_array_equal(np.asarray(L), [3.0, 4.0, 5.0, 6.0])
    assert not frozen.enabled
    out = capfd.readouterr()
    assert (out.out + out.err).count("traced each frame") == 1


def test_the_march_s_own_error_is_raised_and_freezing_stays_on():
    frozen = frozen_march.FrozenMarch(True)

    def march(ray, offset):
        raise ValueError("opacorr: a user's mistake found at trace time")

    ray = mi.Ray3f(mi.Point3f(dr.arange(mi.Float, 4), 0.0, 0.0), mi.Vector3f(1, 0, 0))
    with pytest.raises(ValueError, match="user's mistake"):
        frozen(march, [], ray, None, mi.load_dict({"type": "scene"}))
    assert frozen.enabled


def test_dynamic_tables_are_traced_not_frozen(volume):
    """``dynamic = true`` uploads its tables from NumPy in the trace, which Dr.Jit 1.5 cannot
    record (it would abort): its march is traced."""
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, dynamic=True))
    assert not scene.integrator()._frozen_march.enabled
    assert np.all(np.isfinite(np.asarray(mi.render(scene))))


@dataclasses.dataclass
class State:
    """A state to key: a plain value, a NumPy array and a Dr.Jit array."""

    n: int
    table: np.ndarray = dataclasses.field(default_factory=lambda: np.arange(4.0))
    values: object = dataclasses.field(default_factory=lambda: mi.Float(1, 2))


def test_the_key_follows_the_values_not_the_identities():
    key, arrays = frozen_march.traced_state([State(2)], 16)
    assert frozen_march.traced_state([State(2)], 16)[0] == key  # a copy keys alike
    assert frozen_march.traced_state([State(3)], 16)[0] != key  # a plain value
    assert frozen_march.traced_state([State(2)], 17)[0] != key  # the ray count
    changed = State(2)
    changed.table[1] = 7.0
    assert frozen_march.traced_state([changed], 16)[0] != key  # a small NumPy array's values
    assert len(arrays) == 1 and isinstance(arrays[0], mi.Float)


class Holder:
    """A package-like object for the memo's walk: fields, a list, a dict and a closure."""

    def __init__(self) -> None:
        self.n = 2
        self.items = [1.0, State(1)]
        self.table = {"a": np.arange(3.0)}
        scale = 2.0

        def scaled(x):
            return scale * x

        self.scaled = scaled


Holder.__module__ = "mi_opacorr.tests"  # walked by its fields, as the package's objects


def rebind_closure(holder: Holder) -> None:
    holder.scaled.__closure__[0].cell_contents = 3.0


CHANGES = {
    "a field": lambda h, plan: setattr(h, "n", 3),
    "a nested field": lambda h, plan: setattr(h.items[1], "n", 5),
    "a list in place": lambda h, plan: h.items.append(4),
    "a dict in place": lambda h, plan: h.table.update(b=1),
    "a small array in place": lambda h, plan: h.table["a"].__setitem__(0, 9.0),
    "a closure's cell": lambda h, plan: rebind_closure(h),
    "the plan's field": lambda h, plan: setattr(plan, "n", 7),
}


@pytest.mark.parametrize("change", CHANGES)
def test_the_memo_keys_as_a_fresh_walk_after_any_change(change):
    """The memo reuses its walk only where a fresh walk keys alike: a frame's copy of a root
    (the plan) holding the same objects reuses it; any change in place walks anew."""
    holder, plan = Holder(), State(2)
    memo = frozen_march.StateMemo()
    key = memo.traced_state([holder, plan], 16)[0]
    walk = memo._walk
    copied = dataclasses.replace(plan)
    copied.table, copied.values = plan.table, plan.values  # the same objects: reused
    assert memo.traced_state([holder, copied], 16)[0] == key and memo._walk is walk
    assert memo.traced_state([holder, copied], 17)[0] != key  # the ray count, not the walk
    CHANGES[change](holder, copied)
    now, arrays = memo.traced_state([holder, copied], 16)
    assert now == frozen_march.traced_state([holder, copied], 16)[0] != key
    assert memo._walk is not walk and len(arrays) == 2


def test_the_memo_walks_anew_where_a_replaced_root_is_held_inside():
    """A root met inside another object too walks as "seen" there: its copy would not."""
    plan = State(2)
    holder = Holder()
    holder.plan = plan
    memo = frozen_march.StateMemo()
    key = memo.traced_state([holder, plan], 16)[0]
    copied = dataclasses.replace(plan, table=plan.table, values=plan.values)
    assert memo.traced_state([holder, copied], 16)[0] == \
        frozen_march.traced_state([holder, copied], 16)[0] != key


@pytest.mark.parametrize("integrator", [
    {"transfer": "gray", "oversampling": 2},
    {"transfer": "shaded", "oversampling": 5},  # obliquely: the sample loop's offsets
    {"transfer": "shaded", "oversampling": 2, "self_shadows": "light_volume"},
])
def test_replayed_frames_walk_the_state_once(volume, integrator):
    """Nothing a frame makes anew sits in the walked state (a frame's copy of the plan
    holds the same objects): the memo's walk is kept from the second frame on."""
    scenes = scene_pair(volume, "30,20", correction="lacroute", **integrator)
    memo = scenes[True].integrator()._frozen_march._state
    assert_frames_equal(scenes, seed=0)
    walk = memo._walk
    for seed in (1, 2):
        assert_frames_equal(scenes, seed=seed)
        assert memo._walk is walk


def test_inputs_too_large_to_replay_are_traced_without_a_word(volume, monkeypatch, capfd):
    """A grid whose words Dr.Jit 1.5 cannot size on replay (2^31 entries: 2048^3 at 8 bits)
    is traced every frame, silently: here the limit lowered to the test grid's size."""
    monkeypatch.setattr(frozen_march, "MAX_FROZEN_ENTRIES", 16)
    scenes = scene_pair(volume, "+x", correction="lacroute", oversampling=2)
    for seed in (0, 1):
        frozen, traced = (np.asarray(mi.render(scenes[f], seed=seed)) for f in (True, False))
        np.testing.assert_array_equal(frozen, traced)
    march = scenes[True].integrator()._frozen_march
    assert march.enabled and march.recordings == 0
    assert "traced each frame" not in capfd.readouterr().err
