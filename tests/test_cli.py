"""The command line, driven as a user would (subprocess)."""

from __future__ import annotations

import subprocess
import sys

import mitsuba as mi
import numpy as np
import OpenEXR
import pytest

from mi_opacorr.scenes import default_scene, ensure_marschner_lobb, scene_path

RESOLUTION = 24
SCENE = scene_path("marschner_lobb")


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mi_opacorr", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def read_exr(path) -> dict[str, np.ndarray]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: np.array(ch.pixels) for name, ch in f.channels().items()}


def test_render_default_scene_writes_exr_and_png(llvm, tmp_path):
    exr, png = tmp_path / "out.exr", tmp_path / "out.png"
    result = cli("render", "-o", str(exr), "--png", str(png), "-D", f"resolution={RESOLUTION}",
                 "-D", "correction=lacroute", "-D", "oversampling=3")
    assert result.returncode == 0, result.stderr
    assert "kernel compile" in result.stdout
    channels = read_exr(exr)
    assert sorted(channels) == ["B", "G", "R", "opacity"]
    want = np.array(mi.render(mi.load_dict(default_scene(
        resolution=RESOLUTION, correction="lacroute", oversampling=3))))
    np.testing.assert_allclose(channels["R"], want[..., 0], atol=1e-6)
    np.testing.assert_allclose(channels["opacity"], want[..., 3], atol=1e-6)
    assert channels["opacity"].max() > 0.5
    bitmap = np.array(mi.Bitmap(str(png)))
    assert bitmap.shape == (RESOLUTION, RESOLUTION, 3)
    assert bitmap.dtype == np.uint8
    # the PNG is the EXR's colour sRGB-encoded (IEC 61966-2-1), to one 8-bit step
    np.testing.assert_allclose(bitmap[..., 0], 255.0 * srgb(channels["R"]), atol=1.0)
    assert bitmap.mean() > 255.0 * channels["R"].mean()  # brighter than the linear values


def srgb(linear: np.ndarray) -> np.ndarray:
    """The sRGB encoding, written out here independently of mi_opacorr.outputs."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["render", "missing.xml"], "scene file not found: missing.xml"),
        (["render", "-D", "bogus=1"], "the default scene has no parameter 'bogus'"),
        (["render", "-D", "correction=magic"], "unknown correction 'magic'"),
        (["render", "-D", "oversampling=0"], "'oversampling' must be an integer >= 1"),
        (["render", "-D", "novalue"], "-D expects name=value"),
        (["render", "-o", "/nonexistent/dir/out.exr"], "cannot write /nonexistent/dir/out.exr"),
        (["render", str(SCENE), "-D", "bogus=3"],
         "marschner_lobb.xml declares no parameter 'bogus'"),
        (["render", str(SCENE), "-D", "correction=magic"], "unknown correction 'magic'"),
    ],
)
def test_user_errors_are_one_line(llvm, tmp_path, args, message):
    ensure_marschner_lobb()
    result = cli(*args, cwd=tmp_path)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_render_scene_file_with_defines(llvm, tmp_path):
    ensure_marschner_lobb()
    exr = tmp_path / "ml.exr"
    result = cli("render", str(SCENE), "-D", "resolution=20", "-D", "oversampling=3",
                 "-D", "correction=exact", "-o", str(exr))
    assert result.returncode == 0, result.stderr
    channels = read_exr(exr)
    want = np.array(mi.render(mi.load_file(str(SCENE), resolution=20, oversampling=3,
                                           correction="exact")))
    np.testing.assert_allclose(channels["R"], want[..., 0], atol=1e-6)


def test_shaded_default_scene(llvm, tmp_path):
    """-D transfer=shaded lights the default scene with its key light: a colour image that
    matches the same render through the Python API and differs from the gray one."""
    exr = tmp_path / "shaded.exr"
    result = cli("render", "-o", str(exr), "-D", "resolution=16", "-D", "transfer=shaded",
                 "-D", "gradient=sample", "-D", "base_color=1, 0.5, 0.25")
    assert result.returncode == 0, result.stderr
    channels = read_exr(exr)
    want = np.array(mi.render(mi.load_dict(default_scene(
        resolution=16, transfer="shaded", gradient="sample", base_color="1, 0.5, 0.25"))))
    gray = np.array(mi.render(mi.load_dict(default_scene(resolution=16))))
    np.testing.assert_allclose(channels["R"], want[..., 0], atol=1e-6)
    np.testing.assert_allclose(channels["B"], want[..., 2], atol=1e-6)
    assert np.abs(channels["R"] - gray[..., 0]).mean() > 0.01
    assert channels["B"].mean() < channels["R"].mean()


def test_scene_with_an_environment_renders_it_behind_the_volume(llvm, tmp_path):
    """A shaded scene file with a constant environment emitter: the environment is seen
    through the volume (the default nested 'path'), the volume lit by the directional light."""
    scene = tmp_path / "env.xml"
    scene.write_text(SCENE.read_text().replace(
        '<emitter type="directional">', '<emitter type="constant"><rgb name="radiance" '
        'value="0.5"/></emitter>\n    <emitter type="directional">'))
    ensure_marschner_lobb()
    volume = SCENE.parent / "generated" / "marschner_lobb_64.vol"
    images = {}
    for name, path in (("env", scene), ("plain", SCENE)):
        result = cli("render", str(path), "-D", "resolution=8", "-D", "transfer=shaded",
                     "-D", f"volume={volume}", "-o", str(tmp_path / f"{name}.exr"))
        assert result.returncode == 0, result.stderr
        images[name] = read_exr(tmp_path / f"{name}.exr")
    env, plain = images["env"], images["plain"]
    np.testing.assert_allclose(env["R"] - plain["R"], 0.5 * (1.0 - plain["opacity"]), atol=1e-5)
    np.testing.assert_allclose(env["opacity"], 1.0, atol=1e-6)
