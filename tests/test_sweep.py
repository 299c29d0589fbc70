"""`mi-opacorr sweep`: grid of scene parameters, metrics table, resume, user errors."""

from __future__ import annotations

import csv
import subprocess
import sys

import mitsuba as mi
import numpy as np
import pytest

from mi_opacorr.gold import gold_intensity
from mi_opacorr.scenes import camera_rays, ensure_marschner_lobb, scene_path

EXPERIMENT = """
[sweep]
name = "mini"
scenes = ["{scene}"]
reference = "gold"

[fixed]
resolution = 12
termination_threshold = 1

[parameters]
correction = ["none", "lacroute"]
oversampling = [1, 3]
"""


def sweep(path, *extra):
    return subprocess.run([sys.executable, "-m", "mi_opacorr", "sweep", str(path), *extra],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture
def experiment(tmp_path):
    ensure_marschner_lobb()
    path = tmp_path / "exp.toml"
    path.write_text(EXPERIMENT.format(scene=scene_path("marschner_lobb")))
    return path


def test_sweep_writes_metrics_and_resumes(llvm, experiment, tmp_path):
    result = sweep(experiment)
    assert result.returncode == 0, result.stderr
    assert "[4/4]" in result.stdout and "ETA" in result.stdout
    metrics = tmp_path / "sweeps" / "mini" / "metrics.csv"
    rows = list(csv.DictReader(open(metrics)))
    assert len(rows) == 4
    assert {(r["correction"], r["oversampling"]) for r in rows} == {
        ("none", "1"), ("none", "3"), ("lacroute", "1"), ("lacroute", "3")}
    # one cell against a direct render and the gold standard
    scene = mi.load_file(str(scene_path("marschner_lobb")), resolution=12, correction="none",
                         oversampling=3, termination_threshold=1)
    origins, directions, shape = camera_rays(scene)
    gold, _ = gold_intensity(origins, directions, unit_step=2 / 64, substeps=32)
    want = np.abs(np.asarray(mi.render(scene))[..., 0] - gold.reshape(shape)).mean()
    row = next(r for r in rows if (r["correction"], r["oversampling"]) == ("none", "3"))
    assert float(row["mean_abs_error"]) == pytest.approx(want, rel=1e-4)
    assert (metrics.parent / f"{row['cell']}.exr").exists()
    # resume: nothing is rendered again, the table is unchanged
    again = sweep(experiment)
    assert again.returncode == 0 and "4 already done" in again.stdout
    assert "[1/" not in again.stdout
    assert len(list(csv.DictReader(open(metrics)))) == 4


@pytest.mark.parametrize(("text", "message"), [
    ("[sweep]\nscenes = ['{scene}']\n[parameters]\nbogus = [1, 2]\n",
     "declares no parameter 'bogus'"),
    ("[sweep]\nscenes = ['nowhere.xml']\n", "scene file not found"),
    ("[sweep\n", "invalid TOML"),
    ("[sweep]\nscenes = ['{scene}']\n[parameters]\ncorrection = []\n",
     "parameters.correction must be a non-empty list"),
    ("[sweep]\nscenes = ['{scene}']\n[parameters]\ncorrection = ['magic']\n",
     "unknown correction 'magic'"),
])
def test_sweep_user_errors(llvm, tmp_path, text, message):
    ensure_marschner_lobb()
    path = tmp_path / "bad.toml"
    path.write_text(text.format(scene=scene_path("marschner_lobb")))
    result = sweep(path)
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def spec_dict(scene, **sweep_keys) -> dict:
    return {"sweep": {"name": "api", "scenes": [str(scene)], **sweep_keys},
            "fixed": {"resolution": 10, "termination_threshold": 1},
            "parameters": {"oversampling": [1, 2]},
            "cells": [{"correction": "lacroute", "oversampling": 1, "jitter": True,
                       "spp": 4}]}


def test_sweep_api_interleaved_cells_spp_and_rendered_reference(llvm, tmp_path):
    """The Python API with a dict: product + extra cells, spp as a render argument,
    interleaved timing with repeats, and a reference rendered with overriding parameters."""
    from mi_opacorr.sweep import read_metrics, run

    scene = ensure_marschner_lobb() and scene_path("marschner_lobb")
    reference = {"correction": "lacroute", "oversampling": 8, "sample_offset": 0.0,
                 "jitter": False, "spp": 1}
    folder = run(spec_dict(scene, timing="interleaved", repeats=2, reference=reference),
                 out=tmp_path, log=lambda _: None)
    rows = read_metrics(folder)
    assert [(r["oversampling"], r["spp"], r["jitter"]) for r in rows] == [
        ("1", "", ""), ("2", "", ""), ("1", "4", "True")]
    assert all(float(r["time_min_s"]) <= float(r["time_s"]) <= float(r["time_max_s"])
               for r in rows)
    ref = np.asarray(mi.render(mi.load_file(str(scene), resolution=10, termination_threshold=1,
                                            correction="lacroute", oversampling=8,
                                            sample_offset=0.0)))[..., 0]
    jittered = np.asarray(mi.render(mi.load_file(str(scene), resolution=10,
                                                 termination_threshold=1,
                                                 correction="lacroute", oversampling=1,
                                                 jitter="true"),
                                    spp=4))[..., 0]
    assert float(rows[2]["mean_abs_error"]) == pytest.approx(np.abs(jittered - ref).mean(),
                                                             rel=1e-4)


def test_sweep_on_ray_matches_local(llvm, tmp_path):
    """The Ray backend (optional extra) renders the same images and errors as local."""
    pytest.importorskip("ray")
    from mi_opacorr.sweep import read_metrics, run

    scene = ensure_marschner_lobb() and scene_path("marschner_lobb")
    local = read_metrics(run(spec_dict(scene), out=tmp_path / "local", log=lambda _: None))
    remote = read_metrics(run(spec_dict(scene), out=tmp_path / "ray", backend="ray",
                              log=lambda _: None))
    assert [r["cell"] for r in remote] != [] and sorted(r["cell"] for r in remote) == sorted(
        r["cell"] for r in local)
    by_cell = {r["cell"]: r for r in local}
    for r in remote:
        assert r["mean_abs_error"] == by_cell[r["cell"]]["mean_abs_error"]


@pytest.mark.parametrize(("keys", "message"), [
    ({"timing": "interleaved", "backend": "ray"}, "needs backend 'local'"),
    ({"backend": "spark"}, "sweep.backend must be one of local, ray"),
    ({"timing": "sometimes"}, "sweep.timing must be one of warm, interleaved"),
    ({"repeats": 0}, "sweep.repeats must be an integer >= 1"),
    ({"speed": "fast"}, "unknown key sweep.speed"),
])
def test_sweep_settings_errors(llvm, tmp_path, keys, message):
    from mi_opacorr.sweep import SweepError, run

    with pytest.raises(SweepError, match=message):
        run(spec_dict(scene_path("marschner_lobb"), **keys), out=tmp_path, log=lambda _: None)


def test_sweep_ray_backend_without_ray_is_one_clear_line(llvm, experiment, tmp_path):
    """Ray is an optional extra: without it (here a stub package that fails to import),
    --backend ray is a user error naming the fix, not a traceback."""
    import os

    stub = tmp_path / "stub" / "ray"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ImportError('no ray here')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(stub.parent), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-m", "mi_opacorr", "sweep", str(experiment),
                             "--backend", "ray"], capture_output=True, text=True, timeout=300,
                            env=env)
    assert result.returncode == 2
    assert "backend 'ray' needs Ray" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
