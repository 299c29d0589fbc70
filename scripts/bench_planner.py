"""Does the read planner pick the fastest way to read the grid on this machine?

For each volume (real CTs through ``load_volume`` and generated noise), transfer and N, every
applicable read strategy (:mod:`mi_opacorr.read_strategies`) is forced in turn and full
frames are timed (512^2, lacroute, the thin ramp of bench_user_path, termination off; warm
medians of ``--repeats``, interleaved, the views summed), and the planner measures afresh
(an empty plan cache) and picks one. ``chosen_over_best`` is the chosen strategy's frame
time over the fastest one's (1: the planner picked the fastest); ``calibration_s`` what its
measurement cost, its compiling apart. The CPU is in the JSON sidecar and on every row.

Outputs: figures/bench_planner{suffix}.{csv,json}.

Usage: python scripts/bench_planner.py [--volumes foot,engine,random256,random512]
       [--transfers gray,shaded] [--oversamplings 2] [--repeats 3] [--suffix _amd]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
from bench_scale import benchmark_data
from bench_user_path import opacity_scale

from mi_opacorr import calibration, cpu, harness, planner, read_strategies
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import key_light, sensor
from mi_opacorr.volumes import write_vol

NAME = "bench_planner"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
#: Real CTs: file and raw dims (x, y, z), all 8-bit.
CTS = {"foot": ("foot/foot_256x256x256_uint8_zfplossy.raw", (256, 256, 256)),
       "engine": ("engine/engine_256x256x128_uint8_aligned.raw", (256, 256, 128)),
       "lobster": ("lobster/lobster_301x324x56_uint8_zfplossy.raw", (301, 324, 56))}
VIEWS = ("-z", "+x", "30,20")
RESOLUTION = 512


def volume_of(name: str, folder: Path):
    """A real CT from ../shared/data, or ``random<size>`` noise written as a .vol file."""
    if name in CTS:
        file, dims = CTS[name]
        return load_volume(DATA / file, dims=dims, dtype="uint8")
    size = int(name.removeprefix("random"))
    path = folder / f"{name}.vol"
    write_vol(path, benchmark_data("random", size), uint8=True)
    return load_volume(path)


def scene_for(volume, transfer: str, n: int, strategy: str):
    top = 255.0
    scene = {"type": "scene", "integrator": {
        "type": "opacorr", "volume": volume.plugin_dict(), "correction": "lacroute",
        "oversampling": n, "termination_threshold": 1.0, "read_strategy": strategy,
        "max_value": top / opacity_scale(max(volume.data.shape)), "transfer": transfer},
        "light": key_light(volume, VIEWS[-1])}
    for i, view in enumerate(VIEWS):
        scene[f"view{i}"] = sensor(volume, view, (RESOLUTION, RESOLUTION))
    return mi.load_dict(scene)


def frame(scene, i: int) -> float:
    start = time.perf_counter()
    dr.eval(mi.render(scene, sensor=i))
    dr.sync_thread()
    return 1e3 * (time.perf_counter() - start)


def strategies_for(make_scene, volume, transfer: str, n: int) -> list[str]:
    """The read strategies that apply to ``make_scene(volume, transfer, n, strategy)``'s
    grid, in the built-in order."""
    probe = make_scene(volume, transfer, n, "words").integrator()
    return [s.name for s in read_strategies.applicable(probe.grid, probe._need)]


def frame_samples(scenes: dict, repeats: int) -> dict[str, list[list[float]]]:
    """Each scene's frame times (ms) a view, in VIEWS order: ``repeats`` warm frames (the
    compiling one apart), the scenes interleaved."""
    samples = {s: [] for s in scenes}
    for i in range(len(VIEWS)):
        for s in scenes:
            frame(scenes[s], i)  # compile, apart
        view = {s: [] for s in scenes}
        for _ in range(repeats):
            for s in scenes:
                view[s].append(frame(scenes[s], i))
        for s in scenes:
            samples[s].append(view[s])
    return samples


def frame_medians(scenes: dict, repeats: int) -> dict[str, list[float]]:
    """Each scene's median frame time (ms) a view, in VIEWS order (:func:`frame_samples`)."""
    return {s: [statistics.median(v) for v in views]
            for s, views in frame_samples(scenes, repeats).items()}


def configurations(args, folder: Path):
    """``(name, volume, transfer, n)`` of every ``--volumes``, ``--transfers`` and
    ``--oversamplings`` combination (noise volumes written into ``folder``)."""
    for name in args.volumes.split(","):
        volume = volume_of(name, folder)
        for transfer in args.transfers.split(","):
            for n in map(int, args.oversamplings.split(",")):
                yield name, volume, transfer, n


def even_rows(rows: list[dict]) -> list[dict]:
    """The rows with every column any of them has (rows differ in their strategies)."""
    columns = list(dict.fromkeys(k for row in rows for k in row))
    return [{k: row.get(k, "") for k in columns} for row in rows]


def measure(name: str, volume, transfer: str, n: int, repeats: int) -> dict:
    """One configuration: every strategy's frame times, then the planner's choice."""
    strategies = strategies_for(scene_for, volume, transfer, n)
    scenes = {s: scene_for(volume, transfer, n, s) for s in strategies}
    times = frame_samples(scenes, repeats)
    del scenes
    frame_ms = {s: sum(statistics.median(v) for v in times[s]) for s in strategies}
    with harness.plan_cache_folder():  # the planner measures this configuration afresh
        scene = scene_for(volume, transfer, n, read_strategies.AUTO)
        dr.eval(mi.render(scene, sensor=0))
        choice = scene.integrator().read_choice
    best = min(frame_ms, key=frame_ms.get)
    ranked = sorted(frame_ms.values())
    # the run-to-run spread of the fastest one's frames (max / min of a view's repeats)
    spread = max(max(v) / min(v) for v in times[best])
    row = {"volume": name, "dims": "x".join(map(str, volume.data.shape[::-1])),
           "transfer": transfer, "oversampling": n, "cpu": cpu.describe()}
    row.update({f"{s}_ms": f"{frame_ms[s]:.1f}" for s in strategies})
    row.update({f"{s}_calibration_ms": f"{ms:.2f}" for s, ms in choice["timings_ms"].items()})
    row.update({"best": best, "chosen": choice["strategy"],
                "chosen_over_best": f"{frame_ms[choice['strategy']] / frame_ms[best]:.3f}",
                "second_over_best": f"{ranked[1] / ranked[0]:.3f}" if len(ranked) > 1 else "",
                "best_repeat_spread": f"{spread:.3f}",
                "default": strategies[0],
                "default_over_best": f"{frame_ms[strategies[0]] / frame_ms[best]:.3f}",
                "calibration_s": choice["calibration_s"],
                "calibration_compile_s": f"{choice['compile_ms'] / 1e3:.2f}"})
    print(row, flush=True)
    return row


def configure(parser) -> None:
    parser.add_argument("--volumes", default="foot,engine,lobster,random256,random512")
    parser.add_argument("--transfers", default="gray,shaded")
    parser.add_argument("--oversamplings", default="2")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    with tempfile.TemporaryDirectory() as folder:
        rows = [measure(*configuration, args.repeats)
                for configuration in configurations(args, Path(folder))]
    run.finish(even_rows(rows), suffix=args.suffix, planner_min_voxels=planner.PLANNER_MIN_VOXELS,
               views=list(VIEWS), calibration_tiles=calibration.CALIBRATION_TILES,
               resolution=RESOLUTION)


if __name__ == "__main__":
    main()
