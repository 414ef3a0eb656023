"""RasterSource: bands, scene-wide stretch, masks, metric geometry, view metadata, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from _scenes import write_scene
from affine import Affine
from rasterio.enums import ColorInterp
from rasterio.windows import Window

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.raster import RasterSource, sidecar_path

UTM_TR = Affine(0.5, 0, 500000, 0, -0.5, 2500000)


def _tif(path, data, crs="EPSG:32650", transform=UTM_TR, **kw):
    count, h, w = data.shape
    prof = dict(driver="GTiff", width=w, height=h, count=count, dtype=data.dtype, transform=transform, **kw)
    if crs:
        prof["crs"] = crs
    with rasterio.open(path, "w", **prof) as ds:
        ds.write(data)
    return path


def test_rgb_by_colour_interpretation_and_bands_argument(tmp_path):
    data = np.stack([np.full((64, 64), v, np.uint8) for v in (10, 20, 30, 40)])
    p = _tif(tmp_path / "a.tif", data)
    with rasterio.open(p, "r+") as ds:
        ds.colorinterp = [ColorInterp.blue, ColorInterp.green, ColorInterp.red, ColorInterp.undefined]
    with RasterSource(p) as src:
        assert src.bands == [3, 2, 1]
        rgb, valid = src.read(Window(0, 0, 32, 32))
        assert rgb.shape == (3, 32, 32) and rgb[:, 0, 0].tolist() == [30, 20, 10] and valid.all()
    with RasterSource(p, bands=[4, 1, 2]) as src:
        assert src.read(Window(0, 0, 8, 8))[0][:, 0, 0].tolist() == [40, 10, 20]


def test_single_band_replicated_and_resampled_read(tmp_path):
    data = np.arange(64 * 64, dtype=np.uint8).reshape(1, 64, 64)
    with RasterSource(_tif(tmp_path / "a.tif", data)) as src:
        assert src.bands == [1, 1, 1]
        rgb, valid = src.read(Window(0, 0, 64, 64), out_shape=(32, 32))
        assert rgb.shape == (3, 32, 32) and np.array_equal(rgb[0], rgb[2]) and valid.shape == (32, 32)


def test_sixteen_bit_stretch_is_scene_wide(tmp_path):
    rng = np.random.default_rng(0)
    data = rng.integers(1000, 5000, (3, 256, 256)).astype(np.uint16)
    data[:, :128, :128] = 1000  # a dark quarter: a per-tile stretch would brighten it
    with RasterSource(_tif(tmp_path / "a.tif", data)) as src:
        assert src.stretch is not None and all(s.high > s.low for s in src.stretch)
        dark, _ = src.read(Window(0, 0, 64, 64))
        assert dark.max() == 0.0  # at the scene's low percentile -> 0, not stretched locally
        bright, _ = src.read(Window(128, 128, 128, 128))
        assert 100 < bright.mean() < 160 and bright.max() == 255.0


def test_nodata_mask(tmp_path):
    data = np.full((3, 64, 64), 50, np.uint8)
    data[:, :, :32] = 0
    with RasterSource(_tif(tmp_path / "a.tif", data, nodata=0)) as src:
        _, valid = src.read(Window(0, 0, 64, 64))
        assert not valid[:, :32].any() and valid[:, 32:].all()
        assert src.has_mask


def test_geographic_crs_gets_local_utm_and_metric_gsd(tmp_path):
    t = write_scene(tmp_path / "g.tif", crs="EPSG:4326", gsd_m=0.6, n=0)
    with RasterSource(t.path) as src:
        assert src.crs.to_epsg() == 4326
        assert src.work_crs.to_epsg() == 32650  # lon 114 -> UTM zone 50N
        assert abs(src.gsd_xy_m[0] - 0.6) < 0.01 and abs(src.gsd_xy_m[1] - 0.6) < 0.01


def test_view_metadata_sources(tmp_path):
    data = np.zeros((3, 32, 32), np.uint8)
    p = _tif(tmp_path / "a.tif", data)
    with RasterSource(p) as src:
        assert not src.view_metadata().complete
    with rasterio.open(p, "r+") as ds:
        ds.update_tags(ns="IMD", **{"IMAGE_1.meanSatEl": "65.0", "IMAGE_1.meanSatAz": "123.5"})
    with RasterSource(p) as src:
        vm = src.view_metadata()
        assert vm.source == "IMD" and abs(vm.off_nadir_deg - 25.0) < 1e-9 and vm.sensor_azimuth_deg == 123.5
    with rasterio.open(p, "r+") as ds:
        ds.update_tags(MLSBRN_OFF_NADIR_DEG="18.0", MLSBRN_SENSOR_AZIMUTH_DEG="200")
    with RasterSource(p) as src:
        vm = src.view_metadata()
        assert vm.source == "tags" and vm.off_nadir_deg == 18.0 and vm.sensor_azimuth_deg == 200.0
    sidecar_path(p).write_text(json.dumps({"off_nadir_deg": 30, "sensor_azimuth_deg": 10}))
    with RasterSource(p) as src:
        vm = src.view_metadata()
        assert vm.source.startswith("sidecar") and vm.off_nadir_deg == 30.0 and vm.sensor_azimuth_deg == 10.0
    sidecar_path(p).write_text("{not json")
    with RasterSource(p) as src, pytest.raises(InputError, match="sidecar"):
        src.view_metadata()


def test_dimap_like_tags(tmp_path):
    p = _tif(tmp_path / "a.tif", np.zeros((3, 16, 16), np.uint8))
    with rasterio.open(p, "r+") as ds:
        ds.update_tags(
            ns="DIMAP",
            **{
                "Located_Geometric_Values.INCIDENCE_ANGLE": "21.5",
                "Located_Geometric_Values.AZIMUTH_ANGLE": "300.0",
            },
        )
    with RasterSource(p) as src:
        vm = src.view_metadata()
        assert vm.source == "DIMAP" and vm.off_nadir_deg == 21.5 and vm.sensor_azimuth_deg == 300.0


# ---- bad input ----------------------------------------------------------------------------------


def test_not_a_raster(tmp_path):
    p = tmp_path / "notes.tif"
    p.write_text("hello, I am text")
    with pytest.raises(InputError, match="not a raster"):
        RasterSource(p)
    with pytest.raises(InputError, match="no such file"):
        RasterSource(tmp_path / "missing.tif")


def test_truncated_file(tmp_path):
    rng = np.random.default_rng(0)
    p = _tif(
        tmp_path / "a.tif",
        rng.integers(0, 255, (3, 512, 512)).astype(np.uint8),
        tiled=True,
        blockxsize=128,
        blockysize=128,
    )
    raw = p.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="truncated or corrupt|not a raster"):
        RasterSource(cut)


def test_no_crs_needs_consent(tmp_path):
    p = _tif(tmp_path / "a.tif", np.zeros((3, 16, 16), np.uint8), crs=None, transform=Affine.identity())
    with pytest.raises(InputError, match="pixel_coords"):
        RasterSource(p)
    with RasterSource(p, pixel_coords=True) as src:
        assert src.crs is None and src.gsd_m is None


def test_unsupported_bands(tmp_path):
    p = _tif(tmp_path / "a.tif", np.zeros((5, 16, 16), np.uint8))
    with pytest.raises(InputError, match="bands=R,G,B"):
        RasterSource(p)
    with pytest.raises(InputError, match="has bands 1..5"):
        RasterSource(p, bands=[1, 2, 9])
    with pytest.raises(InputError, match="three band numbers"):
        RasterSource(p, bands=[1, 2])
    two = _tif(tmp_path / "two.tif", np.zeros((2, 16, 16), np.uint8))
    with pytest.raises(InputError, match="bands"):
        RasterSource(two)


def test_palette_raster_is_expanded_through_its_colour_table(tmp_path):
    p = tmp_path / "pal.tif"
    idx = (np.arange(32 * 32).reshape(32, 32) % 3).astype(np.uint8)
    colours = {0: (20, 30, 40, 255), 1: (200, 190, 180, 255), 2: (90, 160, 60, 255)}
    with rasterio.open(
        p,
        "w",
        driver="GTiff",
        width=32,
        height=32,
        count=1,
        dtype="uint8",
        crs="EPSG:32650",
        transform=Affine(0.5, 0, 500000, 0, -0.5, 2500000),
        photometric="palette",
    ) as ds:
        ds.write(idx[None])
        ds.write_colormap(1, colours)
    with RasterSource(p) as src:
        assert src.palette is not None and src.stretch is None
        rgb, valid = src.read(Window(0, 0, 32, 32))
        want = np.array([colours[int(i)][:3] for i in idx.ravel()], np.float32).reshape(32, 32, 3)
        assert np.array_equal(rgb.transpose(1, 2, 0), want) and valid.all()
        # resampled by nearest neighbour: only colours of the table, never blends of indices
        small, _ = src.read(Window(0, 0, 32, 32), out_shape=(16, 16))
        table = {tuple(c[:3]) for c in colours.values()}
        assert {tuple(v) for v in small.reshape(3, -1).T.astype(int).tolist()} <= table


@pytest.mark.parametrize(
    "transform, problem",
    [
        (Affine(0.0, 0, 500000, 0, -0.5, 2500000), "zero pixel size"),
        (Affine(0.5, 0, float("nan"), 0, -0.5, 2500000), "non-finite"),
    ],
)
def test_bad_geotransform_refused_or_pixel_coords(tmp_path, transform, problem):
    vrt = tmp_path / "bad.vrt"
    src_tif = _tif(tmp_path / "a.tif", np.zeros((3, 16, 16), np.uint8))
    gt = ", ".join(
        repr(v) for v in (transform.c, transform.a, transform.b, transform.f, transform.d, transform.e)
    )
    vrt.write_text(
        f'<VRTDataset rasterXSize="16" rasterYSize="16"><SRS>EPSG:32650</SRS><GeoTransform>{gt}</GeoTransform>'
        + "".join(
            f'<VRTRasterBand dataType="Byte" band="{b}"><SimpleSource><SourceFilename relativeToVRT="0">'
            f"{src_tif}</SourceFilename><SourceBand>{b}</SourceBand></SimpleSource></VRTRasterBand>"
            for b in (1, 2, 3)
        )
        + "</VRTDataset>"
    )
    with pytest.raises(InputError, match=problem):
        RasterSource(vrt)
    with RasterSource(vrt, pixel_coords=True) as src:
        assert src.crs is None and src.gsd_m is None


def test_vsi_paths_go_to_gdal(tmp_path):
    import zipfile

    p = _tif(tmp_path / "a.tif", np.zeros((3, 16, 16), np.uint8))
    z = tmp_path / "a.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.write(p, "a.tif")
    with RasterSource(f"/vsizip/{z}/a.tif") as src:
        assert src.width == 16 and src.name == f"/vsizip/{z}/a.tif"
    with pytest.raises(InputError, match="GDAL cannot open this path"):
        RasterSource(f"/vsizip/{z}/missing.tif")
