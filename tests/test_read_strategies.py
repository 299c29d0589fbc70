"""The ways to read the grid (mi_opacorr.read_strategies) and the planner that picks one
(mi_opacorr.planner): every strategy renders the same image bit for bit; a forced strategy is
taken or refused in one line; the planner measures once, caches its choice per machine and
problem, ignores a corrupt cache with a log line, and chooses deterministically."""

from __future__ import annotations

import json
import time

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from mi_opacorr import (
    calibration,
    cli,
    load_volume,
    parameters,
    planner,
    plans,
    read_strategies,
    wavefront,
)
from mi_opacorr.volume_scenes import volume_scene

pytestmark = pytest.mark.usefixtures("llvm")

DIMS = (21, 18, 23)  # (x, y, z): odd sizes, so bricks are partly padding
RESOLUTION = (20, 18)
VIEWS = ("-z", "+x", "30,20")
#: Shaded rays exactly along x read the face words by the face shift, which interpolates y
#: and z before x: a few float32 roundings from the words' trilinear order (tests/
#: test_corner_reuse.py bounds the lookups themselves).
FACE_SHIFT_RTOL = 4e-6


@pytest.fixture(scope="module")
def volumes(tmp_path_factory):
    """An 8-bit and a 16-bit CT-like volume (a smooth blob over noise, air in one corner)."""
    folder = tmp_path_factory.mktemp("strategies")
    rng = np.random.default_rng(35)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in DIMS[::-1]), indexing="ij")
    blob = np.exp(-3.0 * (x**2 + y**2 + z**2))
    out = {}
    for dtype, top in (("uint8", 255), ("uint16", 4095)):
        data = (top * (0.7 * blob + 0.3 * rng.random(blob.shape))).astype(dtype)
        data[:6, :5, :] = 0
        path = folder / f"volume_{dtype}.raw"
        data.tofile(path)
        out[dtype] = load_volume(path, dims=DIMS, dtype=dtype)
    return out


def render(volume, view: str, strategy: str, **parameters) -> np.ndarray:
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, read_strategy=strategy,
                                      **parameters))
    assert scene.integrator().read_choice["strategy"] == strategy
    return np.asarray(mi.render(scene))


def applicable(volume, **parameters) -> list[str]:
    integrator = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, **parameters)).integrator()
    return [s.name for s in read_strategies.applicable(integrator.grid, integrator._need)]


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("dtype, transfer", [("uint8", "gray"), ("uint8", "shaded"),
                                             ("uint16", "gray"), ("uint16", "shaded")])
def test_every_strategy_renders_the_same_image(volumes, view, dtype, transfer):
    parameters = {"correction": "lacroute", "oversampling": 2, "transfer": transfer,
                  "transfer_function": "window"}
    names = applicable(volumes[dtype], **parameters)
    expected = {("uint8", "gray"): ["face_words", "words"],
                ("uint8", "shaded"): ["float_table", "face_words", "gradient_words", "words"],
                ("uint16", "gray"): ["face_words", "words"],
                ("uint16", "shaded"): ["float_table", "words"]}[dtype, transfer]
    assert names == expected
    reference = render(volumes[dtype], view, "words", **parameters)
    assert reference[..., 3].max() > 0.2  # the volume is seen
    for name in names[:-1]:
        image = render(volumes[dtype], view, name, **parameters)
        if view in ("+x", "-z") and name == "face_words" and transfer == "shaded":
            # the face shift of values and gradients interpolates y and z before x (along -z:
            # in the grid re-stored along z, mi_opacorr.axis_views)
            np.testing.assert_allclose(image, reference, rtol=FACE_SHIFT_RTOL, atol=1e-9)
            continue
        np.testing.assert_array_equal(image, reference, err_msg=f"{name} differs from words")


@pytest.mark.parametrize("strategy", ["gradient_words", "face_words"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_shading_only_visible_samples_is_bit_for_bit(volumes, monkeypatch, strategy, n):
    """A shaded sample's gradient and lighting in a branch on its opacity (classifier's
    ``lazy``; N = 3: the sample loop obliquely): taken where nothing is reused from the last
    cell (obliquely, and at N = 1 reading gradient words in every view), the image that of
    the eager classifier bit for bit (the window leaves transparent samples in the box)."""
    from mi_opacorr.grid import Grid
    taken = []
    first = Grid.value_then_gradient
    monkeypatch.setattr(Grid, "value_then_gradient",
                        lambda *args: taken.append(1) or first(*args))
    for view in VIEWS:
        scene = mi.load_dict(volume_scene(
            volumes["uint8"], view, RESOLUTION, read_strategy=strategy, correction="lacroute",
            oversampling=n, transfer="shaded", transfer_function="window"))
        images = []
        for lazy in (False, True):
            scene.integrator()._lazy_shading = lazy
            taken.clear()
            images.append(np.asarray(mi.render(scene)))
            expected = lazy and (view == "30,20" or (n == 1 and strategy == "gradient_words"))
            assert bool(taken) == expected, (view, lazy)
        assert images[0][..., 3].max() > 0.2
        np.testing.assert_array_equal(images[1], images[0], err_msg=view)


def test_a_gridvolume_reads_its_values(volumes):
    volume = volumes["uint8"]
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, grid=volume.plugin_dict(
        compact=False), transfer="shaded"))
    assert scene.integrator().read_choice["strategy"] == "values"
    with pytest.raises(RuntimeError, match="'read_strategy': 'words' cannot read this volume"
                       r" \(a float32 gridvolume"):
        mi.load_dict(volume_scene(volume, "-z", RESOLUTION, grid=volume.plugin_dict(
            compact=False), read_strategy="words"))


def test_a_strategy_that_cannot_serve_is_refused_in_one_line(volumes):
    with pytest.raises(RuntimeError) as error:
        mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION, read_strategy="face_words",
                                  lookup_memory=0.0))
    message = str(error.value).splitlines()[-1]
    assert "'read_strategy': 'face_words' cannot read this volume" in message
    assert "lookup_memory 0 GiB" in message and "one of: words" in message
    with pytest.raises(ValueError, match="unknown read_strategy 'fastest'; allowed values: "
                       "auto, values"):  # (checked before the scene is loaded)
        mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION, read_strategy="fastest"))


def test_the_parameter_lists_every_strategy():
    assert parameters.READ_STRATEGIES == read_strategies.NAMES


def test_choose_is_deterministic_and_prefers_smaller_tables_on_a_tie():
    sizes = {"face_words": 400, "words": 0, "gradient_words": 200}
    assert planner.choose({"face_words": 10.0, "words": 12.0}, sizes) == "face_words"
    # within TIE_FRACTION of the fastest: the smaller tables win
    assert planner.choose({"face_words": 10.0, "words": 10.2}, sizes) == "words"
    timings = {"face_words": 9.0, "gradient_words": 9.1, "words": 11.0}
    assert {planner.choose(dict(timings), sizes) for _ in range(5)} == {"gradient_words"}


@pytest.fixture
def planned(monkeypatch, tmp_path):
    """The planner on for the test's small volumes, its cache in tmp_path, its log kept."""
    monkeypatch.setattr(planner, "PLANNER_MIN_VOXELS", 1)
    monkeypatch.setenv("MI_OPACORR_CACHE_DIR", str(tmp_path))
    logged = []
    monkeypatch.setattr(planner, "_log", logged.append)
    return tmp_path, logged


def fixed_timings(monkeypatch, timings: dict, views: list | None = None,
                  tiles: list | None = None) -> list:
    """The calibration march timed as ``timings[strategy]`` (a number: spread evenly over
    the views; a list: a time a view), through ``calibration.calibrate_views``, which
    ``calibrate`` sums; returns the strategies timed (``views``, ``tiles``: get the
    calibration's ray directions and tiles a view of each call)."""
    timed = []

    def calibrate_views(candidates, install, march, grid, working_set,
                        directions=calibration.CALIBRATION_VIEWS,
                        tiles_a_view=calibration.CALIBRATION_TILES):
        timed.extend(s.name for s in candidates)
        if views is not None:
            views.append(directions)
        if tiles is not None:
            tiles.append(tiles_a_view)
        run_each(candidates, install, march, grid, directions)
        return {s.name: per_view(timings[s.name], len(directions)) for s in candidates}, 0.0

    monkeypatch.setattr(calibration, "calibrate_views", calibrate_views)
    return timed


def run_each(candidates, install, march, grid, directions) -> None:
    """Every candidate's kernel run once along each calibration direction (untimed)."""
    for strategy in candidates:
        install(strategy)
        for d in directions:
            dr.eval(*march(calibration.calibration_rays(grid.to_grid, grid.resolution, d)))


def per_view(ms, views: int) -> list:
    """A fixed timing a view: a list as it is, a number spread evenly over the views."""
    return list(ms) if isinstance(ms, list) else [ms / views] * views


def test_the_planner_measures_once_and_caches_its_choice(volumes, planned, monkeypatch):
    folder, _ = planned
    timed = fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0})
    parameters = {"correction": "lacroute", "oversampling": 2}
    scene = mi.load_dict(volume_scene(volumes["uint8"], "30,20", RESOLUTION, **parameters))
    integrator = scene.integrator()
    assert integrator.read_choice["reason"] == "the built-in order until the first render " \
        "measures"
    image = np.asarray(mi.render(scene))
    assert timed == ["face_words", "words"]
    assert integrator.read_choice["strategy"] == "face_words"
    assert integrator.read_choice["reason"] == "measured"
    entries = json.loads((folder / planner.CACHE_FILE).read_text())
    (entry,) = entries.values()
    assert entry["chosen"] == "face_words" and entry["timings_ms"]["words"] == 9.0
    # the second load takes the cached choice: nothing is measured, the same image
    timed.clear()
    again = mi.load_dict(volume_scene(volumes["uint8"], "30,20", RESOLUTION, **parameters))
    assert again.integrator().read_choice["reason"].startswith("plan cache")
    np.testing.assert_array_equal(np.asarray(mi.render(again)), image)
    assert timed == []


def test_the_plans_command_lists_and_forgets_the_cache(volumes, planned, monkeypatch, capsys):
    """``mi-opacorr plans`` prints each measured plan; ``--forget`` removes the cache, and
    the next load of a like volume measures again."""
    folder, _ = planned
    fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0})
    parameters = {"correction": "lacroute", "oversampling": 2}
    mi.render(mi.load_dict(volume_scene(volumes["uint8"], "30,20", RESOLUTION, **parameters)))
    (key,) = json.loads((folder / planner.CACHE_FILE).read_text())
    assert cli.main(["plans"]) == 0
    listed = capsys.readouterr().out
    assert f"{folder / planner.CACHE_FILE}: 1 plan\n" in listed
    assert f"  {key}: face_words (measured " in listed
    assert "face_words 5.0 ms, words 9.0 ms" in listed
    assert cli.main(["plans", "--forget"]) == 0
    assert "forgot 1 plan " in capsys.readouterr().out
    assert not (folder / planner.CACHE_FILE).exists()
    again = mi.load_dict(volume_scene(volumes["uint8"], "30,20", RESOLUTION, **parameters))
    assert again.integrator().read_choice["reason"] == ("the built-in order until the first "
                                                        "render measures")


@pytest.mark.parametrize("twins", [True, False])
def test_the_calibration_runs_along_x_where_axis_views_march_twins(volumes, planned,
                                                                   monkeypatch, twins):
    """A -z frame marches the twin turned to x: its calibration rays run along -x of the
    grid where twins are made (the packed grid, no self-shadows), else along -z."""
    views = []
    fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0}, views)
    scene = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION, oversampling=2))
    scene.integrator()._axis_twins = twins
    mi.render(scene)
    assert views == [calibration.calibration_views(twins)]
    assert views[0][0] == ((-1.0, 0.0, 0.0) if twins else (0.0, 0.0, -1.0))
    assert views[0][1:] == calibration.CALIBRATION_VIEWS[1:]


def test_the_choice_follows_the_timings(volumes, planned, monkeypatch):
    fixed_timings(monkeypatch, {"face_words": 9.0, "words": 5.0})
    scene = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION, oversampling=2))
    mi.render(scene)
    assert scene.integrator().read_choice["strategy"] == "words"
    assert scene.integrator().grid.corners is None  # the face words are gone


def test_a_corrupt_cache_is_ignored_with_a_log_line(volumes, planned, monkeypatch):
    folder, logged = planned
    (folder / planner.CACHE_FILE).write_text("{ this is not json")
    fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0})
    scene = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION))
    mi.render(scene)
    assert scene.integrator().read_choice["reason"] == "measured"
    assert len(logged) == 1 and "is corrupt" in logged[0] and str(folder) in logged[0]
    assert json.loads((folder / planner.CACHE_FILE).read_text())  # rewritten whole


def test_forced_and_small_grids_measure_nothing(volumes, planned, monkeypatch):
    timed = fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0})
    forced = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION,
                                       read_strategy="words"))
    mi.render(forced)
    assert forced.integrator().read_choice == {"strategy": "words", "reason": "forced"}
    monkeypatch.setattr(planner, "PLANNER_MIN_VOXELS", int(np.prod(DIMS)) + 1)
    small = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION))
    mi.render(small)
    assert small.integrator().read_choice == {"strategy": "face_words",
                                              "reason": "the built-in order"}
    assert timed == []


def test_the_real_calibration_times_every_strategy(volumes, planned):
    """Unpatched: the calibration marches run and time each applicable strategy."""
    folder, _ = planned
    scene = mi.load_dict(volume_scene(volumes["uint8"], "-z", RESOLUTION, transfer="shaded",
                                      oversampling=2))
    mi.render(scene)
    choice = scene.integrator().read_choice
    assert set(choice["timings_ms"]) == {"float_table", "face_words", "gradient_words", "words"}
    assert all(ms > 0.0 for ms in choice["timings_ms"].values())
    assert choice["strategy"] == planner.choose(choice["timings_ms"], {
        s.name: s.table_bytes(scene.integrator().grid, scene.integrator()._need)
        for s in read_strategies.STRATEGIES if s.name in choice["timings_ms"]})
    assert planner.describe(choice).startswith(f"read strategy {choice['strategy']} (measured")


def test_calibration_rays_cross_the_volume():
    """The calibration rays of a planned size (>= 128^3) cross the grid's box."""
    resolution = (160, 140, 130)
    to_grid = np.diag([2.0, 3.0, 0.5, 1.0])  # anisotropic voxels: world != grid
    lo, hi = np.full(3, -0.5), np.array(resolution) - 0.5
    rays = calibration.CALIBRATION_TILES * calibration.TILE**2
    for direction in {*calibration.CALIBRATION_VIEWS, *calibration.TWIN_CALIBRATION_VIEWS}:
        ray = calibration.calibration_rays(to_grid, resolution, direction)
        o = np.stack([np.asarray(c) for c in ray.o], -1) @ to_grid[:3, :3].T + to_grid[:3, 3]
        d = to_grid[:3, :3] @ np.array([float(c[0]) for c in ray.d])
        with np.errstate(divide="ignore"):
            ta, tb = (lo - o) / d, (hi - o) / d
        t_enter = np.nanmax(np.minimum(ta, tb), axis=1)
        t_exit = np.nanmin(np.maximum(ta, tb), axis=1)
        hits = t_exit > np.maximum(t_enter, 0.0)
        # oblique: the image's corners lie beside the volume's silhouette, as in a render
        assert 0.8 * rays <= len(o) <= 1.2 * rays and len(o) % calibration.TILE**2 == 0
        assert hits.mean() >= (1.0 if 0.0 in direction else 0.6), direction


def test_calibration_tiles_are_the_renders_tiles_at_a_frames_pixel_spacing():
    """Each tile: 32 x 32 neighbouring rays a frame's pixel apart, in the tiled render's
    packets (16 lanes: a 4 x 4 block, rows in order); about CALIBRATION_TILES of them."""
    resolution = (301, 324, 56)
    ray = calibration.calibration_rays(np.eye(4), resolution, (0.0, 0.0, -1.0))
    x, y = (np.asarray(c) for c in ray.o[:2])
    pixel = calibration.frame_pixel(resolution)
    assert pixel == pytest.approx(np.linalg.norm(resolution) / 512)
    tile = calibration.TILE
    tiles = len(x) // tile**2
    assert len(x) == tiles * tile**2 and abs(tiles - calibration.CALIBRATION_TILES) <= 1
    more = calibration.calibration_rays(np.eye(4), resolution, (0.0, 0.0, -1.0),
                                        calibration.SKIP_CALIBRATION_TILES)
    assert abs(dr.width(more.o) // tile**2 - calibration.SKIP_CALIBRATION_TILES) <= 2
    for t in range(tiles):
        tx, ty = x[t * tile**2:(t + 1) * tile**2], y[t * tile**2:(t + 1) * tile**2]
        grid_x, grid_y = np.rint((tx - tx.min()) / pixel), np.rint((ty - ty.min()) / pixel)
        np.testing.assert_allclose(grid_x * pixel + tx.min(), tx, atol=1e-3)
        assert {(a, b) for a, b in zip(grid_x, grid_y, strict=True)} == {
            (a, b) for a in range(tile) for b in range(tile)}  # a whole 32 x 32 block
        # the first packet: 4 rows of 4 from the tile's corner (the image's v may run
        # along -y of the grid)
        first = slice(0, calibration.PACKET**2)
        steps_x = np.abs(grid_x[first] - grid_x[0])
        steps_y = np.abs(grid_y[first] - grid_y[0])
        np.testing.assert_array_equal(steps_x, np.tile(np.arange(4), 4))
        np.testing.assert_array_equal(steps_y, np.repeat(np.arange(4), 4))


@pytest.mark.parametrize("tiles", [calibration.CALIBRATION_TILES,
                                   calibration.SKIP_CALIBRATION_TILES])
@pytest.mark.parametrize("size", [(345, 372), (372, 64), (100, 100), (20, 20)])
def test_the_tile_lattice_fits_the_image(size, tiles):
    across, down = calibration.tile_lattice(*size, tiles)
    assert across * calibration.TILE <= max(size[0], calibration.TILE)
    assert down * calibration.TILE <= max(size[1], calibration.TILE)
    fits = (size[0] // calibration.TILE) * (size[1] // calibration.TILE)
    assert across * down == min(tiles, max(fits, 1)) or (
        fits >= tiles and abs(across * down - tiles) <= 2)


def test_calibration_rounds_interleave_and_keep_each_strategys_fastest(monkeypatch):
    """Round 1 in the candidates' order, round 2 reversed (its first candidate not built
    again); a strategy's time is its fastest round a view, summed over the views."""

    class Named:
        def __init__(self, name):
            self.name = name

    a, b = Named("a"), Named("b")
    rounds = {"a": [[5.0, 9.0], [7.0, 4.0]], "b": [[6.0, 6.0], [8.0, 1.0]]}
    installed, compiled = [], []
    current = {}

    def install(strategy):
        installed.append(strategy.name)
        current["name"] = strategy.name

    def time_march(march, rays, flush=None, compile_first=True):
        compiled.append(compile_first)
        return (1.0 if compile_first else 0.0), rounds[current["name"]].pop(0)

    monkeypatch.setattr(calibration, "CALIBRATION_ROUNDS", 2)
    monkeypatch.setattr(calibration, "time_march", time_march)
    per_view, compile_ms = calibration._calibrate([a, b], install, None, [None, None],
                                                  lambda s: 0)
    timings = {name: sum(ms) for name, ms in per_view.items()}
    assert installed == ["a", "b", "a"]
    assert compiled == [True, True, False, False] and compile_ms == 2.0
    assert timings == {"a": 5.0 + 4.0, "b": 6.0 + 1.0}
    # a candidate far slower after the first round is not timed again; with one contender
    # left there is no second round (it cannot change the pick)
    c = Named("c")
    rounds.update({"a": [[5.0, 5.0], [4.0, 4.0]], "b": [[6.0, 5.0], [5.0, 6.0]],
                   "c": [[20.0, 20.0]]})
    installed.clear()
    per_view, _ = calibration._calibrate([a, b, c], install, None, [None, None], lambda s: 0)
    timings = {name: sum(ms) for name, ms in per_view.items()}
    assert installed == ["a", "b", "c", "b", "a"]
    assert timings == {"a": 8.0, "b": 10.0, "c": 40.0}
    rounds.update({"a": [[5.0, 5.0]], "c": [[20.0, 20.0]]})
    installed.clear()
    per_view, _ = calibration._calibrate([a, c], install, None, [None, None], lambda s: 0)
    timings = {name: sum(ms) for name, ms in per_view.items()}
    assert installed == ["a", "c"] and timings == {"a": 10.0, "c": 40.0}
    # a burst that nearly doubles a candidate's first round keeps it in the second, where
    # it runs fastest
    rounds.update({"a": [[5.0, 5.0], [5.0, 5.0]], "b": [[9.0, 9.0], [3.0, 3.0]]})
    installed.clear()
    per_view, _ = calibration._calibrate([a, b], install, None, [None, None], lambda s: 0)
    timings = {name: sum(ms) for name, ms in per_view.items()}
    assert installed == ["a", "b", "a"] and timings == {"a": 10.0, "b": 6.0}


def test_a_timed_run_is_the_kernels_alone_after_the_trace_and_the_flush():
    """The march's trace (here a 30 ms wait) is outside the timed runs, as a frame's replay
    pays none; the compiling run holds it; each timed run is flushed after its trace."""
    events = []

    def march(ray):
        events.append("trace")
        time.sleep(0.03)
        return [dr.arange(mi.Float, 16) + ray]

    compile_ms, fastest = calibration.time_march(march, [mi.Float(1.0), mi.Float(2.0)],
                                                 flush=lambda: events.append("flush"))
    assert compile_ms >= 2 * 30.0
    assert len(fastest) == 2 and max(fastest) < 15.0
    runs = 1 + calibration.CALIBRATION_REPEATS  # each under MIN_TIMED_MS: the most repeats
    assert events == (["trace"] + ["trace", "flush"] * (runs - 1)) * 2
    _, fastest = calibration.time_march(march, [mi.Float(1.0)], compile_first=False)
    assert max(fastest) < 15.0


def test_every_candidate_is_timed_in_one_cache_state(monkeypatch):
    """From flushed caches for all where the largest working set exceeds the threshold."""

    class Named:
        def __init__(self, name):
            self.name = name

    flushes = []
    monkeypatch.setattr(calibration, "CacheFlush", lambda: "flush")
    monkeypatch.setattr(calibration, "time_march", lambda march, rays, flush=None,
                        compile_first=True: (flushes.append(flush), (0.0, [1.0]))[1])
    llc = calibration.cpu.cpu_facts()["last_level_cache"]
    sizes = {"small": llc, "large": 5 * llc}
    calibration._calibrate([Named("small"), Named("large")], lambda s: None, None, [None],
                           lambda s: sizes[s.name])
    assert flushes and set(flushes) == {"flush"}
    flushes.clear()
    sizes["large"] = 2 * llc
    calibration._calibrate([Named("small"), Named("large")], lambda s: None, None, [None],
                           lambda s: sizes[s.name])
    assert flushes and set(flushes) == {None}


def test_skipping_is_taken_only_where_faster_by_more_than_the_margin():
    march = 10.0
    edge = march * (1.0 - planner.SKIP_MARGIN)
    assert planner.choose_skipping({planner.SKIP: 0.999 * edge, planner.MARCH: march})
    assert not planner.choose_skipping({planner.SKIP: 1.001 * edge, planner.MARCH: march})
    assert not planner.choose_skipping({planner.SKIP: march, planner.MARCH: march})


@pytest.fixture(scope="module")
def quarter_air(tmp_path_factory):
    """32^3 8-bit noise with air where x < 12: a quarter of the macro cells empty, a share
    at which whether skipping pays depends on the machine."""
    data = np.random.default_rng(38).integers(1, 256, (32, 32, 32)).astype(np.uint8)
    data[:, :, :12] = 0
    path = tmp_path_factory.mktemp("quarter_air") / "quarter_air.raw"
    data.tofile(path)
    return load_volume(path, dims=(32, 32, 32), dtype="uint8")


SKIP_PARAMETERS = {"oversampling": 2, "termination_threshold": 1.0}


def test_the_planner_measures_whether_skipping_pays(quarter_air, planned, monkeypatch):
    tiles = []
    timed = fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0, "skip": 4.0,
                                        "march": 6.0}, tiles=tiles)
    scene = mi.load_dict(volume_scene(quarter_air, "30,20", RESOLUTION, **SKIP_PARAMETERS))
    integrator = scene.integrator()
    key, macro = integrator._plan.skip_open
    assert plans.MIN_EMPTY_FRACTION <= macro.fraction < plans.SKIP_ALWAYS_FRACTION
    image = np.asarray(mi.render(scene))
    assert timed[-2:] == ["skip", "march"] and integrator._plan.skip is macro
    # the read strategies over the calibration's tiles, the skips over more of the image
    assert tiles == [calibration.CALIBRATION_TILES, calibration.SKIP_CALIBRATION_TILES]
    assert integrator.read_choice["skipping"]["skipping"] == {"axis": True, "oblique": True}
    assert ("empty-space skipping along the axes on, obliquely on (measured: axis: skip "
            "2.7 ms, march 4.0 ms; oblique: skip 1.3 ms, march 2.0 ms") in \
        planner.describe(integrator.read_choice)
    # the next load takes the cached choice: nothing measured, the same image
    timed.clear()
    again = mi.load_dict(volume_scene(quarter_air, "30,20", RESOLUTION, **SKIP_PARAMETERS))
    assert again.integrator()._plan.skip_open is None
    assert again.integrator()._plan.skip is not None
    np.testing.assert_array_equal(np.asarray(mi.render(again)), image)
    assert timed == []


def test_skipping_is_chosen_for_the_axis_views_and_the_oblique_ones_apart(quarter_air,
                                                                          planned,
                                                                          monkeypatch):
    """Per-view calibration times where the skips pay along the axes and lose obliquely:
    an axis frame's plan skips, an oblique frame's does not (its ray clip stays); cached as
    measured; the images are the plain march's bit for bit."""
    fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0,
                                "skip": [1.0, 1.0, 5.0], "march": [2.0, 2.0, 3.0]})
    scene = mi.load_dict(volume_scene(quarter_air, "+x", RESOLUTION, **SKIP_PARAMETERS))
    integrator = scene.integrator()
    mi.render(scene)
    assert integrator.read_choice["skipping"]["skipping"] == {"axis": True, "oblique": False}
    assert "along the axes on, obliquely off" in planner.describe(integrator.read_choice)
    for view, skips in (("+x", True), ("30,20", False)):
        scene = mi.load_dict(volume_scene(quarter_air, view, RESOLUTION, **SKIP_PARAMETERS))
        integrator = scene.integrator()
        assert integrator._plan.skip_open is None  # from the cache
        assert integrator._plan.skip_in == {"axis": True, "oblique": False}
        _, _, ray, _, _ = wavefront.camera_rays(scene, scene.sensors()[0], 0, 1, [])
        plan = plans.render_plan(integrator, mi.Ray3f(ray))
        assert (plan.skip is not None) == skips and plan.visible is not None
        image = np.asarray(mi.render(scene))
        plain = mi.load_dict(volume_scene(quarter_air, view, RESOLUTION,
                                          empty_space_skipping=False, **SKIP_PARAMETERS))
        np.testing.assert_array_equal(np.asarray(mi.render(plain)), image)


def test_read_plans_are_keyed_by_the_share_of_empty_cells(quarter_air, planned,
                                                          monkeypatch):
    """A transfer function that leaves another share of the cells empty has a plan of its
    own: measured at the next render (the twins of the old strategy dropped), and taken
    from the cache when the first function comes back, the image as before."""
    folder, _ = planned
    timings = {"face_words": 5.0, "words": 9.0, "skip": 4.0, "march": 6.0}
    timed = fixed_timings(monkeypatch, timings)
    scene = mi.load_dict(volume_scene(quarter_air, "-z", RESOLUTION, **SKIP_PARAMETERS))
    integrator = scene.integrator()
    first_key = integrator._reads.key
    assert first_key.endswith("|empty0.2")  # a quarter of the cells: floored to a tenth
    image = np.asarray(mi.render(scene))
    assert integrator.read_choice["strategy"] == "face_words"
    # the same data, all but its brightest values transparent: more cells empty
    timings.update({"face_words": 9.0, "words": 5.0})
    timed.clear()
    integrator.set_transfer(opacity_points="0 0 250 0 255 1")
    assert float(integrator._reads.key.rsplit("|empty", 1)[1]) > 0.2
    assert integrator.read_choice["reason"] == "as before until the next render measures"
    mi.render(scene)
    assert timed[:2] == ["face_words", "words"]
    assert integrator.read_choice["strategy"] == "words" and integrator.grid.corners is None
    assert len(json.loads((folder / planner.CACHE_FILE).read_text())) >= 2
    # the first function again: its plan from the cache, nothing measured, the same image
    timed.clear()
    integrator.set_transfer()
    assert integrator._reads.key == first_key
    assert integrator.read_choice["strategy"] == "face_words"
    assert integrator.read_choice["reason"].startswith("plan cache")
    np.testing.assert_array_equal(np.asarray(mi.render(scene)), image)
    assert timed == []


def test_the_plain_march_where_it_is_faster_the_same_image(quarter_air, planned, monkeypatch):
    fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0, "skip": 6.0, "march": 4.0})
    scene = mi.load_dict(volume_scene(quarter_air, "30,20", RESOLUTION, **SKIP_PARAMETERS))
    image = np.asarray(mi.render(scene))
    assert scene.integrator()._plan.skip is None
    assert scene.integrator()._plan.visible is not None  # the ray clip stays: it is free
    off = mi.load_dict(volume_scene(quarter_air, "30,20", RESOLUTION,
                                    empty_space_skipping=False, **SKIP_PARAMETERS))
    np.testing.assert_array_equal(np.asarray(mi.render(off)), image)


def test_skipping_outside_the_open_band_measures_nothing(volumes, planned, monkeypatch):
    """Few empty cells: no skips; most cells empty: skips; neither measured."""
    folder, _ = planned
    data = np.random.default_rng(39).integers(1, 256, (32, 32, 32)).astype(np.uint8)
    data[:, :, :20] = 0  # half the macro cells are air
    data.tofile(folder / "half_air.raw")
    half_air = load_volume(folder / "half_air.raw", dims=(32, 32, 32), dtype="uint8")
    timed = fixed_timings(monkeypatch, {"face_words": 5.0, "words": 9.0})
    for volume, skips in ((volumes["uint8"], False), (half_air, True)):
        scene = mi.load_dict(volume_scene(volume, "30,20", RESOLUTION, **SKIP_PARAMETERS))
        plan = scene.integrator()._plan
        assert plan.skip_open is None and (plan.skip is not None) == skips
        mi.render(scene)
        assert "skip" not in timed and "skipping" not in scene.integrator().read_choice
