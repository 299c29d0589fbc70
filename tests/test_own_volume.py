"""Rendering one's own volume file: framed views against the float64 twin, the CLI's render,
info and scene commands, and their one-line errors."""

from __future__ import annotations

import subprocess
import sys

import mitsuba as mi
import nrrd
import numpy as np
import pytest
from helpers import camera_rays

from mi_opacorr import twin as R
from mi_opacorr.volume_io import Volume, load_volume
from mi_opacorr.volume_scenes import VIEWS, volume_scene

#: Values of the L's three arms (along x, y and z from the corner voxel) and of the corner.
ARMS = {"x": 60.0, "y": 120.0, "z": 200.0, "corner": 250.0}
SPACING = (1.0, 2.0, 3.0)
RESOLUTION = (20, 16)

#: Renders against the float64 twin (same rays; float32 march): as tests/test_render.py.
TWIN_ATOL = 2e-5


def l_shape(n: int = 7) -> np.ndarray:
    """An asymmetric test volume [z, y, x]: three arms of distinct values meeting at (1, 1, 1)."""
    data = np.zeros((n, n + 1, n + 2), np.float32)
    data[1, 1, 1:] = ARMS["x"]
    data[1, 1:, 1] = ARMS["y"]
    data[1:, 1, 1] = ARMS["z"]
    data[1, 1, 1] = ARMS["corner"]
    return data


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mi_opacorr", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def twin_image(scene, volume: Volume, **options) -> np.ndarray:
    origins, directions, shape = camera_rays(scene)
    grid = R.Grid(volume.data.astype(np.float64), np.linalg.inv(volume.to_world()))
    it = scene.integrator()
    want, _ = R.render_rays(grid, origins, directions, max_value=it.max_value,
                            unit_step=it.unit_step, **options)
    return want.reshape(shape)


@pytest.mark.parametrize("view", [*VIEWS, "30,20"])
@pytest.mark.parametrize("flip", [False, True])
def test_views_of_an_anisotropic_l_match_the_twin(llvm, view, flip):
    direction = np.diag([-1.0, 1.0, -1.0]) if flip else np.eye(3)
    volume = Volume(l_shape(), SPACING, (5.0, -2.0, 1.0), direction)
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, correction="lacroute",
                                      oversampling=2, termination_threshold=1.0))
    img = np.asarray(mi.render(scene))[..., 0]
    want = twin_image(scene, volume, correction="lacroute", oversampling=2)
    assert img.max() > 0.05, "the framed camera sees the volume"
    np.testing.assert_allclose(img, want, atol=TWIN_ATOL)
    # nothing leaks off the frame: the border pixels of an orthographic frame see no voxel
    assert max(img[0].max(), img[-1].max(), img[:, 0].max(), img[:, -1].max()) == 0.0


def test_perspective_view_matches_the_twin(llvm):
    volume = Volume(l_shape(), SPACING)
    scene = mi.load_dict(volume_scene(volume, "iso", RESOLUTION, fov=35.0))
    np.testing.assert_allclose(np.asarray(mi.render(scene))[..., 0],
                               twin_image(scene, volume, correction="newman"), atol=TWIN_ATOL)


@pytest.fixture
def nrrd_file(tmp_path):
    path = tmp_path / "l.nrrd"
    nrrd.write(str(path), l_shape().astype(np.uint16), {
        "space": "left-posterior-superior", "space directions": np.diag(SPACING),
        "space origin": [5.0, -2.0, 1.0], "encoding": "gzip"}, index_order="C")
    return path


def test_cli_render_volume_file(llvm, nrrd_file, tmp_path):
    exr, png = tmp_path / "l.exr", tmp_path / "l.png"
    result = cli("render", str(nrrd_file), "--view", "+y", "--resolution", "20x16",
                 "-D", "correction=exact", "-D", "oversampling=3", "-o", str(exr),
                 "--png", str(png))
    assert result.returncode == 0, result.stderr
    import OpenEXR

    with OpenEXR.File(str(exr), separate_channels=True) as f:
        got = np.array(f.channels()["R"].pixels)
    scene = mi.load_dict(volume_scene(load_volume(nrrd_file), "+y", RESOLUTION,
                                      correction="exact", oversampling=3))
    np.testing.assert_allclose(got, np.asarray(mi.render(scene))[..., 0], atol=1e-6)
    assert png.is_file()


def test_cli_info(nrrd_file):
    result = cli("info", str(nrrd_file))
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "9 x 8 x 7 (x, y, z), uint16" in out and "spacing    1, 2, 3" in out
    assert "origin     5, -2, 1" in out and "range      0 .. 250" in out
    zero = 100 * np.mean(l_shape() == 0)
    assert f"zero       {zero:.1f} % of the voxels" in out


def test_cli_scene_file_renders_and_sweeps(llvm, nrrd_file, tmp_path):
    xml = tmp_path / "mine.xml"
    result = cli("scene", str(nrrd_file), "-o", str(xml), "--view", "-x",
                 "--resolution", "20x16", "-D", "correction=lacroute")
    assert result.returncode == 0, result.stderr
    # the scene reads the NRRD itself in its own type: no float32 copy beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([nrrd_file.name, xml.name])
    scene = mi.load_file(str(xml), oversampling=2)
    assert scene.integrator().volume.words.layout.bits <= 16  # packed, not float32
    from_file = np.asarray(mi.render(scene))
    direct = np.asarray(mi.render(mi.load_dict(volume_scene(
        load_volume(nrrd_file), "-x", RESOLUTION, correction="lacroute", oversampling=2))))
    np.testing.assert_allclose(from_file, direct, atol=1e-6)
    experiment = tmp_path / "mine.toml"
    experiment.write_text('[sweep]\nscenes = ["mine.xml"]\nreference = {oversampling = 8}\n'
                          "[parameters]\noversampling = [1, 2]\n")
    result = cli("sweep", str(experiment), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "metrics:" in result.stdout


def test_cli_scene_reads_a_big_endian_raw_file_where_it_lies(llvm, tmp_path):
    """A raw file's layout flags become the grid's properties; a scene written in another
    folder names the file by its absolute path."""
    data = l_shape().astype(np.uint16)
    raw = tmp_path / "data" / "l.raw"
    raw.parent.mkdir()
    data.astype(">u2").tofile(raw)
    (tmp_path / "scenes").mkdir()
    xml = tmp_path / "scenes" / "raw.xml"
    layout = ["--dims", "9,8,7", "--dtype", "uint16", "--byte-order", "big",
              "--spacing", "1,2,3"]
    result = cli("scene", str(raw), "-o", str(xml), *layout, "--resolution", "20x16")
    assert result.returncode == 0, result.stderr
    assert f'value="{raw.resolve()}"' in xml.read_text() and not list(raw.parent.glob("*.vol"))
    want = np.asarray(mi.render(mi.load_dict(volume_scene(Volume(data, (1, 2, 3)), "-z",
                                                          RESOLUTION))))
    assert want.max() > 0.0
    np.testing.assert_allclose(np.asarray(mi.render(mi.load_file(str(xml)))), want, atol=1e-6)


def test_scene_of_a_volume_in_memory_writes_it_losslessly(llvm, tmp_path):
    from mi_opacorr.volume_scenes import write_scene

    volume = Volume(l_shape().astype(np.uint16) * 200, spacing=SPACING)  # beyond 8 bits
    path, source = write_scene(volume, tmp_path / "mem.xml", "+x", RESOLUTION)
    assert source == tmp_path / "mem.nrrd"
    back = load_volume(source)
    assert back.data.dtype == np.uint16 and np.array_equal(back.data, volume.data)
    want = np.asarray(mi.render(mi.load_dict(volume_scene(volume, "+x", RESOLUTION))))
    np.testing.assert_allclose(np.asarray(mi.render(mi.load_file(str(path)))), want, atol=1e-6)


@pytest.mark.parametrize(("args", "message"), [
    (["render", "{vol}", "--view", "sideways"], "view 'sideways' is not one of +x"),
    (["render", "{vol}", "--resolution", "0"], "resolution '0' must be W or WxH"),
    (["render", "{vol}", "-D", "bogus=1"], "opacorr has no parameter 'bogus'"),
    (["render", "{vol}", "-D", "oversampling=0"], "'oversampling' must be an integer >= 1"),
    (["render", "{dir}/v.xyz"], "unknown volume extension '.xyz'"),
    (["render", "{dir}/v.raw"], "needs dims=(nx, ny, nz) and dtype"),
    (["render", "{dir}/v.raw", "--dims", "4,4,4", "--dtype", "uint16"],
     "truncated: it holds 100 bytes of data, dims (4, 4, 4) x uint16 (2 bytes) need 128"),
    (["render", "{vol}", "--spacing", "1,0,1"], "spacing (1.0, 0.0, 1.0) must be > 0"),
    (["info", "{dir}/missing.nrrd"], "missing.nrrd: no such file or folder"),
    (["scene", "{vol}", "-o", "{dir}/bad.xml", "-D", "transfer=rainbow"],
     "unknown transfer 'rainbow'"),
])
def test_cli_volume_errors_are_one_line(llvm, nrrd_file, tmp_path, args, message):
    (tmp_path / "v.xyz").write_bytes(b"1234")
    (tmp_path / "v.raw").write_bytes(bytes(100))
    result = cli(*(a.format(vol=nrrd_file, dir=tmp_path) for a in args))
    assert result.returncode == 2, result.stdout
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad.xml").exists() and not (tmp_path / "bad.vol").exists()


def test_scene_file_refuses_a_non_vol_volume(llvm, tmp_path):
    from mi_opacorr.scenes import ensure_marschner_lobb, scene_path

    ensure_marschner_lobb()
    raw = tmp_path / "v.raw"
    raw.write_bytes(bytes(64))
    result = cli("render", str(scene_path("marschner_lobb")), "-D", f"volume={raw}")
    assert result.returncode == 2
    assert "is not a Mitsuba .vol file" in result.stderr and "load_volume" in result.stderr


def test_cli_tf_preset_on_a_volume(llvm, nrrd_file, tmp_path):
    exr = tmp_path / "tf.exr"
    result = cli("render", str(nrrd_file), "--tf", "window", "--resolution", "20x16",
                 "-o", str(exr))
    assert result.returncode == 0, result.stderr
    import OpenEXR

    with OpenEXR.File(str(exr), separate_channels=True) as f:
        got = np.array(f.channels()["G"].pixels)
    scene = mi.load_dict(volume_scene(load_volume(nrrd_file), "-z", RESOLUTION,
                                      transfer_function="window"))
    np.testing.assert_allclose(got, np.asarray(mi.render(scene))[..., 1], atol=1e-6)
    bad = cli("render", str(nrrd_file), "--tf", "rainbow")
    assert bad.returncode == 2 and "unknown transfer function preset 'rainbow'" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
