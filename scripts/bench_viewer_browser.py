"""What a user waits for in ``mi-opacorr view``, measured in a real browser.

Debian's chromium (headless, driven by Playwright) on the page of the foot CT (256^3 8-bit,
through ``load_volume``), the viewer's 512^2 full frame, lacroute N = 2, the ``window``
preset, gray and shaded, on this machine's cores (the server, the browser and this script
share them):

- **cold start**: ``mi-opacorr view FOOT --no-browser --port 0`` started as a process, its
  printed URL opened, until the first full frame is shown; with an empty Dr.Jit kernel
  cache (a new user) and with the cache that run filled (every later start);
- **drag**: ``--drags`` orbit steps of 6 pixels (mouse down, then one move at a time, each
  after the previous step's frame is shown): the mouse event to the coarse frame shown,
  p50 / p95 (the page's own clock: the event's timestamp, the image's load);
- **release**: the mouse up to the full frame shown;
- **transfer function**: a click in the editor (a new opacity point), a window/level drag
  step (Alt-drag) and a preset chosen, each to the full frame shown, with the kernels
  Dr.Jit compiled for it (its kernel history: launches that missed the cache; 0: the
  change reused the compiled kernel);
- **memory**: the server's resident memory (this process: the server runs in a thread of
  it; the browser is a process of its own) before and after ``--drags`` more drags.

Outputs: figures/bench_viewer_browser{suffix}.{csv,json}.

Usage: python scripts/bench_viewer_browser.py [--drags 200] [--suffix _zen3]
"""

from __future__ import annotations

import contextlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import drjit as dr

from mi_opacorr import cpu, harness
from mi_opacorr.datasets import DATASETS, data_dir
from mi_opacorr.volume_io import load_volume

NAME = "bench_viewer_browser"
DATASET = "foot"
#: The goal: a coarse frame within this many ms of the mouse event, p95, at 256^3.
COARSE_P95_GOAL_MS = 100.0
DRAG_STEP_PX = 6
#: The page's own clock: the mouse events' timestamps and every frame's arrival and display.
PAGE_CLOCK = """
window.__bench = {events: [], frames: [], shown: []};
window.addEventListener("mousemove", (e) => __bench.events.push(e.timeStamp), true);
window.addEventListener("mouseup", (e) => __bench.events.push(e.timeStamp), true);
window.addEventListener("change", (e) => __bench.events.push(e.timeStamp), true);
const PageSocket = window.WebSocket;
window.WebSocket = function (...args) {
  const socket = new PageSocket(...args);
  socket.addEventListener("message", (e) => {
    if (typeof e.data === "string") {
      const m = JSON.parse(e.data);
      if (m.type === "frame") {
        __bench.frames.push({t: performance.now(), coarse: m.coarse, ms: m.ms});
      }
    }
  });
  return socket;
};
document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("frame").addEventListener(
    "load", () => __bench.shown.push(performance.now()));
});
"""


def rss_mib() -> float:
    """This process's resident memory now (MiB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def launch(playwright):
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("bench_viewer_browser: Debian's chromium is not installed; run "
                         "scripts/setup.sh (it installs chromium and chromium-driver)")
    return playwright.chromium.launch(executable_path=chromium, headless=True,
                                      args=["--no-sandbox"])


def new_page(browser):
    # bypass_csp: the page's policy forbids evaluating strings, which reading its clock needs
    page = browser.new_context(bypass_csp=True, viewport={"width": 1000, "height": 700})
    page = page.new_page()
    page.add_init_script(PAGE_CLOCK)
    return page


def wait_shown(page, frames: int, shown: int, coarse: bool | None, timeout_s: float = 120.0):
    """Block until a frame after the ``frames``-th (of kind ``coarse``) has arrived and an
    image after the ``shown``-th is displayed: the ms from the last event to that display and
    the server's render time of that frame."""
    kind = "" if coarse is None else f" && __bench.frames.slice({frames}).some(" \
        f"(f) => f.coarse === {str(coarse).lower()})"
    page.wait_for_function(f"__bench.frames.length > {frames}{kind} && "
                           f"__bench.shown.length > {shown}", timeout=1e3 * timeout_s)
    # the image shown once the wanted frame has arrived
    return page.evaluate(f"""(() => {{
        const f = __bench.frames.slice({frames}).find(
            (f) => {str(coarse is None).lower()} || f.coarse === {str(coarse).lower()});
        const shown = __bench.shown.slice({shown}).find((t) => t >= f.t - 50) ??
            __bench.shown[__bench.shown.length - 1];
        return [shown - __bench.events[__bench.events.length - 1], f.ms];
    }})()""")


def marks(page) -> tuple[int, int]:
    return page.evaluate("[__bench.frames.length, __bench.shown.length]")


def cold_start(volume_path, entry, cache_dir: str, browser) -> float:
    """ms from starting ``mi-opacorr view`` to its first full frame shown in the page."""
    env = {**os.environ, "DRJIT_CACHE_DIR": cache_dir}
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-m", "mi_opacorr", "view", str(volume_path), "--no-browser",
         "--port", "0", "--dims", ",".join(map(str, entry.dims)), "--dtype", entry.dtype],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        url = process.stdout.readline().split()[-1]
        page = new_page(browser)
        page.goto(url)
        page.wait_for_function("__bench.frames.some((f) => !f.coarse) && "
                               "__bench.shown.length > 0", timeout=600e3)
        elapsed = time.perf_counter() - start
        page.context.close()
        return 1e3 * elapsed
    finally:
        process.terminate()
        process.wait(30)


@contextlib.contextmanager
def serving(volume, path):
    from mi_opacorr.viewer.server import Viewer
    viewer = Viewer(volume, str(path), port=0)
    started = threading.Event()
    thread = threading.Thread(target=viewer.run, kwargs={"on_ready": lambda v: started.set()},
                              daemon=True)
    thread.start()
    try:
        if not (started.wait(60) and viewer.ready.wait(120)):
            raise SystemExit("bench_viewer_browser: the viewer did not start")
        yield viewer
    finally:
        viewer.stop()
        thread.join(10)


def compiled_kernels() -> int:
    """Kernels compiled since the last call (Dr.Jit's kernel history, read and cleared)."""
    return sum(1 for k in dr.kernel_history() if "cache_hit" in k and not k["cache_hit"])


def drags(page, count: int) -> list[float]:
    """``count`` orbit steps, each after the previous frame is shown: event to coarse frame
    shown, ms."""
    box = page.locator("#frame").bounding_box()
    x, y = box["x"] + 100, box["y"] + 200
    page.mouse.move(x, y)
    page.mouse.down()
    latencies = []
    for i in range(count):
        frames, shown = marks(page)
        step = DRAG_STEP_PX if (i // 40) % 2 == 0 else -DRAG_STEP_PX  # to and fro
        x += step
        page.mouse.move(x, y)
        latencies.append(wait_shown(page, frames, shown, coarse=True))
    return latencies


def release(page) -> float:
    frames, shown = marks(page)
    page.mouse.up()
    return wait_shown(page, frames, shown, coarse=False)


def transfer_steps(page) -> list[tuple[str, float, int]]:
    """A click in the editor, an Alt-drag step, a preset: (step, ms to the full frame shown,
    kernels compiled)."""
    out = []
    tf = page.locator("#tf").bounding_box()
    frames, shown = marks(page)
    compiled_kernels()
    page.locator("#tf").click(position={"x": 200, "y": 40})
    out.append(("new opacity point", wait_shown(page, frames, shown, False), compiled_kernels()))
    frames, shown = marks(page)
    page.keyboard.down("Alt")
    page.mouse.move(tf["x"] + 160, tf["y"] + 60)
    page.mouse.down()
    page.mouse.move(tf["x"] + 175, tf["y"] + 55)
    page.mouse.up()
    page.keyboard.up("Alt")
    out.append(("window/level drag", wait_shown(page, frames, shown, False), compiled_kernels()))
    frames, shown = marks(page)
    page.select_option("#preset", "bone")
    out.append(("preset bone", wait_shown(page, frames, shown, False), compiled_kernels()))
    return out


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def timing_row(row: dict, step: str, measured: list, **extra) -> dict:
    """A row of ``measured`` (event to frame shown, render) pairs: p50 and p95 of each."""
    shown, render = [m[0] for m in measured], [m[1] for m in measured]
    return {**row, "step": step, "events": len(measured),
            "p50_ms": f"{statistics.median(shown):.1f}",
            "p95_ms": f"{percentile(shown, 0.95):.1f}",
            "render_p50_ms": f"{statistics.median(render):.1f}", **extra}


def session(page, viewer, transfer: str, count: int) -> list[dict]:
    """One transfer's rows: drags, release, the transfer-function steps, memory."""
    page.goto(viewer.url)
    page.wait_for_function("__bench.shown.length > 0", timeout=600e3)
    frames, shown = marks(page)
    page.select_option("#preset", "window")
    if transfer == "shaded":
        wait_shown(page, frames, shown, False)
        frames, shown = marks(page)
        page.select_option("#transfer", "shaded")
    wait_shown(page, frames, shown, False)
    drags(page, 5)  # the coarse kernel traced and compiled
    release(page)
    compiled_kernels()
    row = {"transfer": transfer, "cpu": cpu.describe()}
    rows = [timing_row(row, "drag: event to coarse frame", drags(page, count),
                       kernels_compiled=compiled_kernels()),
            timing_row(row, "release to full frame", [release(page)])]
    for step, measured, compiled in transfer_steps(page):
        rows.append(timing_row(row, step, [measured], kernels_compiled=compiled))
    before = rss_mib()
    drags(page, count)
    release(page)
    rows.append({**row, "step": f"memory over {count} drags", "events": count,
                 "rss_before_mib": f"{before:.0f}", "rss_after_mib": f"{rss_mib():.0f}"})
    return rows


def configure(parser) -> None:
    parser.add_argument("--drags", type=int, default=200)
    parser.add_argument("--suffix", default="")
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    from playwright.sync_api import sync_playwright
    entry = DATASETS[DATASET]
    path = data_dir(run.args.data_dir) / entry.path
    volume = load_volume(path, dims=entry.dims, dtype=entry.dtype)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    rows = []
    with sync_playwright() as playwright:
        browser = launch(playwright)
        with tempfile.TemporaryDirectory() as cache:
            for cache_state in ("empty kernel cache", "warm kernel cache"):
                ms = cold_start(path, entry, cache, browser)
                rows.append({"transfer": "gray", "step": f"start to first frame, {cache_state}",
                             "events": 1, "p50_ms": f"{ms:.0f}", "p95_ms": "",
                             "render_p50_ms": "", "kernels_compiled": "",
                             "rss_before_mib": "", "rss_after_mib": "", "cpu": cpu.describe()})
                print(rows[-1], flush=True)
        with serving(volume, path) as viewer:
            for transfer in ("gray", "shaded"):
                page = new_page(browser)
                rows += session(page, viewer, transfer, run.args.drags)
                page.context.close()
                print(rows[-6:], flush=True)
        browser.close()
    run.finish(rows, suffix=run.args.suffix, volume=f"{DATASET} 256x256x256 uint8",
               resolution=512, oversampling=2, correction="lacroute",
               goals={"coarse_p95_ms": COARSE_P95_GOAL_MS})


if __name__ == "__main__":
    main()
