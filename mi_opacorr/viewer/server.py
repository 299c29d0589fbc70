"""``mi-opacorr view``: a local server for one volume, its page and its render thread.

One ``websockets`` server serves the page (``GET /?token=...``) and the socket
(``/socket?token=...``) on one port. The token (random, in the printed URL) is checked on
both, the socket's ``Origin`` must be the page's own, messages are capped
(:data:`mi_opacorr.viewer.state.MAX_MESSAGE_BYTES`) and validated
(:mod:`mi_opacorr.viewer.state`); a bad one gets an error message back and the server keeps
serving. The event loop only passes messages: one render thread owns every Mitsuba call and
renders the latest state (never a queue of stale frames): a coarse frame while the page says
the mouse moves, the full frame when it stops, then, with jitter, passes accumulated
progressively. Frames go out as PNG (binary messages), each followed by a JSON status.
"""

from __future__ import annotations

import asyncio
import functools
import http
import io
import json
import secrets
import threading
from importlib import resources
from pathlib import Path

import numpy as np

from . import state as view_state

#: Jittered passes accumulated after a full frame (jitter on).
PROGRESSIVE_PASSES = 8

#: The page, shipped in the package (no CDN, no build step).
PAGE = "index.html"


def page_html() -> bytes:
    return resources.files("mi_opacorr.viewer").joinpath("static", PAGE).read_bytes()


#: Levels of the live frames' linear-to-sRGB table: a linear value is rounded to one of
#: these before its 8-bit sRGB code is looked up (a table read instead of a float64 power
#: per value; off by one code for a small share of values). Saved images take the exact
#: encoding.
SRGB_TABLE_LEVELS = 1 << 16


@functools.cache
def srgb_table() -> np.ndarray:
    from ..outputs import srgb_encode
    linear = np.arange(SRGB_TABLE_LEVELS) / (SRGB_TABLE_LEVELS - 1)
    return (srgb_encode(linear) * 255.0 + 0.5).astype(np.uint8)


def encode_png(image: np.ndarray, exact: bool = True) -> bytes:
    """An sRGB 8-bit PNG of the linear RGB channels (fast zlib level: frames are live;
    ``exact`` False: the sRGB codes from :func:`srgb_table`, for live frames)."""
    from PIL import Image

    rgb = image[..., :3]
    if exact:
        from ..outputs import srgb_encode
        codes = (srgb_encode(rgb) * 255.0 + 0.5).astype(np.uint8)
    else:
        scale = np.float32(SRGB_TABLE_LEVELS - 1)
        codes = srgb_table()[(np.clip(rgb, 0.0, 1.0) * scale + 0.5).astype(np.uint16)]
    out = io.BytesIO()
    Image.fromarray(codes).save(out, "PNG", compress_level=1)
    return out.getvalue()


def read_flags(read_options: dict) -> list[str]:
    """``load_volume`` options as the CLI's flags (``dims=(4, 5, 6)`` -> ``--dims=4,5,6``)."""
    flags = []
    for name, value in read_options.items():
        text = ",".join(f"{v:.10g}" for v in value) if isinstance(value, (tuple, list)) else value
        flags.append(f"--{name.replace('_', '-')}={text}")
    return flags


class Latest:
    """The newest request for the render thread: a later one replaces an earlier one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item = None
        self.closed = False

    def put(self, item) -> None:
        with self._cond:
            self._item = item
            self._cond.notify()

    def take(self, timeout: float | None = None):
        with self._cond:
            if self._item is None and not self.closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def pending(self) -> bool:
        with self._cond:
            return self._item is not None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify()


class Viewer:
    """The server of one volume: ``run()`` blocks until ``stop()`` (or Ctrl-C)."""

    def __init__(self, volume, volume_file: str, host: str = "127.0.0.1", port: int = 0,
                 resolution: tuple[int, int] = (512, 512), variant: str = "llvm_ad_rgb",
                 token: str | None = None, parameters: dict | None = None,
                 read_options: dict | None = None) -> None:
        self.volume, self.volume_file = volume, volume_file
        # how the file was read (load_volume's format, dims, dtype, byte_order, spacing):
        # the command reads it so again
        self.read_options = {k: v for k, v in (read_options or {}).items() if v is not None}
        # a scene's opacorr parameters: the page's first state and what it keeps as is
        self.initial, self.fixed = view_state.split_scene_parameters(parameters or {})
        self.host, self.port = host, port
        self.resolution, self.variant = resolution, variant
        self.token = token or secrets.token_urlsafe(24)
        self.latest = Latest()
        self.ready = threading.Event()
        self._loop = None
        self._stop = None
        self._clients: set = set()
        self.state = view_state.ViewState()
        self.frames = 0  # frames sent (full and coarse)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/?token={self.token}"

    # ------------------------------------------------------------------ requests
    def _authorized(self, path: str) -> bool:
        from urllib.parse import parse_qs, urlsplit
        query = parse_qs(urlsplit(path).query)
        return secrets.compare_digest(query.get("token", [""])[0], self.token)

    def process_request(self, connection, request):
        from urllib.parse import urlsplit
        path = urlsplit(request.path).path
        if not self._authorized(request.path):
            return connection.respond(http.HTTPStatus.FORBIDDEN, "token missing or wrong\n")
        if path == "/socket":
            origin = request.headers.get("Origin")
            allowed = {f"http://{h}:{self.port}" for h in (self.host, "localhost", "127.0.0.1")}
            if origin not in allowed:
                return connection.respond(http.HTTPStatus.FORBIDDEN, "origin not allowed\n")
            return None  # the WebSocket handshake
        if path == "/":
            from websockets.datastructures import Headers
            from websockets.http11 import Response
            body = page_html()
            return Response(200, "OK", Headers([
                ("Content-Type", "text/html; charset=utf-8"),
                ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
                ("Content-Security-Policy", "default-src 'self' 'unsafe-inline' blob: "
                 f"ws://{self.host}:{self.port}")]), body)
        return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")

    async def handler(self, websocket) -> None:
        self._clients.add(websocket)
        try:
            await websocket.send(json.dumps({"type": "hello", **self.hello()}))
            async for text in websocket:
                await self._on_message(websocket, text)
        finally:
            self._clients.discard(websocket)

    async def _on_message(self, websocket, text) -> None:
        try:
            message = view_state.parse(text)
            if message["type"] == "state":
                self.state = view_state.state_from(message)
                self.latest.put(("frame", self.state, bool(message.get("moving", False))))
            elif message["type"] == "save":
                fmt = message.get("format")
                if fmt not in ("png", "exr"):
                    raise view_state.MessageError("save format must be png or exr")
                self.latest.put(("save", self.state, fmt))
            elif message["type"] == "command":
                await websocket.send(json.dumps({"type": "command",
                                                 "text": self.command(self.state)}))
            else:
                await websocket.send(json.dumps({"type": "scene",
                                                 "text": self.scene_xml(self.state)}))
        except view_state.MessageError as e:
            await websocket.send(json.dumps({"type": "error", "message": str(e)}))

    @functools.cached_property
    def histogram(self) -> dict:
        """The data's histogram for the page's editor (computed once, not per connection)."""
        counts, edges = np.histogram(np.asarray(self.volume.data), 128)
        return {"edges": edges.tolist(), "counts": counts.tolist()}

    @functools.cached_property
    def presets(self) -> dict:
        """The page's presets: each one's opacity and colour points over the window as
        fractions of it (drawn in the editor, editable from there) and the data's default
        window (computed once)."""
        from ..transfer import resolve_preset, window_defaults
        shapes = {}
        for name in view_state.PRESETS:
            tf = resolve_preset(name, None, 0.0, 1.0)
            shapes[name] = {"opacity": tf.opacity, "color": tf.color}
        low, high = window_defaults(np.asarray(self.volume.data))
        return {"shapes": shapes, "window": [float(low), float(high)]}

    def hello(self) -> dict:
        return {"dims": list(self.volume.dims), "file": Path(self.volume_file).name,
                "resolution": list(self.resolution), "presets": list(view_state.PRESETS),
                "preset_shapes": self.presets["shapes"], "window": self.presets["window"],
                "histogram": self.histogram, "initial": self.initial,
                "parameters": list(view_state.PAGE_PARAMETERS)}

    def command(self, state: view_state.ViewState) -> str:
        """The equivalent ``mi-opacorr render`` command line."""
        import shlex
        parts = ["mi-opacorr", "render", self.volume_file, *read_flags(self.read_options),
                 f"--view={state.camera.view}",
                 f"--resolution={self.resolution[0]}x{self.resolution[1]}"]
        for name, value in [*self.fixed.items(), *state.params]:
            if isinstance(value, tuple):  # an RGB value
                value = " ".join(f"{v:g}" for v in value)
            parts += ["-D", f"{name}={str(value).lower() if isinstance(value, bool) else value}"]
        return " ".join(shlex.quote(p) for p in parts)

    def scene_xml(self, state: view_state.ViewState) -> str:
        from ..volume_scenes import scene_xml
        return scene_xml(self.volume, self.volume_file, state.camera.view, self.resolution,
                         **{**self.fixed, **state.options})

    # ------------------------------------------------------------------ rendering
    def _broadcast(self, payload) -> None:
        for websocket in list(self._clients):
            asyncio.run_coroutine_threadsafe(websocket.send(payload), self._loop)

    def render_loop(self) -> None:
        """The render thread: every Mitsuba call of the server happens here."""
        from ..registration import set_variant
        from .renderer import Renderer
        set_variant(self.variant)
        renderer = Renderer(self.volume, self.resolution, self.fixed)
        self.ready.set()
        while not self.latest.closed:
            item = self.latest.take(timeout=0.5)
            if item is None:
                continue
            kind, state, extra = item
            try:
                if kind == "save":
                    self._save(renderer, state, extra)
                else:
                    self._frames(renderer, state, moving=extra)
            except Exception as e:  # a render that fails must not end the server
                self._broadcast(json.dumps({"type": "error", "message": f"render failed: {e}"}))

    def _frames(self, renderer, state, moving: bool) -> None:
        image, seconds = renderer.frame(state, coarse=moving)
        self._send(image, seconds, coarse=moving, passes=1)
        if moving or not state.options.get("jitter"):
            return
        total = image.astype(np.float64)
        for k in range(1, PROGRESSIVE_PASSES):
            if self.latest.pending():
                return  # a newer state wins
            image, seconds = renderer.frame(state, seed=k)
            total += image
            self._send((total / (k + 1)).astype(np.float32), seconds, False, k + 1)

    def _send(self, image, seconds: float, coarse: bool, passes: int) -> None:
        self.frames += 1
        self._broadcast(encode_png(image, exact=False))
        self._broadcast(json.dumps({"type": "frame", "ms": round(1e3 * seconds, 1),
                                    "coarse": coarse, "passes": passes,
                                    "size": [int(image.shape[1]), int(image.shape[0])]}))

    def _save(self, renderer, state, fmt: str) -> None:
        image, _ = renderer.frame(state)
        if fmt == "png":
            data = encode_png(image)
        else:
            import tempfile

            from ..outputs import write_render
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / "view.exr"
                write_render(image, path)  # R, G, B, opacity, linear float32
                data = path.read_bytes()
        self._broadcast(json.dumps({"type": "download", "format": fmt, "bytes": len(data)}))
        self._broadcast(data)

    # ------------------------------------------------------------------ life
    async def serve(self, on_ready=None) -> None:
        from websockets.asyncio.server import serve
        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self.handler, self.host, self.port,
                         process_request=self.process_request,
                         max_size=view_state.MAX_MESSAGE_BYTES) as server:
            self.port = server.sockets[0].getsockname()[1]
            if on_ready is not None:
                on_ready(self)
            await self._stop

    def stop(self) -> None:
        self.latest.close()
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(
                lambda: self._stop.done() or self._stop.set_result(None))

    def run(self, on_ready=None) -> None:
        """Serve until stopped (SIGINT/SIGTERM end it cleanly)."""
        import signal
        thread = threading.Thread(target=self.render_loop, name="opacorr-render", daemon=True)
        thread.start()

        async def main():
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, self.stop)
                except (ValueError, RuntimeError):  # not the main thread
                    pass
            await self.serve(on_ready)

        try:
            asyncio.run(main())
        finally:
            self.latest.close()
            thread.join(timeout=5.0)
