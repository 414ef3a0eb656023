"""The screenshot script's camera step: the saved 3D view of a project file gets the tilted camera."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest
import screenshots

pytestmark = pytest.mark.qgis

#: the part of a QGIS 3.22 project that "New 3D Map View" adds (as QgsProject.write saves it)
PROJECT = """<qgis version="3.22.16-Białowieża" projectname="">
  <mapViewDocks3D>
    <view width="400" height="400" y="400" area="2" name="3D Map 1" x="960" floating="1">
      <qgis3d><origin z="0" y="4.63369e+06" x="684600"/></qgis3d>
      <camera pitch="0" elev="0" yaw="0" y="-0.0023" x="0.0158" dist="730.38"/>
      <animation3d interpolation="0"><keyframes/></animation3d>
    </view>
  </mapViewDocks3D>
</qgis>
"""


def test_the_saved_3d_view_gets_the_tilted_camera_and_the_window_size(tmp_path):
    path = tmp_path / "p.qgs"
    path.write_text(PROJECT, encoding="utf-8")
    screenshots.tilt_saved_3d_view(path)
    view = ET.parse(path).getroot().find("mapViewDocks3D/view")
    camera = view.find("camera")
    assert float(camera.get("pitch")) == screenshots.CAMERA_PITCH_DEG > 0
    assert float(camera.get("yaw")) == screenshots.CAMERA_YAW_DEG
    assert float(camera.get("dist")) == screenshots.CAMERA_DIST_M
    assert (camera.get("x"), camera.get("y")) == ("0", "0")  # looking at the scene's centre
    assert int(view.get("width")) == screenshots.VIEW_3D_SIZE[0] and view.get("floating") == "1"
    assert view.find("qgis3d/origin").get("x") == "684600"  # the rest of the view is kept


def test_a_project_without_a_3d_view_is_one_clear_error(tmp_path):
    path = tmp_path / "p.qgs"
    path.write_text('<qgis version="3.22.16"><layer-tree-group/></qgis>', encoding="utf-8")
    with pytest.raises(RuntimeError, match="no saved 3D map view"):
        screenshots.tilt_saved_3d_view(path)
