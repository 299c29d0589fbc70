"""Self-shadowing of the shaded transfer function (mi_opacorr.self_shadows): ``exact``
against the float64 twin's march toward each light, the light volume's error against
``exact`` bounded, ``off`` tracing today's kernel, bad input in one line."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import march_kernel, render, scene_dict, volume_dict
from test_shading import (
    LIGHT_TRAVEL,
    SHADED_ATOL,
    light,
    reference_shaded,
    shaded_scene,
)

from mi_opacorr import twin as R

POINT_POSITION, POINT_INTENSITY = [0.5, 1.5, 2.0], [4.0, 3.0, 2.0]

#: The light volume at half the resolution against ``exact`` on smooth data (the mean of
#: the image's absolute difference over its mean; the issue's goal is 0.005 absolute).
LIGHT_VOLUME_MEAN_ERROR = 0.005


def point_light() -> dict:
    return {"type": "point", "position": POINT_POSITION,
            "intensity": {"type": "rgb", "value": POINT_INTENSITY}}


@pytest.mark.parametrize(("mode", "n", "step"), [("lacroute", 2, 1.0), ("newman", 3, 1.0),
                                                 ("lacroute", 1, 0.5)])
def test_exact_self_shadows_match_the_twin(llvm, write_grid, rng, mode, n, step):
    scene, data = shaded_scene(write_grid, rng, correction=mode, oversampling=n,
                               self_shadows="exact", shadow_step=step,
                               emitters=[light(irradiance=[1.0, 0.9, 0.8]), point_light()])
    params = R.Shading(lights=[(LIGHT_TRAVEL, [1.0, 0.9, 0.8])],
                       point_lights=[(POINT_POSITION, POINT_INTENSITY)], shadow_step=step)
    want, opacity = reference_shaded(scene, data, params, correction=mode, oversampling=n)
    unshadowed, _ = reference_shaded(scene, data, R.Shading(
        lights=params.lights, point_lights=params.point_lights), correction=mode,
        oversampling=n)
    assert np.abs(want - unshadowed).max() > 0.05  # the shadows matter
    img = render(scene)
    np.testing.assert_allclose(img[..., :3], want, atol=SHADED_ATOL)
    np.testing.assert_allclose(img[..., 3], opacity, atol=SHADED_ATOL)


def smooth_blob(shape=(24, 24, 24)) -> np.ndarray:
    z, y, x = np.meshgrid(*(np.linspace(-1.0, 1.0, n) for n in shape), indexing="ij")
    return (120.0 * np.exp(-2.5 * (x**2 + y**2 + z**2))).astype(np.float32)


def sun_lit_blob(path, mode: str, oversampling: int) -> np.ndarray:
    """RGB of the smooth blob at ``path``, shaded, lacroute, lit by one sun."""
    d = scene_dict(volume_dict(path), width=24, height=24, transfer="shaded",
                   correction="lacroute", oversampling=oversampling,
                   termination_threshold=1.0, self_shadows=mode)
    d["sun"] = light([0.5, -0.4, -1.0])
    return render(mi.load_dict(d))[..., :3]


def test_light_volume_is_near_exact(llvm, write_grid):
    path = write_grid(smooth_blob())
    images = {mode: sun_lit_blob(path, mode, 2) for mode in ("off", "exact", "light_volume")}
    error = np.abs(images["light_volume"] - images["exact"]).mean()
    shadow = np.abs(images["off"] - images["exact"]).mean()
    assert shadow > 10 * error  # the shadow is much larger than the light volume's error
    assert error / images["exact"].mean() < LIGHT_VOLUME_MEAN_ERROR
    np.testing.assert_allclose(images["light_volume"][..., :3].mean(),
                               images["exact"].mean(), rtol=0.01)


def test_light_volume_once_a_step_is_near_a_lookup_a_sample(llvm, write_grid, monkeypatch):
    """The light volume looked up once a unit step (at its N samples' middle) against a
    lookup at every sample: another image (N = 3), far closer to it than either is to
    ``exact``."""
    from mi_opacorr import self_shadows as S

    path = write_grid(smooth_blob())
    images = {}
    for name, mode, once in (("exact", "exact", True), ("step", "light_volume", True),
                             ("sample", "light_volume", False)):
        monkeypatch.setattr(S, "LOOKUP_ONCE_A_STEP", once)
        images[name] = sun_lit_blob(path, mode, 3)
    apart = np.abs(images["step"] - images["sample"]).mean()
    error = np.abs(images["sample"] - images["exact"]).mean()
    assert 0.0 < apart < 0.5 * error, (apart, error)


def lattice_transmittance(p: np.ndarray) -> np.ndarray:
    """A smooth stand-in for the march toward the light: world points -> T in [0, 1]."""
    return np.exp(-((p[..., 0] - 0.3) ** 2 + 2.0 * p[..., 1] ** 2 + 0.5 * p[..., 2]))


@pytest.mark.parametrize("table", ["faces", "texture"])
@pytest.mark.parametrize("shape", [(9, 6, 7), (1, 5, 2)])
def test_light_volume_lookup_matches_the_twin(llvm, write_grid, monkeypatch, table, shape):
    """Both stores of the light lattice (16-bit face words; the float texture of the grids
    too large for them) against the float64 twin's clamped cell-centred trilinear lookup
    of the same lattice, inside the box and beyond its outer points, axes of 1 and 2
    points included."""
    from mi_opacorr import self_shadows as S

    if table == "texture":
        monkeypatch.setattr(S, "LIGHT_FACE_WORDS_MAX_BYTES", 0)
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(np.ones(shape, np.float32))),
                                    transfer="shaded"))
    grid = scene.integrator().grid

    def transmittance(ray):
        p = np.stack([np.asarray(c, np.float64) for c in ray.o], axis=-1)
        return mi.Float(lattice_transmittance(p).astype(np.float32))

    volume = S.LightVolume(grid, (0.0, 0.0, 1.0), transmittance)
    assert (volume.faces is None) == (table == "texture")
    m = volume.resolution
    local = (np.stack(np.meshgrid(*(np.arange(k) for k in m), indexing="ij"), -1) + 0.5) / m
    to_world = np.linalg.inv(grid.to_local)
    lattice = lattice_transmittance(local @ to_world[:3, :3].T + to_world[:3, 3])
    n = np.array(grid.resolution, np.float64)
    g = np.random.default_rng(2).uniform(-1.5, n + 0.5, (4000, 3))  # voxel centres at integers
    want = R.Grid(lattice.transpose(2, 1, 0), grid.to_local).trilinear((g + 0.5) / n)
    got = np.asarray(volume.lookup(mi.Point3f(*(mi.Float(g[:, a]) for a in range(3)))))
    # 16-bit fields: half a unit of 2^-16 off, besides float32 rounding
    np.testing.assert_allclose(got, want, atol=1e-5 if table == "faces" else 2e-6)


def test_light_volume_follows_the_transfer_function(llvm, write_grid):
    d = scene_dict(volume_dict(write_grid(smooth_blob((12, 12, 12)))), width=12, height=12,
                   transfer="shaded", termination_threshold=1.0, self_shadows="light_volume")
    d["sun"] = light([0.5, -0.4, -1.0])
    scene = mi.load_dict(d)
    before = render(scene)
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("max_value"))
    params[key] = float(params[key][0]) * 4.0  # a quarter of the opacity
    params.update()
    d["integrator"]["max_value"] = float(params[key][0])
    np.testing.assert_allclose(render(scene), render(mi.load_dict(d)), atol=1e-6)
    assert np.abs(render(scene) - before).max() > 0.01


def test_off_traces_the_same_kernel(llvm, write_grid):
    scenes = [shaded_scene(write_grid, np.random.default_rng(7), sensor="orthographic", **kw)[0]
              for kw in ({}, {"self_shadows": "off"})]
    assert march_kernel(scenes[0])["hash"] == march_kernel(scenes[1])["hash"]


def test_self_shadows_of_a_gray_transfer_is_one_line(llvm, write_grid, rng):
    data = rng.random((4, 4, 4)).astype(np.float32)
    with pytest.raises(Exception, match=r"self_shadows 'exact' shades the samples of transfer "
                                        r"'shaded' only; set transfer = shaded"):
        mi.load_dict(scene_dict(volume_dict(write_grid(data)), self_shadows="exact"))


class Lines(mi.Appender):
    """Mitsuba's log lines of a block (warnings and worse)."""

    def __init__(self) -> None:
        super().__init__()
        self.lines = []

    def append(self, level, text) -> None:
        if level >= mi.LogLevel.Warn:
            self.lines.append(text)

    def log_progress(self, *args) -> None:
        pass


def test_self_shadows_without_a_delta_light_is_one_line(llvm, write_grid):
    """An environment light lights the surfaces only: a shaded, self-shadowed volume gets
    the ambient term, and one warning says so, naming the emitter and the fix."""
    d = scene_dict(volume_dict(write_grid(smooth_blob((8, 8, 8)))), width=8, height=8,
                   transfer="shaded", self_shadows="light_volume")
    d["sky"] = {"type": "constant"}
    logger = mi.logger()
    lines = Lines()
    logger.add_appender(lines)
    try:
        render(mi.load_dict(d))
    finally:
        logger.remove_appender(lines)
    said = [line for line in lines.lines if "opacorr" in line]
    assert len(said) == 1, lines.lines
    assert "ConstantBackgroundEmitter" in said[0] and "self_shadows 'light_volume'" in said[0]
    assert "add a directional emitter" in said[0] and "\n" not in said[0].strip()
