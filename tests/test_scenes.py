"""Scene files, generated volumes and the CT data path."""

from __future__ import annotations

import subprocess
import sys

import mitsuba as mi
import numpy as np
import pytest
from helpers import render

from mi_opacorr import datasets
from mi_opacorr import twin as R
from mi_opacorr.gold import gold_intensity
from mi_opacorr.grid import volume_to_local
from mi_opacorr.scenes import (
    SCENES_DIR,
    camera_rays,
    default_scene,
    ensure_marschner_lobb,
    scene_path,
)
from mi_opacorr.volume_io import VolumeError, load_volume
from mi_opacorr.volumes import marschner_lobb_grid, read_vol

ML_RESOLUTION = 48  # small images keep the suite fast; the figures use 256


def load_ml(**kw):
    ensure_marschner_lobb()
    kw.setdefault("resolution", ML_RESOLUTION)
    return mi.load_file(str(scene_path("marschner_lobb")), **kw)


def test_all_scene_files_parse_their_defaults():
    names = sorted(p.stem for p in SCENES_DIR.glob("*.xml"))
    assert {"marschner_lobb", "lobster", "engine", "foot"} <= set(names)
    for name in names:
        text = scene_path(name).read_text()
        if '<integrator type="opacorr"' not in text:  # volpath over opacorr_medium: no march
            assert '<default name="resolution"' in text, name
            continue
        for key in ("correction", "oversampling", "resolution", "sample_offset"):
            assert f'<default name="{key}"' in text, (name, key)


def test_ml_scene_is_the_default_scene(llvm):
    img = render(load_ml(correction="lacroute", oversampling=3))
    twin = render(mi.load_dict(default_scene(resolution=ML_RESOLUTION, correction="lacroute",
                                             oversampling=3)))
    np.testing.assert_array_equal(img, twin)


def test_ml_overrides_take_effect(llvm):
    scene = load_ml(correction="lacroute", oversampling=7, resolution=20,
                    termination_threshold=0.5)
    integrator = scene.integrator()
    assert (integrator.correction, integrator.oversampling) == ("lacroute", 7)
    assert integrator.termination_threshold == 0.5
    assert tuple(scene.sensors()[0].film().crop_size()) == (20, 20)


def test_ml_volume_is_the_sampled_function():
    path = ensure_marschner_lobb()
    data = read_vol(path)
    np.testing.assert_array_equal(data, marschner_lobb_grid(64, quantize=True))
    assert data.shape == (64, 64, 64) and 0 <= data.min() and data.max() <= 255


def test_ml_unit_render_matches_reference(llvm):
    scene = load_ml(correction="none", oversampling=1, termination_threshold=1)
    img = render(scene)
    origins, directions, shape = camera_rays(scene)
    integrator = scene.integrator()
    grid = R.Grid(read_vol(ensure_marschner_lobb()), volume_to_local(integrator.volume))
    want, _ = R.render_rays(grid, origins, directions, unit_step=integrator.unit_step,
                            max_value=integrator.max_value)
    np.testing.assert_allclose(img[..., 0], want.reshape(shape), atol=1e-5)
    assert integrator.unit_step == pytest.approx(2.0 / 64)


def test_fig7_ordering(llvm):
    """At 5x, no correction is clearly worse than lacroute and newman against the gold."""
    errors = {}
    for mode in ("none", "lacroute", "newman"):
        scene = load_ml(correction=mode, oversampling=5, termination_threshold=1)
        errors[mode] = render(scene)[..., 0]
    origins, directions, shape = camera_rays(scene)
    gold, _ = gold_intensity(origins, directions, unit_step=2.0 / 64, substeps=8)
    errors = {m: np.abs(v - gold.reshape(shape)).mean() for m, v in errors.items()}
    assert errors["none"] > 3 * errors["lacroute"]
    assert errors["none"] > 3 * errors["newman"]


def test_anisotropic_spacing_in_bounding_box(llvm, write_grid, tmp_path):
    """A lobster-like grid (301 x 324 x 56, spacing 1 : 1 : 1.4) keeps its aspect."""
    dims, spacing = (301, 324, 56), (1.0, 1.0, 1.4)
    extent = datasets.world_extent(dims, spacing)
    np.testing.assert_allclose(extent, [2 * 301 / 324, 2.0, 2 * 56 * 1.4 / 324])
    text = scene_path("lobster").read_text()
    assert " ".join(f"{e:.6g}" for e in extent) in text
    # The same transform on a small stand-in volume: bbox and unit step follow the spacing.
    path = write_grid(np.ones((4, 6, 5), np.float32))
    scene_file = tmp_path / "aniso.xml"
    scene_file.write_text(text.replace("$volume", str(path)))
    integrator = mi.load_file(str(scene_file), resolution=8).integrator()
    bbox = integrator.volume.bbox()
    size = np.array([bbox.max[i] - bbox.min[i] for i in range(3)])
    np.testing.assert_allclose(size, extent, rtol=1e-5)  # the XML stores 6 digits
    assert integrator.unit_step == pytest.approx(min(extent / np.array([5, 6, 4])))


def test_lobster_scene_renders_when_data_present(llvm):
    try:
        datasets.data_dir()
    except datasets.DataError as e:
        pytest.skip(str(e))
    subprocess.run([sys.executable, "scripts/make_volumes.py", "lobster"], check=True,
                   cwd=SCENES_DIR.parent, capture_output=True)
    scene = mi.load_file(str(scene_path("lobster")), resolution=32, oversampling=2)
    img = render(scene)
    assert np.isfinite(img).all() and img[..., 3].max() > 0.5
    bbox = scene.integrator().volume.bbox()
    np.testing.assert_allclose(bbox.max[2] - bbox.min[2], 2 * 56 * 1.4 / 324, rtol=1e-5)


# ----------------------------------------------------------------------------- datasets


@pytest.mark.parametrize(("dtype", "order"), [("uint8", "little"), ("uint16", "big"),
                                              ("int16", "little"), ("float32", "big")])
def test_load_raw_roundtrip(tmp_path, rng, dtype, order):
    data = (rng.random((3, 4, 5)) * 200).astype(dtype)
    path = tmp_path / "v.raw"
    data.astype(np.dtype(dtype).newbyteorder("<" if order == "little" else ">")).tofile(path)
    got = datasets.load_raw(path, (5, 4, 3), dtype, order)
    np.testing.assert_array_equal(got, data)


def test_load_raw_wrong_shape(tmp_path):
    path = tmp_path / "v.raw"
    np.zeros(59, np.uint8).tofile(path)
    with pytest.raises(VolumeError, match=r"truncated: it holds 59 bytes of data, dims "
                       r"\(5, 4, 3\) x uint8 \(1 bytes\) need 60 bytes; check dims and dtype"):
        datasets.load_raw(path, (5, 4, 3))


def test_missing_data_folder_is_a_clear_error(tmp_path):
    with pytest.raises(datasets.DataError, match=r"data folder .* does not exist.*--data-dir"):
        datasets.load_dataset("engine", tmp_path / "nowhere")
    result = subprocess.run([sys.executable, "scripts/make_volumes.py", "engine", "--force",
                             "--data-dir", str(tmp_path / "nowhere")], cwd=SCENES_DIR.parent,
                            capture_output=True, text=True)
    assert result.returncode == 2 and "data folder" in result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_dataset():
    with pytest.raises(ValueError, match=r"unknown dataset 'carp'; known: lobster"):
        datasets.load_dataset("carp")


@pytest.fixture
def shared_data():
    try:
        return datasets.data_dir()
    except datasets.DataError as e:
        pytest.skip(str(e))


def test_other_formats_match_their_raw_twins(shared_data, llvm):
    """Each format in ../shared/data decodes to the same voxels as the raw file derived from
    it (SOURCES.md): NRRD, .dat, SLC (RLE), KVS.js and the engine's PNG stack."""
    raw = {name: datasets.load_dataset(name)[0] for name in ("nucleon", "hydrogen", "neghip",
                                                            "lobster_small", "engine")}
    for header in ("nucleon/nucleon.nrrd", "nucleon/nucleon.vvd"):
        np.testing.assert_array_equal(load_volume(shared_data / header).data, raw["nucleon"])
    np.testing.assert_array_equal(load_volume(shared_data / "hydrogen/hydrogenatom.dat").data,
                                  raw["hydrogen"])
    slc, spacing = datasets.load_slc(shared_data / "neghip/neghip.slc")
    np.testing.assert_array_equal(slc, raw["neghip"])
    assert spacing == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(
        datasets.load_js_scalars(shared_data / "lobster/LobsterData.js"), raw["lobster_small"])
    stack = datasets.load_png_stack(shared_data / "engine/slices")
    # SOURCES.md's alignment of the inviwo stack to the volvis layout
    aligned = np.roll(stack[:, ::-1, :][73:201], -1, axis=2)
    np.testing.assert_array_equal(aligned, raw["engine"])
