"""Bad input: each a clear error that names the parameter, never a NaN image or an abort."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import scene_dict, volume_dict


def load(volume, **kw):
    return mi.load_dict(scene_dict(volume, **kw))


@pytest.fixture
def good_volume(write_grid):
    return volume_dict(write_grid(np.full((4, 4, 4), 100.0)))


@pytest.mark.parametrize(
    ("params", "pattern"),
    [
        ({"correction": "bogus"}, r"unknown correction 'bogus'; allowed values: none, lacroute"),
        ({"transfer": "rainbow"}, r"unknown transfer 'rainbow'; allowed values: gray"),
        ({"scene_light": "mirror"},
         r"unknown scene_light 'mirror'; allowed values: paths, composite"),
        ({"oversampling": 0}, r"'oversampling' must be an integer >= 1"),
        ({"oversampling": -3}, r"'oversampling' must be an integer >= 1"),
        ({"oversampling": 2.5}, r"'oversampling' must be an integer >= 1"),
        ({"oversampling": True}, r"'oversampling' must be an integer >= 1"),
        ({"unit_step": 0.0}, r"'unit_step' must be a finite length > 0"),
        ({"unit_step": -0.1}, r"'unit_step' must be a finite length > 0"),
        ({"sample_offset": 1.0}, r"'sample_offset' must lie in \[0, 1\)"),
        ({"sample_offset": -0.1}, r"'sample_offset' must lie in \[0, 1\)"),
        ({"max_value": 0.0}, r"'max_value' must be a finite value > 0"),
        ({"termination_threshold": 0.0}, r"'termination_threshold' must lie in \(0, 1\]"),
        ({"termination_threshold": 1.5}, r"'termination_threshold' must lie in \(0, 1\]"),
    ],
)
def test_bad_parameter(llvm, good_volume, params, pattern):
    with pytest.raises(Exception, match=pattern):
        load(good_volume, **params)


def test_missing_volume(llvm):
    with pytest.raises(Exception, match=r"parameter 'volume' is required"):
        mi.load_dict({"type": "opacorr"})


def test_volume_of_wrong_kind(llvm):
    with pytest.raises(Exception, match=r"parameter 'volume' must be a gridvolume"):
        mi.load_dict({"type": "opacorr", "volume": {"type": "constvolume"}})


def test_missing_volume_file(llvm, tmp_path):
    with pytest.raises(Exception, match=r"volume.*does not exist"):
        load(volume_dict(tmp_path / "nowhere.vol"))


#: Mitsuba's own gridvolume loader reports a bad .vol file: the node and the plugin, then why.
GRIDVOLUME_FAILED = r'At dictionary node "(integrator\.)?volume": failed to instantiate ' \
                    r'volume plugin of ' \
                    r'type "gridvolume": '


@pytest.mark.parametrize(("content", "why"), [
    (b"", r'"[^"]*corrupt\.vol": read 0 out of 3 bytes'),
    (b"VOL\x03garbage", r"\[VolumeGrid\] Wrong type"),
    (b"not a volume at all", r"\[VolumeGrid\] Invalid volume file!"),
])
def test_corrupt_volume_file(llvm, tmp_path, content, why):
    path = tmp_path / "corrupt.vol"
    path.write_bytes(content)
    with pytest.raises(RuntimeError, match=GRIDVOLUME_FAILED + why):
        load(volume_dict(path))


def test_truncated_volume_file(llvm, write_grid, tmp_path):
    path = write_grid(np.ones((4, 4, 4)))
    truncated = tmp_path / "truncated.vol"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(RuntimeError,
                       match=GRIDVOLUME_FAILED + r'"[^"]*truncated\.vol": read 0 out of'):
        load(volume_dict(truncated))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_grid(llvm, tmp_path, bad):
    data = np.ones((4, 4, 4), np.float32)
    data[1, 2, 3] = bad
    path = tmp_path / "nan.vol"
    # write_vol refuses non-finite data, so write the file the way other tools would
    mi.VolumeGrid(data[..., None]).write(str(path))
    message = r"'volume' holds 1 NaN/Inf values \(first at z=1, y=2, x=3\)"
    with pytest.raises(Exception, match=message):
        load(volume_dict(path))


def test_multichannel_grid(llvm, tmp_path):
    path = tmp_path / "rgb.vol"
    mi.VolumeGrid(np.ones((4, 4, 4, 3), np.float32)).write(str(path))
    with pytest.raises(Exception, match=r"'volume' must hold a single-channel grid"):
        load(volume_dict(path))


def test_unknown_parameter_is_rejected(llvm, good_volume):
    with pytest.raises(Exception, match=r"(?s)unreferenced property.*\"oversampl\""):
        load(good_volume, oversampl=5)


def test_opacities_above_one_are_clamped(llvm, write_grid):
    """A max_value below the data (a > 1 from a bad transfer function) gives a finite image."""
    scene = load(volume_dict(write_grid(np.full((4, 4, 4), 200.0))), max_value=50.0,
                 correction="newman", oversampling=5)
    img = np.array(mi.render(scene))
    assert np.all(np.isfinite(img)) and img.max() <= 1.0 + 1e-6


def test_a_gradient_table_beyond_one_array_is_one_line(llvm):
    """A 1024^3 float32 gridvolume's 'grid' table (4 floats a voxel) exceeds Dr.Jit's 2^32
    entries: one line with the ways out, not a Dr.Jit traceback (the check, not a 4 GiB grid)."""
    from mi_opacorr.grid import check_table_size

    check_table_size(2**30 - 1)  # 1023.99...^3: fits
    with pytest.raises(ValueError, match=r"parameter 'gradient'.*opacorr_grid.*'sample'"):
        check_table_size(2**30)
