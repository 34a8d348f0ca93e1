"""Tests of tissuecarto.io.volumes: reading TIFF/OME-TIFF/ImageJ/HDF5/Zarr, normalization,
subsampling."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from tissuecarto.errors import VolumeFormatError
from tissuecarto.io.volumes import Volume, normalize_quantiles, read_volume, subsample


def _stack(shape, seed=0, dtype=np.uint16):
    rng = np.random.default_rng(seed)
    return (rng.random(shape) * 1000).astype(dtype)


def _imagej(path, data, axes, vz=2.0, vy=0.5, vx=0.25, unit="um"):
    tifffile.imwrite(path, data, imagej=True, resolution=(1 / vx, 1 / vy),
                     metadata={"axes": axes, "spacing": vz, "unit": unit})


# ----------------------------------------------------------------------------- TIFF
def test_imagej_zyx_voxel_size(tmp_path):
    data = _stack((5, 6, 7))
    _imagej(tmp_path / "a.tif", data, "ZYX")
    vol = read_volume(tmp_path / "a.tif")
    assert vol.data.shape == (1, 5, 6, 7) and vol.data.dtype == np.uint16
    np.testing.assert_array_equal(vol.data[0], data)
    np.testing.assert_allclose(vol.voxel_size, (2.0, 0.5, 0.25))
    assert vol.metadata["format"] == "imagej-tiff" and vol.metadata["voxel_size_from"] == "metadata"


def test_imagej_hyperstack_time_and_channels(tmp_path):
    data = _stack((3, 4, 2, 6, 5))  # TZCYX
    _imagej(tmp_path / "h.tif", data, "TZCYX", unit="micron")
    vol = read_volume(tmp_path / "h.tif", time=1)
    assert vol.data.shape == (2, 4, 6, 5)
    np.testing.assert_array_equal(vol.data, np.moveaxis(data[1], 1, 0))
    assert vol.metadata["time"] == 1
    with pytest.raises(VolumeFormatError, match=r"h\.tif.*3 time points"):
        read_volume(tmp_path / "h.tif")
    with pytest.raises(VolumeFormatError, match="out of range"):
        read_volume(tmp_path / "h.tif", time=7)


def test_millimetre_unit_is_converted(tmp_path):
    _imagej(tmp_path / "mm.tif", _stack((3, 4, 4)), "ZYX", vz=0.002, vy=0.001, vx=0.001,
            unit="mm")
    np.testing.assert_allclose(read_volume(tmp_path / "mm.tif").voxel_size, (2.0, 1.0, 1.0))


def test_ome_tiff(tmp_path):
    data = _stack((2, 4, 5, 6))  # CZYX
    tifffile.imwrite(tmp_path / "o.ome.tif", data, ome=True,
                     metadata={"axes": "CZYX", "PhysicalSizeX": 0.3, "PhysicalSizeY": 0.4,
                               "PhysicalSizeZ": 1.5})
    vol = read_volume(tmp_path / "o.ome.tif")
    assert vol.data.shape == (2, 4, 5, 6)
    np.testing.assert_array_equal(vol.data, data)
    np.testing.assert_allclose(vol.voxel_size, (1.5, 0.4, 0.3))
    assert vol.metadata["format"] == "ome-tiff"


def test_plain_tiff_needs_voxel_size(tmp_path):
    data = _stack((4, 5, 6)).astype(np.float64)
    tifffile.imwrite(tmp_path / "p.tif", data)
    with pytest.raises(VolumeFormatError, match=r"p\.tif: no voxel size"):
        read_volume(tmp_path / "p.tif")
    vol = read_volume(tmp_path / "p.tif", voxel_size=(1, 2, 3))
    assert vol.voxel_size == (1.0, 2.0, 3.0)
    assert vol.data.dtype == np.float32  # float64 becomes float32
    assert vol.metadata["voxel_size_from"] == "argument"


def test_axes_argument_reorders(tmp_path):
    data = _stack((4, 3, 5, 6))  # stored as Z C Y X but written without axes metadata
    tifffile.imwrite(tmp_path / "q.tif", data)
    vol = read_volume(tmp_path / "q.tif", axes="ZCYX", voxel_size=1.0)
    np.testing.assert_array_equal(vol.data, np.moveaxis(data, 1, 0))
    with pytest.raises(VolumeFormatError, match="axes"):
        read_volume(tmp_path / "q.tif", axes="ZYX", voxel_size=1.0)
    with pytest.raises(VolumeFormatError, match="TCZYX"):
        read_volume(tmp_path / "q.tif", axes="ZQYX", voxel_size=1.0)


def test_override_keeps_file_value_in_metadata(tmp_path):
    _imagej(tmp_path / "a.tif", _stack((3, 4, 4)), "ZYX")
    vol = read_volume(tmp_path / "a.tif", voxel_size=(1, 1, 1))
    assert vol.voxel_size == (1.0, 1.0, 1.0)
    np.testing.assert_allclose(vol.metadata["file_voxel_size"], (2.0, 0.5, 0.25))


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(VolumeFormatError, match="no such file"):
        read_volume(tmp_path / "none.tif")
    (tmp_path / "x.xyz").write_text("hello")
    with pytest.raises(VolumeFormatError, match=r"x\.xyz.*unknown volume format"):
        read_volume(tmp_path / "x.xyz")
    (tmp_path / "bad.tif").write_bytes(b"not a tiff at all")
    with pytest.raises(VolumeFormatError, match=r"bad\.tif: cannot read"):
        read_volume(tmp_path / "bad.tif")


# ----------------------------------------------------------------------------- HDF5 / Zarr
def test_hdf5_ilastik_axistags(tmp_path):
    h5py = pytest.importorskip("h5py")
    data = _stack((4, 5, 6, 2)).astype(np.float32)  # zyxc, as ilastik exports
    tags = ('{"axes": [{"key": "z", "typeFlags": 2, "resolution": 2.0}, {"key": "y", '
            '"typeFlags": 2, "resolution": 0.5}, {"key": "x", "typeFlags": 2, "resolution": '
            '0.5}, {"key": "c", "typeFlags": 1, "resolution": 0}]}')
    with h5py.File(tmp_path / "p.h5", "w") as f:
        ds = f.create_dataset("exported_data", data=data)
        ds.attrs["axistags"] = tags
        f.create_dataset("other", data=np.zeros(3))
    vol = read_volume(tmp_path / "p.h5")
    assert vol.data.shape == (2, 4, 5, 6)
    np.testing.assert_array_equal(vol.data, np.moveaxis(data, -1, 0))
    np.testing.assert_allclose(vol.voxel_size, (2.0, 0.5, 0.5))


def test_hdf5_dataset_choice(tmp_path):
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f.create_dataset("a", data=_stack((3, 4, 5)))
        g = f.create_group("g")
        ds = g.create_dataset("b", data=_stack((3, 4, 5), seed=1))
        ds.attrs["element_size_um"] = [1.0, 0.5, 0.5]
    with pytest.raises(VolumeFormatError, match=r"m\.h5: holds 2 datasets"):
        read_volume(tmp_path / "m.h5")
    vol = read_volume(tmp_path / "m.h5", dataset="g/b")
    np.testing.assert_allclose(vol.voxel_size, (1.0, 0.5, 0.5))
    np.testing.assert_array_equal(vol.data[0], _stack((3, 4, 5), seed=1))
    with pytest.raises(VolumeFormatError, match="no dataset 'zz'"):
        read_volume(tmp_path / "m.h5", dataset="zz")


def test_ome_zarr(tmp_path):
    zarr = pytest.importorskip("zarr")
    data = _stack((2, 3, 4, 5, 6))  # TCZYX
    root = zarr.open_group(str(tmp_path / "v.zarr"), mode="w")
    root.create_array("0", data=data)
    root.attrs["multiscales"] = [{
        "version": "0.4",
        "axes": [{"name": "t", "type": "time"}, {"name": "c", "type": "channel"},
                 {"name": "z", "type": "space", "unit": "micrometer"},
                 {"name": "y", "type": "space", "unit": "micrometer"},
                 {"name": "x", "type": "space", "unit": "nanometer"}],
        "datasets": [{"path": "0", "coordinateTransformations": [
            {"type": "scale", "scale": [1.0, 1.0, 2.0, 0.5, 250.0]}]}],
    }]
    vol = read_volume(tmp_path / "v.zarr", time=1)
    assert vol.data.shape == (3, 4, 5, 6)
    np.testing.assert_array_equal(vol.data, data[1])
    np.testing.assert_allclose(vol.voxel_size, (2.0, 0.5, 0.25))
    assert vol.metadata["format"] == "ome-zarr"


def test_plain_zarr_array(tmp_path):
    zarr = pytest.importorskip("zarr")
    data = _stack((4, 5, 6))
    zarr.save_array(str(tmp_path / "a.zarr"), data)
    vol = read_volume(tmp_path / "a.zarr", voxel_size=0.5)
    np.testing.assert_array_equal(vol.data[0], data)
    assert vol.voxel_size == (0.5, 0.5, 0.5)


# ----------------------------------------------------------------------------- processing
def test_volume_validation():
    with pytest.raises(ValueError, match="positive"):
        Volume(np.zeros((2, 2, 2)), voxel_size=(1, 0, 1))
    with pytest.raises(ValueError, match=r"\(c, z, y, x\)"):
        Volume(np.zeros((2, 2)), voxel_size=1)
    v = Volume(np.zeros((2, 3, 4)), voxel_size=(1, 2, 3), origin=(1, 1, 1))
    np.testing.assert_allclose(v.to_voxels([[1, 3, 7]]), [[0, 1, 2]])
    np.testing.assert_allclose(v.extent, (2, 6, 12))


def test_normalize_quantiles_shares_limits():
    rng = np.random.default_rng(0)
    a = Volume(np.stack([rng.normal(100, 10, (8, 8, 8)), rng.normal(5, 1, (8, 8, 8))]), 1.0)
    na, lim = normalize_quantiles(a, (0.05, 0.95))
    assert lim.shape == (2, 2)
    for c in range(2):
        np.testing.assert_allclose(lim[c], np.quantile(a.data[c], (0.05, 0.95)), rtol=1e-5)
        frac_top = np.mean(na.data[c] >= 1.0)
        assert 0.04 <= frac_top <= 0.06
    assert na.data.min() == 0.0 and na.data.max() == 1.0
    b = a.replace(data=a.data * 2)
    nb, lim_b = normalize_quantiles(b, limits=lim, clip=False)
    np.testing.assert_array_equal(lim_b, lim)
    expect = (b.data[0] - lim[0, 0]) / (lim[0, 1] - lim[0, 0])
    np.testing.assert_allclose(nb.data[0], expect, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="limits must have shape"):
        normalize_quantiles(a, limits=np.zeros((3, 2)))


def test_subsample_block_mean_and_positions():
    idx = np.indices((6, 8, 9), dtype=np.float64)
    vs = np.array([2.0, 1.0, 0.5])
    lin = 0.5 * idx[0] * vs[0] + 0.25 * idx[1] * vs[1] - idx[2] * vs[2]  # linear in µm
    vol = Volume(lin.astype(np.float32), voxel_size=tuple(vs))
    sub = subsample(vol, (2, 2, 3))
    assert sub.shape == (3, 4, 3)
    np.testing.assert_allclose(sub.voxel_size, vs * [2, 2, 3])
    np.testing.assert_allclose(sub.data[0, 0, 0, 0], lin[:2, :2, :3].mean(), rtol=1e-6)
    # a linear field keeps its value at the same physical position
    from tissuecarto.projection import sample_trilinear

    pts = np.array([[3.0, 2.5, 1.75], [5.0, 4.5, 2.5]])
    for v in (vol, sub):
        got = sample_trilinear(v.data[0], v.to_voxels(pts).T)
        np.testing.assert_allclose(got, 0.5 * pts[:, 0] + 0.25 * pts[:, 1] - pts[:, 2],
                                   atol=1e-5)
    with pytest.raises(ValueError, match="larger than the volume"):
        subsample(vol, 10)
