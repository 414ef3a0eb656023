"""View geometry: round trips and sign conventions (property tests)."""

import math

import numpy as np
import pytest
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st

from mlsbrn_geo import view as g

heights = st.floats(1.0, 300.0)
gsds = st.floats(0.2, 2.0)
off_nadirs = st.floats(1.0, 50.0)
angles = st.floats(0.0, 359.999)


@given(heights, gsds, off_nadirs, angles)
def test_offset_height_round_trip(h, gsd, theta, phi):
    v = g.offset_from_height(h, gsd, theta, phi)
    assert np.hypot(*v) == pytest.approx(h * math.tan(math.radians(theta)) / gsd, rel=1e-9)
    assert float(g.height_from_offset(v, gsd, theta)) == pytest.approx(h, rel=1e-9)
    assert float(g.angle_diff_deg(g.offset_angle_deg(v), phi)) < 1e-6


def test_offset_axes_convention():
    # 0 deg points right (+x), 90 deg points down (+y): image axes, y down
    np.testing.assert_allclose(g.offset_from_height(10, 1.0, 45, 0), [10, 0], atol=1e-9)
    np.testing.assert_allclose(g.offset_from_height(10, 1.0, 45, 90), [0, 10], atol=1e-9)
    assert float(g.offset_angle_deg([0, -1])) == pytest.approx(270.0)


def test_height_from_offset_nan_at_nadir():
    assert math.isnan(float(g.height_from_offset([3.0, 4.0], 0.5, 0.0)))


@given(st.lists(st.tuples(heights, st.floats(-2.0, 2.0)), min_size=1, max_size=30), gsds, off_nadirs, angles)
def test_image_angles_from_offsets(items, gsd, theta, phi):
    h = np.array([i[0] for i in items])
    v = g.offset_from_height(h, gsd, theta, phi)
    theta_hat, phi_hat = g.image_angles_from_offsets(v, h, gsd)
    assert theta_hat == pytest.approx(theta, abs=1e-6)
    assert float(g.angle_diff_deg(phi_hat, phi)) < 1e-6


@given(angles, angles)
def test_angle_diff_symmetric_and_wrapped(a, b):
    d = float(g.angle_diff_deg(a, b))
    assert 0.0 <= d <= 180.0
    assert d == pytest.approx(float(g.angle_diff_deg(b, a)))
    assert float(g.angle_diff_deg(a + 360.0, b - 720.0)) == pytest.approx(d, abs=1e-6)


NORTH_UP = Affine(0.5, 0, 500000, 0, -0.5, 4000000)


def test_sensor_in_south_roofs_lean_north_which_is_up_in_a_north_up_image():
    # sensor to the south (azimuth 180): roofs lean away, to the north = -y in a north-up image = 270 deg
    assert float(g.offset_angle_from_sensor_azimuth(180.0, NORTH_UP)) == pytest.approx(270.0)
    # sensor to the east (azimuth 90): roofs lean west = -x = 180 deg
    assert float(g.offset_angle_from_sensor_azimuth(90.0, NORTH_UP)) == pytest.approx(180.0)
    # sensor to the north: roofs lean south = +y (down) = 90 deg
    assert float(g.offset_angle_from_sensor_azimuth(0.0, NORTH_UP)) == pytest.approx(90.0)


@given(angles, st.floats(-180, 180), st.floats(0.3, 2.0))
def test_sensor_azimuth_round_trip_rotated(az, rot, gsd):
    t = Affine.rotation(rot) @ Affine.scale(gsd, -gsd)
    phi = g.offset_angle_from_sensor_azimuth(az, t)
    assert float(g.angle_diff_deg(g.sensor_azimuth_from_offset_angle(phi, t), az)) < 1e-6


@settings(max_examples=50)
@given(heights, off_nadirs, angles, st.floats(-180, 180), st.floats(0.3, 2.0))
def test_offset_from_view_matches_eq1_for_square_pixels(h, theta, az, rot, gsd):
    t = Affine.translation(300000, 5000000) @ Affine.rotation(rot) @ Affine.scale(gsd, -gsd)
    v = g.offset_from_view(h, theta, az, t)
    view = g.ViewGeometry.from_sensor(theta, az, t)
    assert view.gsd_m == pytest.approx(gsd)
    np.testing.assert_allclose(v, view.offset_px(h), atol=1e-6)
    # the roof displacement on the ground points away from the sensor
    east, north = g.pixel_vector_to_map(v, t)
    bearing = math.degrees(math.atan2(east, north))
    assert float(g.angle_diff_deg(bearing, az + 180.0)) < 1e-6


def test_offset_from_view_non_square_pixels():
    t = Affine(0.5, 0, 0, 0, -1.0, 0)  # 0.5 m wide, 1 m tall pixels
    v = g.offset_from_view(10.0, 45.0, 90.0, t)  # sensor east -> 10 m westwards = -20 px
    np.testing.assert_allclose(v, [-20.0, 0.0], atol=1e-9)
    v = g.offset_from_view(10.0, 45.0, 180.0, t)  # sensor south -> 10 m north = -10 px (rows)
    np.testing.assert_allclose(v, [0.0, -10.0], atol=1e-9)


def test_ground_incidence():
    assert float(g.ground_incidence_from_elevation(60.0)) == pytest.approx(30.0)
    inc = float(g.ground_incidence_from_satellite_off_nadir(25.0))
    assert 25.0 < inc < 30.0  # Earth curvature makes the ground angle a little larger
    assert float(g.ground_incidence_from_satellite_off_nadir(0.0)) == pytest.approx(0.0)


def test_view_geometry_record():
    view = g.ViewGeometry(off_nadir_deg=30.0, offset_angle_deg=45.0, gsd_m=0.5)
    v = view.offset_px(20.0)
    assert np.hypot(*v) == pytest.approx(20 * math.tan(math.radians(30)) / 0.5)
    assert float(view.height_m(v)) == pytest.approx(20.0)
    assert view.offset_unit == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))


@given(heights, gsds, off_nadirs, angles, st.floats(-40.0, 40.0))
def test_project_offsets_removes_the_cross_view_error(h, gsd, theta, phi, cross):
    # an offset with an error across the view direction comes back as the true one (eq. 1: one
    # direction per image); the direction need not be unit length
    view = g.ViewGeometry(theta, phi, gsd)
    true = view.offset_px(h)
    u = np.array(view.offset_unit)
    noisy = true + cross * np.array([-u[1], u[0]])
    np.testing.assert_allclose(g.project_offsets(noisy, 3.0 * u)[0], true, atol=1e-6)


def test_project_offsets_clamps_roofs_leaning_against_the_view():
    out = g.project_offsets([[-5.0, 1.0], [4.0, 3.0]], (1.0, 0.0))
    np.testing.assert_allclose(out, [[0.0, 0.0], [4.0, 0.0]])


def test_project_offsets_lengthens_offsets_below_the_lowest_building():
    # a 4 m building at 45 deg and 0.5 m is 8 px: a shorter (or reversed) offset becomes 8 px along
    # the view, a longer one keeps its length
    u = (0.6, -0.8)
    out = g.project_offsets([[0.0, 0.0], [-3.0, 4.0], [1.2, -1.6], [6.0, -8.0]], u, min_length_px=8.0)
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), [8.0, 8.0, 8.0, 10.0])
    np.testing.assert_allclose(out[3], [6.0, -8.0])
    np.testing.assert_allclose(out[0] / 8.0, u)
