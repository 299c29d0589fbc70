r"""Sort-last rendering on Ray: one image of a volume no process holds whole, equal to the
single-process render.

The grid is cut along z into K slabs of whole 8-voxel brick layers. Each Ray actor reads
only its slab and an apron (the layers its samples, their trilinear corners and gradients
reach) straight from the file, keeps it packed across frames, and renders, for every lane of
the camera wavefront, the unit
steps whose unit sample lies in its slab (a voxel's N samples stay together, so the
per-voxel corrections see the same voxel): its share ``(L_b, T_b)``. Every sample sits where
the whole grid's render puts it (the ray is clipped to the whole box), neighbouring slabs
split each ray's steps with the same arithmetic, and the driver composites the shares front
to back per lane, ``L = L_1 + T_1 (L_2 + T_2 (...))``, in the order the ray crosses the
slabs, then splats them into the film as ``mi.render`` does.

Early termination: a first pass without it gives each slab's ``T_b``; a second renders each
slab behind the product of the ``T_b`` in front of it and stops where the whole render stops
(what can differ: a lane whose transmittance lies within float rounding of the threshold).
Values the whole grid decides (``max_value``, a preset's window from the histogram) come
from a statistics pass over the slabs. What moves per frame: K images of ``(L, T)``, never
voxels. A dead actor is restarted (it rereads its slab) and its call retried by Ray
(:data:`RETRIES`); a failed slab names its file.
"""

from __future__ import annotations

import copy
import ctypes
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from . import scene_volume, storage, surfaces, transfer, wavefront
from .parameters import DEFAULT_TERMINATION_THRESHOLD, SCENE_LIGHTS
from .registration import set_variant
from .shading import DEFAULT_GRADIENT_STEP
from .slab_files import open_slabs
from .volume_io import Volume, VolumeError
from .volume_scenes import DEFAULT_RESOLUTION, DEFAULT_VIEW, sensor, volume_scene

#: Slab faces lie on brick layers: a slab's words and macro cells are then the whole grid's.
LAYER = storage.BRICK

#: Apron layers beyond a sample's reach: the trilinear +1 corner and the central difference
#: of the ``grid`` gradient scheme's corners.
APRON_MARGIN = 2

#: Ray's actor restarts and call retries: a worker that dies mid-frame is restarted and its
#: share rendered again (deterministic: the same share).
RETRIES = 3


#: Fault injection for the retry test: a file path; the first slab task that finds it
#: absent creates it and exits at once, as a worker dying mid-frame (Ray reruns the task).
FAULT_ENV = "MI_OPACORR_BRICK_FAULT"


class BrickError(VolumeError):
    """A bricked render that cannot be done as asked: one line, the file or flag, the fix."""


@dataclass(frozen=True)
class Source:
    """A volume file and the :func:`~mi_opacorr.load_volume` options that read it."""

    path: str
    options: dict = field(default_factory=dict)  # format, dims, dtype, spacing, byte_order
    to_world: tuple | None = None  # a scene's placement (4 rows), else the file's

    def header(self) -> Volume:
        """The volume's dims, type and placement (its data not read:
        :func:`mi_opacorr.slab_files.open_slabs`)."""
        volume = open_slabs(self.path, self.options).header()
        return volume if self.to_world is None else volume.placed_by(np.array(self.to_world))

    def slab(self, first: int, last: int) -> np.ndarray:
        """Layers ``first:last`` of the file, and nothing else of it: mapped where the data
        are uncompressed, streamed where compressed, pages of a TIFF stack."""
        return open_slabs(self.path, self.options).read(first, last)

    def layers(self, first: int, last: int):
        """Layers ``first:last`` to be read in parts, in order
        (:meth:`mi_opacorr.slab_files.SlabFile.layers`): packing them holds one part."""
        return open_slabs(self.path, self.options).layers(first, last)


@dataclass(frozen=True)
class Slab:
    """Layers ``[z0, z1)`` owned, ``[za, zb)`` read (the apron included)."""

    z0: int
    z1: int
    za: int
    zb: int

    def faces(self, depth: int) -> tuple:
        """Whole-grid z of the owned faces (voxel i spans [i - 1/2, i + 1/2)); None at the
        grid's ends, so the first and last slabs own what lies beyond."""
        return (None if self.z0 == 0 else self.z0 - 0.5,
                None if self.z1 == depth else self.z1 - 0.5)


def plan_slabs(depth: int, count: int, apron: int) -> list[Slab]:
    """``count`` slabs of about equal depth, faces on brick layers, with ``apron`` layers."""
    layers = -(-depth // LAYER)
    if not 1 <= count <= layers:
        raise BrickError(f"--bricks {count}: a grid {depth} voxels deep splits into 1 to "
                         f"{layers} slabs of whole {LAYER}-voxel layers")
    cuts = [min(depth, LAYER * round(i * layers / count)) for i in range(count + 1)]
    return [Slab(z0, z1, max(0, z0 - apron), min(depth, z1 + apron))
            for z0, z1 in zip(cuts, cuts[1:], strict=False)]


def apron_layers(volume: Volume, parameters: dict) -> int:
    """Layers a slab reads beyond its faces, rounded up to brick layers: one unit step's
    reach along z (any direction), the gradient step and :data:`APRON_MARGIN`."""
    unit_step = float(parameters.get("unit_step") or min(volume.spacing))
    per_world = np.linalg.norm(np.linalg.inv(volume.index_to_world())[2, :3])
    step = float(parameters.get("gradient_step", DEFAULT_GRADIENT_STEP))
    reach = math.ceil(unit_step * per_world + step) + APRON_MARGIN
    return LAYER * -(-reach // LAYER)


# --------------------------------------------------------------------------- the actors

#: A slab worker's ``lookup_memory`` unless the render sets one: no lookup tables, whose
#: 4 bytes a voxel would take a worker past its memory target of 1.2 x its slab (the
#: tables' reads are lossless: the image is the same; bench_slab_files).
SLAB_LOOKUP_MEMORY_GIB = 0.0


class SlabRenderer:
    """One slab, resident in a Ray actor across frames: its packed words (read once from
    the file, with the apron) and its share of every lane of a frame."""

    def __init__(self, variant: str, source: Source, slab: Slab) -> None:
        set_variant(variant)  # the actor's own process
        self.source, self.slab = source, slab
        self.volume = source.header()
        self.depth = self.volume.dims[2]
        self.grid = {**storage.plugin_properties(source.layers(slab.za, slab.zb),
                                                 self.volume.to_world()),
                     "z_origin": slab.za, "nz_total": self.depth}
        return_freed_heap()  # the parts read, decompressed and packed

    def statistics(self, histogram: bool) -> tuple:
        """``(max, values, counts)`` of the layers the slab owns (values/counts if asked):
        from its packed bricks (the owned layers are whole brick rows), else read again."""
        if self.grid["bricked"]:
            values, counts = self._brick_histogram()
            return_freed_heap()  # the counting's parts
            top = float(values[-1]) if len(values) else 0.0
            return (top, values, counts) if histogram else (top, None, None)
        data = storage.slab(self.source.slab(self.slab.z0, self.slab.z1), 0,
                            self.slab.z1 - self.slab.z0)
        if not histogram:
            return float(data.max()), None, None
        values, counts = np.unique(data, return_counts=True)
        return float(data.max()), values, counts

    def _brick_histogram(self) -> tuple[np.ndarray, np.ndarray]:
        """The owned layers' distinct values and counts, from the packed bricks."""
        layout = storage.Layout(self.grid["bits"], self.grid["offset"])
        lanes = np.asarray(self.grid["words"]).view(layout.lane_type)
        first, last = self.slab.z0 - self.slab.za, self.slab.z1 - self.slab.za
        if first % storage.BRICK or (last % storage.BRICK and self.slab.z1 != self.depth):
            raise AssertionError(f"slab {self.slab} owns no whole brick rows")
        resolution = (self.grid["nx"], self.grid["ny"], self.grid["nz"])
        counts = storage.brick_histogram(lanes, layout, resolution, range(
            first // storage.BRICK, -(-last // storage.BRICK)))
        present = np.flatnonzero(counts)
        return present + layout.offset, counts[present]

    def render(self, camera: tuple, parameters: dict, seed: int, spp: int,
               front: np.ndarray | None, rays: tuple | None = None) -> tuple:
        """The slab's share of every lane: ``(L[3, lanes], T[lanes])``, float32. ``rays``:
        the lanes' ``(origins[3, n], directions[3, n], t_cut[n])`` of a scene around the
        volume (the march stops at each ray's first surface), else the camera's own rays."""
        marker = os.environ.get(FAULT_ENV)
        if marker and not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(1)
        parameters = {"lookup_memory": SLAB_LOOKUP_MEMORY_GIB, **parameters}
        scene = mi.load_dict(volume_scene(self.volume, *camera, grid=self.grid,
                                          **parameters))
        integrator = scene.integrator()
        with dr.suspend_grad():
            if rays is None:
                sampler, _, ray, _, _ = wavefront.camera_rays(
                    scene, scene.sensors()[0], seed, spp, integrator.aov_names())
                t_cut = None
            else:
                origins, directions, cuts = rays
                ray = mi.Ray3f(mi.Point3f(*origins), mi.Vector3f(*directions))
                t_cut, sampler = mi.Float(cuts), None  # no jitter inside a scene
            L, T = slab_share(integrator, scene, sampler, ray, self.slab.faces(self.depth),
                              None if front is None else mi.Float(front), t_cut)
            dr.eval(L, T)
        return np.asarray(L, np.float32).reshape(3, -1), np.asarray(T, np.float32).ravel()

    def peak_rss(self) -> int:
        """The actor process's peak resident memory in bytes (Linux ``VmHWM``)."""
        with open("/proc/self/status") as f:
            line = next(row for row in f if row.startswith("VmHWM:"))
        return int(line.split()[1]) * 1024


#: The volume of :func:`worker_baseline_rss`: every plugin and kernel path loaded, no data.
BASELINE_SIZE = 8


class _BaselineWorker(SlabRenderer):
    """A slab actor without a slab, that has rendered a BASELINE_SIZE^3 volume."""

    def __init__(self, variant: str, view: str) -> None:
        from .volume_io import Volume
        set_variant(variant)
        tiny = Volume(np.full((BASELINE_SIZE,) * 3, 100, np.uint8))
        mi.render(mi.load_dict(volume_scene(tiny, view, (BASELINE_SIZE,) * 2,
                                            termination_threshold=1.0)))


def worker_baseline_rss(ray, view: str = DEFAULT_VIEW) -> int:
    """Peak RSS in bytes of a slab actor that has rendered a BASELINE_SIZE^3 volume at as
    many pixels: what every worker holds whatever its slab (Python, Ray's worker, Mitsuba
    and the plugins a render loads, Dr.Jit, LLVM). A worker's memory is this, about 1.2 x
    its slab (bench_slab_files, bench_bricks) and its share of a frame."""
    actor = ray.remote(_BaselineWorker).remote(mi.variant(), view)
    try:
        return ray.get(actor.peak_rss.remote())
    finally:
        ray.kill(actor)


def return_freed_heap() -> None:
    """Give the heap's freed pages back to the system (glibc's ``malloc_trim``): the parts a
    slab is read, decompressed and packed in are freed, but glibc keeps their pages in the
    process for reuse, where they count towards its resident memory (a no-op without glibc)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


# --------------------------------------------------------------------------- the driver


class BrickedRenderer:
    """A volume file as ``bricks`` slab actors on Ray (a local Ray is started when none is
    running and no ``ray_address`` is given), rendering frames of any camera. The
    integrator's ``parameters`` are fixed (as for :func:`~mi_opacorr.volume_scene`); what
    the whole grid decides is resolved once, from the slabs."""

    def __init__(self, path, bricks: int, *, load_options=None, to_world=None,
                 ray_address: str | None = None, **parameters) -> None:
        if mi.variant() is None or mi.variant().startswith("scalar"):
            raise BrickError(f"--bricks needs a JIT variant (llvm_ad_rgb, cuda_ad_rgb), not "
                             f"{mi.variant()}")
        placement = None if to_world is None else tuple(map(tuple, np.asarray(to_world)))
        self.source = Source(str(path), dict(load_options or {}), placement)
        self.volume = self.source.header()
        self.slabs = plan_slabs(self.volume.dims[2], bricks,
                                apron_layers(self.volume, parameters))
        self.ray = _ray(ray_address)  # once the request is known to be sound
        actor = self.ray.remote(max_restarts=RETRIES, max_task_retries=RETRIES)(SlabRenderer)
        variant = mi.variant()
        self.actors = [actor.remote(variant, self.source, s) for s in self.slabs]
        self.parameters = self._whole_grid_values(parameters)

    def __enter__(self) -> BrickedRenderer:
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        self.actors = []

    def peak_rss(self) -> list[int]:
        """Each slab actor's peak resident memory in bytes."""
        return self._gather([a.peak_rss.remote() for a in self.actors])

    def render(self, view: str = DEFAULT_VIEW, resolution=DEFAULT_RESOLUTION,
               fov: float | None = None, spp: int = 1, seed: int = 0,
               timings: dict | None = None) -> np.ndarray:
        """The image ``(H, W, 4)`` (R, G, B, opacity) of one frame. ``timings``, if given,
        receives the seconds of the slabs' shares and of the driver's compositing and
        splat."""
        timings = {} if timings is None else timings
        camera = (view, tuple(resolution), fov)
        scene = mi.load_dict({"type": "scene", "sensor": sensor(self.volume, *camera)})
        film_sensor = scene.sensors()[0]
        with dr.suspend_grad():
            _, spp, rays, weight, pos = wavefront.camera_rays(scene, film_sensor, seed, spp,
                                                              ["opacity"])
        L, T = self._shares(camera, seed, spp, rays, dr.width(pos), timings)
        clock = time.perf_counter()
        film = film_sensor.film()
        block = wavefront.splat(film, pos, mi.Spectrum(*(mi.Float(c) for c in L)) * weight,
                                [mi.Float(1.0 - T)], rays.wavelengths, spp)
        image = np.asarray(wavefront.develop(film, block), np.float32)
        timings["composite_s"] += time.perf_counter() - clock
        return image

    def render_in(self, scene: mi.Scene, spp: int = 0, seed: int = 0) -> np.ndarray:
        """The image ``(H, W, 4)`` of the volume inside ``scene`` (its sensor, shapes and
        emitters; its integrator renders everything that is not the volume), as ``opacorr``
        with ``scene_light = composite`` renders it: the slabs march each ray in front of its
        first surface and the scene's radiance comes behind the volume's transmittance,
        ``L = L_volume + T L_scene``, opacity ``1 - T + T coverage``. Gray transfer
        functions without jitter (the slabs do not see the scene's lights or its sampler)."""
        parameters = self.parameters
        if parameters.get("transfer", "gray") != "gray" or parameters.get("jitter"):
            raise BrickError("a bricked volume inside a scene renders gray transfer functions "
                             "without jitter (its slabs see neither the scene's lights nor "
                             "its sampler)")
        film_sensor = scene.sensors()[0]
        with dr.suspend_grad():
            sampler, spp, rays, weight, pos = wavefront.camera_rays(scene, film_sensor, seed,
                                                                    spp, ["opacity"])
            t_cut = surfaces.first_surface(scene, rays, mi.Bool(True))
            t_cut = dr.full(mi.Float, dr.inf, dr.width(pos)) if t_cut is None else t_cut
            arrays = self.ray.put((np.array(rays.o, np.float32), np.array(rays.d, np.float32),
                                   np.array(t_cut, np.float32)))
        timings = {}
        L, T = self._shares((DEFAULT_VIEW, (8, 8), None), seed, spp, rays, dr.width(pos),
                            timings, arrays)
        with dr.suspend_grad():
            L_scene, coverage, _ = surfaces.nested_sample(scene.integrator(), scene, sampler,
                                                          rays, None, mi.Bool(True))
            T_lanes = mi.Float(T)
            L_total = mi.Spectrum(*(mi.Float(c) for c in L)) + T_lanes * L_scene
            film = film_sensor.film()
            block = wavefront.splat(film, pos, L_total * weight,
                                    [(1.0 - T_lanes) + T_lanes * coverage], rays.wavelengths,
                                    spp)
            return np.asarray(wavefront.develop(film, block), np.float32)

    def _shares(self, camera: tuple, seed: int, spp: int, rays, lanes: int, timings: dict,
                scene_rays=None) -> tuple:
        """The slabs' shares of every lane composited front to back: ``(L[3], T)``."""
        parameters = self.parameters
        threshold = float(parameters.get("termination_threshold",
                                         DEFAULT_TERMINATION_THRESHOLD))
        order = _slab_order(self.volume, rays, lanes, len(self.slabs))

        def shares(params, fronts=None):
            return self._gather([a.render.remote(camera, params, seed, spp,
                                                 None if fronts is None else fronts[b],
                                                 scene_rays)
                                 for b, a in enumerate(self.actors)])

        clock = time.perf_counter()
        if threshold >= 1.0:
            parts = shares(parameters)
            timings["shares_s"] = time.perf_counter() - clock
            L, T = composite(parts, order)
        else:  # termination: the transmittance in front of each slab first
            first = shares({**parameters, "termination_threshold": 1.0})
            fronts = front_transmittances([t for _, t in first], order)
            parts = shares(parameters, fronts)
            timings["shares_s"] = time.perf_counter() - clock
            L, T = stopped_composite(parts, fronts, order, threshold)
        timings["composite_s"] = time.perf_counter() - clock - timings["shares_s"]
        return L, T

    def _whole_grid_values(self, parameters: dict) -> dict:
        """The parameters with what the whole grid decides made explicit: the default
        ``max_value`` (the data maximum) and a preset's window (the histogram)."""
        window = (parameters.get("window_low"), parameters.get("window_high"))
        preset = str(parameters.get("transfer_function", ""))
        histogram = transfer.needs_histogram(preset, window)
        if "max_value" in parameters and not histogram:
            return dict(parameters)
        stats = self._gather([a.statistics.remote(histogram) for a in self.actors])
        out = dict(parameters)
        if "max_value" not in out:
            top = max(m for m, _, _ in stats)
            out["max_value"] = top if top > 0.0 else 1.0
        if histogram:
            values, inverse = np.unique(np.concatenate([v for _, v, _ in stats]),
                                        return_inverse=True)
            counts = np.bincount(inverse, np.concatenate([c for _, _, c in stats]))
            low, high = transfer.window_defaults(values, counts)
            out.setdefault("window_low", low)
            out.setdefault("window_high", high)
        return out

    def _gather(self, refs: list) -> list:
        try:
            return self.ray.get(refs)
        except (self.ray.exceptions.RayTaskError, self.ray.exceptions.RayActorError) as e:
            cause = e.cause if isinstance(getattr(e, "cause", None), Exception) else e
            first = str(cause).strip().splitlines()[-1] if str(cause).strip() else repr(cause)
            raise BrickError(f"{self.source.path}: a slab failed: {first}") from None


def render_bricked(path, bricks: int, *, view: str = DEFAULT_VIEW,
                   resolution=DEFAULT_RESOLUTION, fov: float | None = None, spp: int = 1,
                   seed: int = 0, ray_address: str | None = None, load_options=None,
                   **parameters) -> np.ndarray:
    """The image ``(H, W, 4)`` (R, G, B, opacity) of ``mi-opacorr render VOLUME`` rendered
    as ``bricks`` slabs on Ray: one frame of a :class:`BrickedRenderer`."""
    with BrickedRenderer(path, bricks, load_options=load_options, ray_address=ray_address,
                         **parameters) as renderer:
        return renderer.render(view, resolution, fov, spp, seed)


def render_scene_bricked(scene_path, bricks: int, overrides: dict, *, spp: int = 0,
                         seed: int = 0, ray_address: str | None = None) -> np.ndarray:
    """The image ``(H, W, 4)`` of the scene file at ``scene_path`` (``overrides`` of its
    declared parameters) with its volume rendered as ``bricks`` slabs on Ray: the slabs read
    the file its ``opacorr_grid`` names, placed as there, and composite in front of each
    ray's first surface (:meth:`BrickedRenderer.render_in`; ``scene_light = composite``)."""
    found = scene_volume.split(scene_path, overrides)
    scene = found.scene_without_volume()
    light = found.parameters.get("scene_light", SCENE_LIGHTS[0])
    if surfaces.needs_surfaces(scene) and light != "composite":
        raise BrickError(f"{Path(scene_path).name}: a bricked volume is composited in front of "
                         f"the scene's surfaces (no shadows or reflections of it), but opacorr's "
                         f"scene_light is {light!r}: set scene_light = composite in the scene "
                         f"(or -D scene_light=composite where it is a <default>)")
    with BrickedRenderer(found.path, bricks, load_options=found.options,
                         to_world=found.to_world, ray_address=ray_address,
                         **found.parameters) as renderer:
        return renderer.render_in(scene, spp, seed)


def pick(per_slab: list, slab: np.ndarray) -> np.ndarray:
    """Each lane's value from the slab ``slab[lane]`` (``per_slab[b]``: ``[..., lanes]``)."""
    stack = np.stack(per_slab)
    return stack[slab, ..., np.arange(slab.size)].T


def composite(shares: list, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Front to back per lane: ``L = sum_b (prod_{c before b} T_c) L_b``, ``T = prod T_b``,
    the slabs taken in each lane's ``order[:, lane]``."""
    lanes = order.shape[1]
    L, T = np.zeros((3, lanes), np.float32), np.ones(lanes, np.float32)
    for slab in order:
        L += T * pick([s[0] for s in shares], slab)
        T *= pick([s[1] for s in shares], slab)
    return L, T


def front_transmittances(transmittances: list, order: np.ndarray) -> list[np.ndarray]:
    """Per slab, each lane's transmittance through the slabs in front of it."""
    fronts = [np.ones_like(transmittances[0]) for _ in transmittances]
    T = np.ones_like(transmittances[0])
    for slab in order:
        for b in range(len(fronts)):
            fronts[b] = np.where(slab == b, T, fronts[b])
        T = T * pick(transmittances, slab)
    return fronts


def stopped_composite(shares: list, fronts: list, order: np.ndarray, threshold: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The second pass's shares, marched behind their fronts (their L already carries it):
    L sums them, T is that of the last slab the lane reached before it stopped."""
    L = np.sum([s[0] for s in shares], axis=0, dtype=np.float32)
    T = np.ones_like(fronts[0])
    alive = np.float32(1.0 - threshold)  # the kernel's float32 constant
    for slab in order:
        reached = pick(fronts, slab) > alive
        T = np.where(reached, pick([s[1] for s in shares], slab), T)
    return L, T


def _slab_order(volume: Volume, ray, lanes: int, count: int) -> np.ndarray:
    """``order[rank, lane]``: the slabs in the order each lane's ray crosses them (by the
    sign of its direction's z in grid coordinates; parallel rays lie in one slab)."""
    row = np.linalg.inv(volume.index_to_world())[2, :3]
    d = np.asarray(ray.d, np.float64)
    d = np.broadcast_to(d.reshape(3, -1), (3, lanes))
    rising = (row @ d) >= 0.0
    up = np.arange(count)[:, None]
    return np.where(rising[None], up, count - 1 - up)


def _ray(address: str | None):
    try:
        import ray
    except ImportError:
        raise BrickError("--bricks needs Ray: pip install 'ray[default]' (or pip install -e "
                         ".[distributed])") from None
    if not ray.is_initialized():
        if address in (None, "auto", "local"):  # a local cluster starts from this thread
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.ERROR)
        else:
            _probe(address)
            _init_within(ray, address)
    return ray


#: Seconds to wait for a cluster's address to answer, and for Ray to join it.
PROBE_TIMEOUT_S = 5.0
JOIN_TIMEOUT_S = 25.0


def _host_port(address: str) -> tuple[str, int]:
    text = address.split("://", 1)[-1]
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise BrickError(f"--ray-address {address!r}: expected HOST:PORT (a Ray head's GCS "
                         f"address, e.g. 10.0.0.5:6379) or ray://HOST:PORT")
    return host or "127.0.0.1", int(port)


def _probe(address: str) -> None:
    """An address where nothing listens is one line at once, not minutes of Ray's retries."""
    import socket
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S):
            pass
    except OSError as e:
        raise BrickError(f"--ray-address {address}: nothing answers there ({e.strerror or e}); "
                         f"start a head there (ray start --head --port {port}) or leave "
                         f"--ray-address out for a local cluster") from None


def _init_within(ray, address: str | None) -> None:
    """``ray.init`` that gives up after :data:`JOIN_TIMEOUT_S` (an address that answers but
    is no Ray head), quietly (no Ray log lines on the terminal)."""
    outcome = {}

    def join():
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.ERROR)
        except Exception as e:  # reported below, in the caller's thread
            outcome["error"] = e

    thread = threading.Thread(target=join, daemon=True)
    thread.start()
    thread.join(JOIN_TIMEOUT_S)
    if thread.is_alive():
        raise BrickError(f"--ray-address {address}: no Ray cluster joined within "
                         f"{JOIN_TIMEOUT_S:.0f} s (is it a Ray head's GCS port?)")
    if "error" in outcome:
        first = str(outcome["error"]).strip().splitlines()[0] if str(outcome["error"]) else \
            type(outcome["error"]).__name__
        raise BrickError(f"--ray-address {address}: Ray could not join it: {first}")


def slab_share(integrator, scene: mi.Scene, sampler: mi.Sampler, ray: mi.Ray3f, owned: tuple,
               front=None, t_cut=None) -> tuple[mi.Spectrum, mi.Float]:
    """One slab's share of each ray: ``(L, T)`` of the unit steps whose unit sample lies
    between the whole-grid z faces ``owned`` (``None``: unbounded), marched by the slab's
    ``opacorr`` behind the per-lane transmittance ``front`` (None: 1), with every sample where
    the whole grid's render puts it, in front of ``t_cut`` (each ray's first surface; None:
    the volume alone)."""
    plan = copy.copy(integrator._plan)  # the slab's ownership is a trace-time choice
    plan.owned, plan.front = owned, front
    L, T = integrator._march(plan, scene, sampler, ray, mi.Bool(True), t_cut)
    return mi.Spectrum(L), T
