"""``mi-opacorr view`` (mi_opacorr.viewer): the page's messages validated, frames that reuse
their kernel when the camera or the transfer function change and equal the plain render,
the server's token, origin and error replies, the page in a real browser, the CLI's errors."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import threading
import urllib.error
import urllib.request

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from mi_opacorr import volume_scenes
from mi_opacorr.viewer import state as S
from mi_opacorr.volume_io import load_volume

#: The dynamic table (4096 entries over the data's range) against the direct transfer
#: function: a piecewise-linear function is exact at the table's nodes and linear between,
#: so only the kinks move, by at most 1/4095 of the range.
TABLE_ATOL = 2e-3


@pytest.fixture
def volume(tmp_path):
    rng = np.random.default_rng(37)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, 24),) * 3, indexing="ij")
    data = np.clip(200 * np.exp(-3 * (x**2 + y**2 + z**2)) + rng.normal(0, 5, x.shape), 0, 255)
    path = tmp_path / "blob.raw"
    data.astype(np.uint8).tofile(path)
    return path, load_volume(path, dims=(24, 24, 24), dtype="uint8")


SCENE = """<scene version="3.0.0"><integrator type="opacorr">
    <string name="correction" value="newman"/><integer name="oversampling" value="3"/>
    <string name="opacity_points" value="0 0 90 0.1 255 0.7"/>
    <float name="termination_threshold" value="0.6"/>
    <texture type="opacorr_grid" name="volume"><string name="filename" value="blob.raw"/>
        <string name="dims" value="24 24 24"/><string name="dtype" value="uint8"/>
        <transform name="to_world"><scale value="2 2 3"/></transform></texture>
</integrator></scene>"""


@pytest.fixture
def scene_file(volume):
    path, _ = volume
    (path.parent / "blob.xml").write_text(SCENE)
    return path.parent / "blob.xml"


def state(params=None, **camera):
    return S.state_from({"type": "state", "camera": camera, "params": params or {}})


# --------------------------------------------------------------------------- messages

@pytest.mark.parametrize(("message", "error"), [
    ('{"type": "state", "params": {"volume": "/etc/passwd"}}', "cannot be set from the page"),
    ('{"type": "state", "params": {"transfer_function": "/tmp/tf.json"}}', "no files"),
    ('{"type": "state", "params": {"oversampling": 0}}', "'oversampling' must be an integer"),
    ('{"type": "state", "params": {"correction": "magic"}}', "unknown correction 'magic'"),
    ('{"type": "state", "camera": {"elevation": 95}}', r"camera.elevation must lie in"),
    ('{"type": "state", "camera": {"zoom": "far"}}', "camera.zoom must be a finite number"),
    ('{"type": "state", "camera": {"fov": 30}}', "unknown camera field"),
    ('{"type": "exec", "code": "1"}', "message type must be one of"),
    ("not json", "message is not JSON"),
])
def test_bad_messages_are_one_line(message, error):
    with pytest.raises(S.MessageError, match=error):
        S.state_from(S.parse(message))


def test_large_messages_are_refused():
    with pytest.raises(S.MessageError, match="larger than"):
        S.parse("x" * (S.MAX_MESSAGE_BYTES + 1))


def test_a_state_keeps_checked_values():
    s = state({"oversampling": 3, "opacity_points": "0 0 255 1", "transfer_function": "ramp",
               "jitter": True}, azimuth=400.0, elevation=-30.0)
    assert s.options == {"oversampling": 3, "opacity_points": "0 0 255 1", "jitter": True}
    assert s.camera.azimuth == pytest.approx(40.0) and s.camera.view == "40,-30"


# --------------------------------------------------------------------------- frames

def test_drags_reuse_the_kernel_and_frames_equal_the_plain_render(llvm, volume):
    from mi_opacorr.viewer.renderer import Renderer, camera_to_world
    _, vol = volume
    renderer = Renderer(vol, (32, 32))
    states = [state({"correction": "lacroute", "oversampling": 2}, azimuth=30, elevation=20),
              state({"correction": "lacroute", "oversampling": 2}, azimuth=75, elevation=-10,
                    zoom=1.5),
              state({"correction": "lacroute", "oversampling": 2,
                     "opacity_points": "0 0 80 0.05 255 0.6"}, azimuth=75, elevation=-10),
              state({"correction": "lacroute", "oversampling": 2, "transfer_function": "window",
                     "window_low": 40.0, "window_high": 180.0}, azimuth=10, elevation=5)]
    renderer.frame(states[0])  # the first frame traces and compiles
    for s in states[1:]:
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            image, _ = renderer.frame(s)
            history = dr.kernel_history()
        kernels = [k for k in history if "cache_hit" in k]  # launches of compiled code
        assert kernels and [k for k in kernels if not k["cache_hit"]] == [], s  # none new
        # the same view rendered plainly (constants baked in, the TF's own ramps)
        plain = mi.load_dict(volume_scenes.volume_scene(vol, s.camera.view, (32, 32),
                                                        **s.options))
        params = mi.traverse(plain)
        params["sensor.to_world"] = camera_to_world(vol, s.camera, (32, 32))
        params.update()
        want = np.asarray(mi.render(plain))
        assert want[..., :3].max() > 0.05
        np.testing.assert_allclose(image, want, atol=TABLE_ATOL)


def test_a_scene_files_parameters_start_the_page_or_stay_fixed(llvm, volume):
    """A scene's page parameters are the page's first state (a preset only); the others
    are kept in every frame: the frame equals the plain render with them."""
    from mi_opacorr.viewer.renderer import Renderer, camera_to_world
    initial, fixed = S.split_scene_parameters(
        {"correction": "newman", "transfer_function": "tf.json", "dynamic": False,
         "termination_threshold": 0.6, "opacity_points": "0 0 255 0.9"})
    assert initial == {"correction": "newman", "opacity_points": "0 0 255 0.9"}
    assert fixed == {"transfer_function": "tf.json", "termination_threshold": 0.6}
    _, vol = volume
    s = state({"opacity_points": "0 0 255 0.9"})
    kept = {"termination_threshold": 0.4}
    image, _ = Renderer(vol, (32, 32), kept).frame(s)
    images = []
    for extra in (kept, {}):
        plain = mi.load_dict(volume_scenes.volume_scene(vol, s.camera.view, (32, 32),
                                                        **s.options, **extra))
        params = mi.traverse(plain)
        params["sensor.to_world"] = camera_to_world(vol, s.camera, (32, 32))
        params.update()
        images.append(np.asarray(mi.render(plain)))
    np.testing.assert_allclose(image, images[0], atol=TABLE_ATOL)
    assert np.abs(images[0] - images[1]).max() > 0.05  # the kept parameter shows


# --------------------------------------------------------------------------- the server

@contextlib.contextmanager
def serving(viewer):
    """``viewer`` serving from a thread of its own until the block ends."""
    started = threading.Event()
    thread = threading.Thread(target=viewer.run, kwargs={"on_ready": lambda v: started.set()},
                              daemon=True)
    thread.start()
    try:
        assert started.wait(30) and viewer.ready.wait(60)
        yield viewer
    finally:
        viewer.stop()
        thread.join(10)


@pytest.fixture
def server(llvm, volume):
    from mi_opacorr.viewer.server import Viewer
    path, vol = volume
    with serving(Viewer(vol, str(path), port=0, resolution=(32, 32),
                        read_options={"dims": (24, 24, 24), "dtype": "uint8"})) as viewer:
        yield viewer


def get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_the_page_needs_the_token(server):
    status, body = get(server.url)
    assert status == 200 and b"<canvas id=\"tf\"" in body
    assert get(server.url.replace(server.token, "wrong"))[0] == 403
    assert get(f"http://{server.host}:{server.port}/")[0] == 403


def socket(server, origin=None):
    from websockets.sync.client import connect
    return connect(f"ws://{server.host}:{server.port}/socket?token={server.token}",
                   origin=origin or f"http://{server.host}:{server.port}")


def test_the_socket_checks_origin_and_serves_frames(server):
    from websockets.exceptions import InvalidStatus
    with pytest.raises(InvalidStatus):
        socket(server, origin="http://evil.example").recv()
    with socket(server) as ws:
        hello = json.loads(ws.recv(timeout=30))
        assert hello["type"] == "hello" and hello["dims"] == [24, 24, 24]
        ws.send(json.dumps({"type": "state", "params": {"oversampling": 0}}))
        error = json.loads(ws.recv(timeout=30))
        assert error["type"] == "error" and "oversampling" in error["message"]
        ws.send(json.dumps({"type": "state", "camera": {"azimuth": 10},
                            "params": {"correction": "newman", "oversampling": 2}}))
        png = ws.recv(timeout=60)
        assert isinstance(png, bytes) and png[:8] == b"\x89PNG\r\n\x1a\n"
        info = json.loads(ws.recv(timeout=30))
        assert info["type"] == "frame" and info["size"] == [32, 32] and not info["coarse"]
        ws.send(json.dumps({"type": "command"}))
        command = json.loads(ws.recv(timeout=30))["text"]
        assert "--view=10,20" in command and "correction=newman" in command


def test_two_clients_at_once_and_junk_on_the_socket(server):
    """Two pages at once: each gets its hello, a state from one renders a frame both see;
    junk and binary on the socket get an error back and the server keeps serving."""
    with socket(server) as a, socket(server) as b:
        for ws in (a, b):
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        a.send(b"\x00\xff junk")
        assert json.loads(a.recv(timeout=30))["type"] == "error"
        a.send("{not json")
        assert json.loads(a.recv(timeout=30))["type"] == "error"
        b.send(json.dumps({"type": "state", "camera": {"azimuth": 50}, "params": {}}))
        for ws in (a, b):
            png = ws.recv(timeout=60)
            assert isinstance(png, bytes) and png[:4] == b"\x89PNG"
            assert json.loads(ws.recv(timeout=30))["type"] == "frame"


def test_a_huge_message_closes_its_socket_only_and_the_server_listens_on_loopback(server):
    """A message past the cap ends that connection (the server reads no more of it); the
    next client is served; the server listens on 127.0.0.1 unless told otherwise."""
    from websockets.exceptions import ConnectionClosed
    assert server.host == "127.0.0.1"
    with socket(server) as ws:
        ws.recv(timeout=30)  # hello
        ws.send("x" * (S.MAX_MESSAGE_BYTES + 1))
        with pytest.raises(ConnectionClosed):
            for _ in range(3):
                ws.recv(timeout=30)
    with socket(server) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"


# --------------------------------------------------------------------------- a real browser

def browser_or_skip():
    """Playwright and Debian's chromium, or the test skips with the one reason."""
    playwright = pytest.importorskip("playwright.sync_api")
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (scripts/setup.sh installs it)")
    return playwright, chromium


def full_frame(page, server, after: int = 0, timeout: float = 60.0) -> str:
    """The status line once a full frame newer than the ``after``-th has arrived (polled
    from here: the page's CSP forbids evaluating strings in it)."""
    import time
    end = time.monotonic() + timeout
    text = ""
    while time.monotonic() < end:
        text = page.locator("#status").text_content() or ""
        if "full" in text and server.frames > after:
            return text
        page.wait_for_timeout(50)
    raise AssertionError(f"no full frame: {text!r}")


def test_the_page_in_a_real_browser(server):
    """Chromium loads the page, shows a frame, a drag orbits (a coarse frame, then the full
    one) and a click on the transfer-function editor renders with the new point."""
    playwright, chromium = browser_or_skip()
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--no-sandbox"])
        page = browser.new_page()
        page.goto(server.url)
        full_frame(page, server)
        box = page.locator("#frame").bounding_box()
        page.mouse.move(box["x"] + 10, box["y"] + 10)
        page.mouse.down()
        page.mouse.move(box["x"] + 30, box["y"] + 20, steps=4)
        before = server.frames
        page.mouse.up()
        full_frame(page, server, before)
        before = server.frames
        page.locator("#tf").click(position={"x": 120, "y": 100})  # two points: a ramp
        page.locator("#tf").click(position={"x": 260, "y": 30})
        full_frame(page, server, before)
        assert page.locator("#error").text_content() == ""
        assert server.state.camera.azimuth != 30.0  # the drag reached the server
        assert "opacity_points" in server.state.options
        # a preset, then a click in the editor: its points (over the data's window) and its
        # colours are edited from there, with the new point
        before = server.frames
        page.select_option("#preset", "window")
        full_frame(page, server, before)
        assert server.state.options["transfer_function"] == "window"
        before = server.frames
        page.locator("#tf").click(position={"x": 300, "y": 10})
        full_frame(page, server, before)
        low, high = server.presets["window"]
        points = [float(v) for v in server.state.options["opacity_points"].split()]
        assert points[:4] == pytest.approx([low, 0.0, high, 1.0], rel=1e-4)
        assert len(points) == 6 and "transfer_function" not in server.state.options
        colors = [float(v) for v in server.state.options["color_points"].split()]
        assert colors == pytest.approx([low, 0, 0, 0, high, 1, 1, 1], rel=1e-4)
        browser.close()


def shown(page) -> np.ndarray:
    """The frame the page shows (its image element, screenshotted once it has loaded)."""
    import io

    from PIL import Image
    page.wait_for_timeout(300)  # the image decodes after the status line updates
    return np.asarray(Image.open(io.BytesIO(page.locator("#frame").screenshot())), np.int16)


def drag(page, locator: str, dx: int, dy: int = 0, alt: bool = False) -> None:
    box = page.locator(locator).bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    if alt:
        page.keyboard.down("Alt")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + dx, y + dy, steps=2)
    page.mouse.up()
    if alt:
        page.keyboard.up("Alt")


def test_the_page_orbits_back_changes_saves_and_reloads(server, tmp_path):
    """In a real browser: a drag changes the image and dragging back restores it; a
    window/level drag and an oversampling change each change it; the saved PNG and EXR
    equal ``mi-opacorr render`` run with the page's command; the page works after a
    reload."""
    import shlex

    from PIL import Image

    from mi_opacorr.outputs import read_exr_channel
    playwright, chromium = browser_or_skip()
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--no-sandbox"])
        page = browser.new_page(accept_downloads=True)
        page.goto(server.url)
        full_frame(page, server)
        home = shown(page)
        steps = []
        for locator, dx, alt in (("#frame", 40, False), ("#frame", -40, False), ("", 0, 0),
                                 ("#tf", 30, True)):
            before = server.frames
            if locator:
                drag(page, locator, dx, alt=alt)
            else:
                page.select_option("#preset", "window")
            full_frame(page, server, before)
            steps.append(shown(page))
        assert np.abs(steps[0] - home).max() > 5  # the orbit turned the (nearly round) blob
        np.testing.assert_array_equal(steps[1], home)  # and back
        assert "window_low" in server.state.options
        assert np.abs(steps[3] - steps[2]).max() > 5  # the window changed the image
        before = server.frames
        page.locator("#oversampling").fill("5")
        page.locator("#oversampling").dispatch_event("change")
        full_frame(page, server, before)
        assert server.state.options["oversampling"] == 5
        assert np.abs(shown(page) - steps[3]).max() > 0
        saved = {}
        for fmt in ("png", "exr"):
            with page.expect_download() as download:
                page.locator(f"#save-{fmt}").click()
            saved[fmt] = tmp_path / f"view.{fmt}"
            download.value.save_as(saved[fmt])
        page.locator("#copy-command").click()
        for _ in range(200):  # polled from here (the page's CSP forbids evaluating strings)
            if page.locator("#command").input_value():
                break
            page.wait_for_timeout(50)
        command = shlex.split(page.locator("#command").input_value())
        assert command[:2] == ["mi-opacorr", "render"]
        out = tmp_path / "cli.exr"
        subprocess.run([sys.executable, "-m", "mi_opacorr", *command[1:], "-o", str(out),
                        "--png", str(tmp_path / "cli.png")], check=True, timeout=120,
                       capture_output=True)
        for channel in ("R", "G", "B"):  # the dynamic table against the direct function
            np.testing.assert_allclose(read_exr_channel(saved["exr"], channel),
                                       read_exr_channel(out, channel), atol=TABLE_ATOL)
        png, cli_png = (np.asarray(Image.open(f).convert("RGB"), np.int16)
                        for f in (saved["png"], tmp_path / "cli.png"))
        assert png.max() > 50 and np.abs(png - cli_png).max() <= 1  # one 8-bit code
        before = server.frames
        page.reload()
        full_frame(page, server, before)
        assert page.locator("#error").text_content() == ""
        browser.close()


def test_the_page_starts_from_a_scene_files_parameters(llvm, scene_file):
    """``view scene.xml``: the volume placed by the scene's to_world, and the page's first
    state is the scene's (in a real browser); the command keeps what the page cannot edit."""
    playwright, chromium = browser_or_skip()
    import argparse

    from mi_opacorr import cli as cli_module
    from mi_opacorr.viewer.server import Viewer
    vol, file, parameters, read = cli_module._view_target(argparse.Namespace(
        target=str(scene_file), variant="llvm_ad_rgb"))
    assert np.allclose(vol.world_corners().max(0) - vol.world_corners().min(0), [2, 2, 3])
    with serving(Viewer(vol, file, port=0, resolution=(32, 32), parameters=parameters,
                        read_options=read)) as viewer:
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, headless=True,
                                        args=["--no-sandbox"])
            page = browser.new_page()
            page.goto(viewer.url)
            full_frame(page, viewer)
            browser.close()
        options = viewer.state.options
        assert options["correction"] == "newman" and options["oversampling"] == 3
        assert [float(v) for v in options["opacity_points"].split()] == [0, 0, 90, 0.1, 255, 0.7]
        command = viewer.command(viewer.state)
        assert "-D termination_threshold=0.6" in command  # the raw file read as the scene's
        assert "--dims=24,24,24 --dtype=uint8" in command  # the scene's scale as spacing
        assert "--spacing=0.08333333333,0.08333333333,0.125" in command


# --------------------------------------------------------------------------- the CLI

def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "mi_opacorr", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_view_of_an_unreadable_volume_is_one_line(tmp_path):
    result = cli("view", str(tmp_path / "missing.nrrd"), "--no-browser")
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "missing.nrrd" in result.stderr


def test_view_on_a_port_in_use_is_one_line(volume):
    import socket as sockets
    path, _ = volume
    with sockets.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = cli("view", str(path), "--dims", "24,24,24", "--dtype", "uint8",
                     "--no-browser", "--port", str(port))
    assert result.returncode == 2, result.stderr
    assert f"port {port}" in result.stderr and "in use" in result.stderr
    assert result.stderr.strip().count("\n") == 0


@pytest.mark.parametrize("target", ["volume file", "scene file"])
def test_view_prints_its_url_first_and_ends_on_sigterm(volume, scene_file, target):
    import signal
    path, _ = volume
    what = ([str(path), "--dims", "24,24,24", "--dtype", "uint8"] if target == "volume file"
            else [str(scene_file)])
    process = subprocess.Popen([sys.executable, "-m", "mi_opacorr", "view", *what,
                                "--no-browser", "--port", "0", "--resolution", "32"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = process.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and "?token=" in url, process.stderr.read()
        assert get(url)[0] == 200
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    finally:
        process.kill()
