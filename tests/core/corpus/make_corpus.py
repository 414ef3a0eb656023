"""Generate the hardening corpus (issue 21): ``python tests/core/corpus/make_corpus.py`` -> ``cases.json``.

Each case is a hostile-but-realistic use of ``mlsbrn`` and what must come of it: the exit code, a pattern
of the one line on stderr, files that must exist afterwards, and whether the run may replace the
files that were in its folder before. ``tests/core/test_corpus.py`` runs every case and checks, for
all of them, that there is no traceback, one line on stderr for a failure, no partial or temporary file
left, and every pre-existing file byte-identical unless the case replaces it and succeeded. The test
also checks that ``cases.json`` is what this script writes.

Placeholders in arguments: ``{scene}`` (a 200 px GeoTIFF, 0.5 m, UTM), ``{model}`` (a fixture model,
128 px tiles), ``{out}`` (the case's own folder), ``{res:NAME}`` (a shared input built by the test's
builder NAME). ``setup`` names steps that put files in ``{out}`` first; ``fault`` names a failure
injected in-process; ``runner`` is ``inprocess``, ``subprocess``, a signal sent during a hooked
step (``sigterm:HOOK``, ``sigint:HOOK``, ``sigkill:HOOK``) or ``concurrent:HOOK`` (two runs at once).

Groups follow the issue's root causes: 1 data loss in the cleanup (transactions), 2 same-file and
special-file checks, 3 values checked too late or not at all, 4 absurd work, 5 documented inputs
(``/vsi`` paths, palette rasters), 6 the minor ones (angles, evaluation values, signals, stale
temporaries, the run record's paths).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

HERE = Path(__file__).resolve().parent
CASES_JSON = HERE / "cases.json"

OUT3 = ["-o", "{out}/b.gpkg", "--cityjson", "{out}/b.city.json", "--obj", "{out}/b.obj"]
OUTS = ["{out}/b.gpkg", "{out}/b.city.json", "{out}/b.obj"]


def rec(*args: str) -> List[str]:
    """``mlsbrn reconstruct`` with the fixture model and no progress bar."""
    return ["reconstruct", *args, "--model", "{model}", "--quiet", "--threads", "1"]


def case(
    id: str,
    group: int,
    argv: List[str],
    exit: int,
    stderr: str = "",
    *,
    setup: Optional[List[str]] = None,
    fault: Optional[str] = None,
    runner: str = "inprocess",
    replaces: bool = False,
    expect: Optional[List[str]] = None,
    gone: Optional[List[str]] = None,
    stdout: str = "",
    check: Optional[str] = None,
    argv2: Optional[List[str]] = None,
    exits: Optional[List[int]] = None,
) -> Dict[str, Any]:
    return {
        "id": id,
        "group": group,
        "argv": argv,
        "argv2": argv2,
        "exit": exit,
        "exits": exits,
        "stderr": stderr,
        "stdout": stdout,
        "setup": setup or [],
        "fault": fault,
        "runner": runner,
        "replaces": replaces,
        "expect": expect or [],
        "gone": gone or [],
        "check": check,
    }


def group1() -> List[Dict[str, Any]]:
    """Outputs as a transaction: a failure or interruption leaves all old files, or all new ones."""
    old = ["old_outputs"]
    ow = [*OUT3, "--overwrite"]
    return [
        case(
            "overwrite_cityjson_disk_full",
            1,
            rec("{scene}", *ow),
            2,
            "disk full",
            setup=old,
            fault="cityjson_enospc",
        ),
        case(
            "overwrite_obj_disk_full", 1, rec("{scene}", *ow), 2, "disk full", setup=old, fault="obj_enospc"
        ),
        case(
            "overwrite_gpkg_disk_full", 1, rec("{scene}", *ow), 2, "disk full", setup=old, fault="gpkg_enospc"
        ),
        case(
            "overwrite_ctrl_c_in_cityjson",
            1,
            rec("{scene}", *ow),
            130,
            "interrupted",
            setup=old,
            fault="cityjson_interrupt",
        ),
        case(
            "overwrite_ctrl_c_in_gpkg",
            1,
            rec("{scene}", *ow),
            130,
            "interrupted",
            setup=old,
            fault="gpkg_interrupt",
        ),
        case(
            "overwrite_rename_fails_midway",
            1,
            rec("{scene}", *ow),
            2,
            "could not put the outputs in place",
            setup=old,
            fault="second_rename_fails",
        ),
        case(
            "overwrite_succeeds",
            1,
            rec("{scene}", *ow),
            0,
            setup=old,
            replaces=True,
            expect=OUTS,
            stdout=r"buildings -> .*b\.gpkg.*b\.city\.json.*b\.obj",
        ),
        case(
            "no_overwrite_gpkg_exists",
            1,
            rec("{scene}", *OUT3),
            2,
            "b.gpkg exists; .*--overwrite",
            setup=["old_gpkg"],
        ),
        case(
            "no_overwrite_cityjson_exists",
            1,
            rec("{scene}", *OUT3),
            2,
            "b.city.json exists",
            setup=["old_cityjson"],
            gone=["{out}/b.gpkg"],
        ),
        case(
            "target_appears_during_run",
            1,
            rec("{scene}", *OUT3),
            2,
            "created by someone else",
            fault="target_appears",
            gone=["{out}/b.gpkg", "{out}/b.obj"],
        ),
        case("fresh_outputs", 1, rec("{scene}", *OUT3), 0, expect=OUTS, check="consistent_set"),
        case(
            "concurrent_runs_no_overwrite",
            1,
            rec("{scene}", *OUT3[:4]),
            0,
            "created by (another run|someone else)",
            runner="concurrent:barrier",
            argv2=rec("{scene}", *OUT3[:4], "--min-area", "1000"),
            exits=[0, 2],
            expect=OUTS[:2],
            check="consistent_set",
        ),
        case(
            "concurrent_runs_overwrite",
            1,
            rec("{scene}", *OUT3[:4], "--overwrite"),
            0,
            runner="concurrent:barrier",
            argv2=rec("{scene}", *OUT3[:4], "--overwrite", "--min-area", "1000"),
            exits=[0, 0],
            setup=["old_gpkg"],
            replaces=True,
            expect=OUTS[:2],
            check="consistent_set",
        ),
        case(
            "demo_disk_full_keeps_old",
            1,
            ["demo", "-o", "{out}", "--model", "{model}", "--overwrite", "--quiet"],
            2,
            "disk full",
            setup=["old_demo"],
            fault="cityjson_enospc",
        ),
    ]


def group2() -> List[Dict[str, Any]]:
    """Same-file and special-file checks."""
    return [
        case(
            "output_is_input_image",
            2,
            rec("{out}/scene.tif", "-o", "{out}/scene.tif", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene"],
        ),
        case(
            "cityjson_is_input_image",
            2,
            rec("{out}/scene.tif", "-o", "{out}/b.gpkg", "--cityjson", "{out}/scene.tif", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene"],
        ),
        case(
            "obj_is_input_image_other_spelling",
            2,
            rec("{out}/scene.tif", "-o", "{out}/b.gpkg", "--obj", "{out}/sub/../scene.tif", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene", "sub"],
        ),
        case(
            "gpkg_and_cityjson_same_file",
            2,
            rec("{scene}", "-o", "{out}/b.gpkg", "--cityjson", "{out}/sub/../b.gpkg"),
            2,
            "same file",
            setup=["sub"],
        ),
        case(
            "output_symlink_to_input",
            2,
            rec("{out}/scene.tif", "-o", "{out}/link.gpkg", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene", "symlink_to_scene"],
        ),
        case(
            "output_hardlink_to_input",
            2,
            rec("{out}/scene.tif", "-o", "{out}/hard.gpkg", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene", "hardlink_to_scene"],
        ),
        case(
            "output_is_model",
            2,
            [
                "reconstruct",
                "{scene}",
                "-o",
                "{out}/m.onnx",
                "--model",
                "{out}/m.onnx",
                "--overwrite",
                "--quiet",
            ],
            2,
            "is the input",
            setup=["copy_model"],
        ),
        case(
            "output_is_view_sidecar",
            2,
            rec("{out}/scene.tif", "-o", "{out}/scene.tif.view.json", "--overwrite"),
            2,
            "is the input",
            setup=["copy_scene", "sidecar"],
        ),
        case(
            "output_is_dem",
            2,
            rec(
                "{scene}",
                "-o",
                "{out}/b.gpkg",
                "--cityjson",
                "{out}/dem.tif",
                "--dem",
                "{out}/dem.tif",
                "--overwrite",
            ),
            2,
            "is the input",
            setup=["dem"],
        ),
        case(
            "output_is_char_device",
            2,
            rec("{scene}", "-o", "{out}/null.gpkg", "--overwrite"),
            2,
            "not a regular file",
            setup=["char_device"],  # a copy of /dev/null in the case's folder: the real one stays safe
        ),
        case(
            "output_is_fifo",
            2,
            rec("{scene}", "-o", "{out}/pipe.gpkg", "--overwrite"),
            2,
            "not a regular file",
            setup=["fifo"],
        ),
        case(
            "output_is_folder",
            2,
            rec("{scene}", "-o", "{out}/dir.gpkg", "--overwrite"),
            2,
            "is a folder",
            setup=["folder"],
        ),
        case(
            "output_name_300_chars",
            2,
            rec("{scene}", "-o", "{out}/" + "n" * 295 + ".gpkg"),
            2,
            "bytes long.*shorter name",
        ),
        case(
            "output_name_245_chars",
            2,
            rec("{scene}", "-o", "{out}/" + "n" * 240 + ".gpkg"),
            0,
            expect=["{out}/" + "n" * 240 + ".gpkg"],
        ),
        case(
            "output_folder_missing",
            2,
            rec("{scene}", "-o", "{out}/missing/b.gpkg"),
            2,
            "does not exist; create it",
        ),
        case("output_empty_name", 2, rec("{scene}", "-o", ""), 2, "not a file name"),
        case("output_vsimem", 2, rec("{scene}", "-o", "/vsimem/b.gpkg"), 2, "local files only"),
        case(
            "input_is_fifo",
            2,
            rec("{out}/pipe.tif", "-o", "{out}/b.gpkg"),
            2,
            "not a regular file",
            setup=["fifo_tif"],
        ),
        case("input_is_folder", 2, rec("{out}/sub", "-o", "{out}/b.gpkg"), 2, "is a folder", setup=["sub"]),
    ]


def group3() -> List[Dict[str, Any]]:
    """Every value checked before the first tile: CLI values, geotransforms, model metadata and outputs."""
    o = ["-o", "{out}/b.gpkg"]
    bad_meta = [
        ("metadata_null", "meta_null", "must be a JSON object"),
        ("metadata_number", "meta_number", "must be a JSON object"),
        ("metadata_not_json", "meta_not_json", "not valid JSON"),
        ("metadata_modules_list", "meta_modules_list", "modules must be a JSON object"),
        ("metadata_unknown_normalisation_key", "meta_norm_key", "normalisation unknown keys"),
        ("metadata_tile_size_100000", "meta_tile_huge", "tile_size 100000 is outside"),
        ("metadata_tile_size_string", "meta_tile_string", "tile_size must be an integer"),
        ("metadata_gsd_nan", "meta_gsd_nan", "gsd_m nan is outside"),
        ("metadata_mask_size_zero", "meta_mask_zero", "mask_size 0 is outside"),
        ("metadata_threshold_text", "meta_threshold_text", "score_threshold must be a number"),
        ("metadata_name_null", "meta_name_null", "model_name must be a non-empty string"),
        ("metadata_schema_text", "meta_schema_text", "schema version .* is not an integer"),
        ("metadata_modules_not_bool", "meta_modules_str", "must be true or false"),
    ]
    out = [
        case("out_crs_unknown_epsg", 3, rec("{scene}", *o, "--out-crs", "EPSG:999999"), 2, "not a CRS"),
        case("out_crs_garbage", 3, rec("{scene}", *o, "--out-crs", "no such crs"), 2, "not a CRS"),
        case(
            "out_crs_outside_area",
            3,
            rec("{scene}", *o, "--out-crs", "EPSG:3031"),
            2,
            "outside its area of use|cannot be expressed",
        ),
        case(
            "out_crs_with_pixel_coords",
            3,
            rec("{res:nocrs}", *o, "--pixel-coords", "--out-crs", "EPSG:4326"),
            2,
            "needs a georeferenced image",
        ),
        case("tolerance_nan", 3, rec("{scene}", *o, "--tolerance", "nan"), 2, "tolerance"),
        case("score_threshold_2", 3, rec("{scene}", *o, "--score-threshold", "2"), 2, "score_threshold"),
        case(
            "threads_0",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{model}", "--quiet", "--threads", "0"],
            2,
            "threads",
        ),
        case("overlap_negative", 3, rec("{scene}", *o, "--overlap", "-5"), 2, "overlap"),
        case("bands_zero", 3, rec("{scene}", *o, "--bands", "0"), 2, "--bands"),
        case("bands_two", 3, rec("{scene}", *o, "--bands", "1,2"), 2, "--bands"),
        case("bands_beyond_count", 3, rec("{scene}", *o, "--bands", "3,2,9"), 2, "has bands 1..3 only"),
        case("zero_pixel_size", 3, rec("{res:zero_px}", *o), 2, "zero pixel size"),
        case("nan_origin", 3, rec("{res:nan_origin}", *o), 2, "non-finite values"),
        case("metres_labelled_degrees", 3, rec("{res:utm_as_4326}", *o), 2, "do not fit its CRS"),
        case("complex_raster", 3, rec("{res:complex}", *o), 2, "complex-valued"),
        case(
            "model_boxes_wrong_shape",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_boxes3}", "--quiet"],
            2,
            "model m_boxes3.onnx returned boxes of shape .* the model, not the image, is at fault",
        ),
        case(
            "model_nan_offsets",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_nan_offsets}", "--quiet"],
            2,
            "model m_nan_offsets.onnx returned non-finite offsets",
        ),
        case(
            "model_inf_scores",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_inf_scores}", "--quiet"],
            2,
            "non-finite scores",
        ),
        case(
            "model_masks_wrong_count",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_masks2}", "--quiet"],
            2,
            "roof_masks of shape",
        ),
        case(
            "model_huge_offsets",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_huge_offsets}", "--quiet"],
            2,
            "longer than the 128 px tile",
        ),
        case(
            "model_1e9_px_box_is_clipped",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_huge_box}", "--quiet"],
            0,
            expect=["{out}/b.gpkg"],
        ),
        case(
            "model_missing_output",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:m_no_heights}", "--quiet"],
            2,
            "lacks outputs",
        ),
        case(
            "model_is_text",
            3,
            ["reconstruct", "{scene}", *o, "--model", "{res:text_onnx}", "--quiet"],
            2,
            "not a valid ONNX file",
        ),
        case(
            "info_json_closed_pipe", 3, ["info", "{scene}", "--model", "{model}", "--json"], 0, runner="pipe"
        ),
        case(
            "info_model_bad_metadata",
            3,
            ["info", "{res:meta_modules_list}"],
            2,
            "modules must be a JSON object",
        ),
        case(
            "info_model_unknown_normalisation",
            3,
            ["info", "{res:meta_norm_key}"],
            2,
            "normalisation unknown keys",
        ),
    ]
    for cid, res, pattern in bad_meta:
        out.append(
            case(
                cid, 3, ["reconstruct", "{scene}", *o, "--model", "{res:" + res + "}", "--quiet"], 2, pattern
            )
        )
    return out


def group4() -> List[Dict[str, Any]]:
    """A work estimate up front, and a limit."""
    o = ["-o", "{out}/b.gpkg"]
    return [
        case(
            "vrt_200000_px",
            4,
            rec("{res:huge_vrt}", *o),
            2,
            r"plans \d+ tiles .*more than the limit of 5000 tiles.*--max-tiles \d+",
        ),
        case(
            "coarse_gsd_30m", 4, rec("{res:gsd30}", *o), 2, r"30x|60x coarser than the model's.*--max-tiles"
        ),
        case(
            "max_tiles_below_plan",
            4,
            rec("{scene}", *o, "--max-tiles", "2"),
            2,
            r"plans 4 tiles.*--max-tiles 4",
        ),
        case("max_tiles_at_plan", 4, rec("{scene}", *o, "--max-tiles", "4"), 0, expect=["{out}/b.gpkg"]),
        case("max_tiles_zero", 4, rec("{scene}", *o, "--max-tiles", "0"), 2, "max_tiles"),
        case(
            "info_shows_estimate",
            4,
            ["info", "{res:huge_vrt}", "--model", "{model}"],
            0,
            stdout=r"estimate: \d+ tiles x 1 model runs, about [\d.]+ h(.|\n)*reconstruct stops unless given --max-tiles",
        ),
        case(
            "info_small_within_limit",
            4,
            ["info", "{scene}", "--model", "{model}"],
            0,
            stdout=r"tiles: 4(.|\n)*within_limit: True",
        ),
    ]


def group5() -> List[Dict[str, Any]]:
    """/vsi paths and palette rasters as GDAL users expect."""
    o = ["-o", "{out}/b.gpkg"]
    return [
        case(
            "vsizip_input",
            5,
            rec("/vsizip/{res:scene_zip}/scene.tif", *o),
            0,
            expect=["{out}/b.gpkg"],
            check="record_names_vsi",
        ),
        case(
            "vsizip_missing_member",
            5,
            rec("/vsizip/{res:scene_zip}/nothing.tif", *o),
            2,
            "GDAL cannot open this path",
        ),
        case(
            "vsizip_info",
            5,
            ["info", "/vsizip/{res:scene_zip}/scene.tif", "--model", "{model}"],
            0,
            stdout="tiles: 4",
        ),
        case("palette_raster", 5, rec("{res:palette}", *o), 0, expect=["{out}/b.gpkg"]),
        case(
            "palette_info",
            5,
            ["info", "{res:palette}", "--model", "{model}"],
            0,
            stdout=r"bands: \[1, 1, 1\]",
        ),
        case("missing_input", 5, rec("{out}/none.tif", *o), 2, "no such file"),
        case("text_as_raster", 5, rec("{res:text_tif}", *o), 2, "not a raster GDAL can read"),
    ]


def group6() -> List[Dict[str, Any]]:
    """Angles, evaluation values, signals, stale temporaries, the run record's paths."""
    o = ["-o", "{out}/b.gpkg"]
    ev = ["evaluate"]
    return [
        case(
            "off_nadir_90",
            6,
            rec("{scene}", *o, "--off-nadir", "90", "--azimuth", "10"),
            2,
            r"off_nadir_deg .*\[0, 90\)",
        ),
        case(
            "off_nadir_negative",
            6,
            rec("{scene}", *o, "--off-nadir", "-30", "--azimuth", "10"),
            2,
            "off_nadir_deg",
        ),
        case(
            "off_nadir_nan",
            6,
            rec("{scene}", *o, "--off-nadir", "nan", "--azimuth", "10"),
            2,
            "off_nadir_deg",
        ),
        case(
            "azimuth_inf",
            6,
            rec("{scene}", *o, "--off-nadir", "20", "--azimuth", "inf"),
            2,
            "sensor_azimuth_deg",
        ),
        case("min_area_nan", 6, rec("{scene}", *o, "--min-area", "nan"), 2, "min_area_m2"),
        case("min_area_negative", 6, rec("{scene}", *o, "--min-area", "-1"), 2, "min_area_m2"),
        case("evaluate_iou_negative", 6, [*ev, "{res:truth}", "{res:truth}", "--iou", "-1"], 2, "--iou"),
        case("evaluate_iou_zero", 6, [*ev, "{res:truth}", "{res:truth}", "--iou", "0"], 2, "--iou"),
        case(
            "evaluate_min_area_nan",
            6,
            [*ev, "{res:truth}", "{res:truth}", "--min-area", "nan"],
            2,
            "--min-area",
        ),
        case("evaluate_csv", 6, [*ev, "{res:truth_csv}", "{res:truth}"], 2, "no geometry|not a vector file"),
        case("evaluate_no_geometry_layer", 6, [*ev, "{res:truth_table}", "{res:truth}"], 2, "no geometry"),
        case(
            "evaluate_text_heights",
            6,
            [*ev, "{res:truth_text_heights}", "{res:truth}"],
            2,
            "'height_m' holds values that are not numbers",
        ),
        case(
            "evaluate_utm_labelled_4326",
            6,
            [*ev, "{res:truth_utm_as_4326}", "{res:truth}"],
            2,
            "are not degrees",
        ),
        case("evaluate_point_truth", 6, [*ev, "{res:truth}", "{res:truth_points}"], 2, "Point geometries"),
        case("evaluate_line_truth", 6, [*ev, "{res:truth}", "{res:truth_lines}"], 2, "LineString geometries"),
        case("evaluate_truth_is_folder", 6, [*ev, "{res:truth}", "{out}"], 2, "not a regular file"),
        case("evaluate_ok", 6, [*ev, "{res:truth}", "{res:truth}"], 0, stdout="F1 1.000"),
        case(
            "sigterm_during_tiles",
            6,
            rec("{scene}", *OUT3[:4], "--overwrite"),
            130,
            "interrupted",
            setup=["old_outputs"],
            runner="sigterm:slow_tiles",
        ),
        case(
            "sigint_during_tiles",
            6,
            rec("{scene}", *OUT3[:4]),
            130,
            "interrupted",
            runner="sigint:slow_tiles",
        ),
        case(
            "sigterm_during_gpkg_write",
            6,
            rec("{scene}", *OUT3[:4], "--overwrite"),
            130,
            "interrupted",
            setup=["old_outputs"],
            runner="sigterm:slow_gpkg",
        ),
        case(
            "sigkill_then_rerun_cleans",
            6,
            rec("{scene}", *OUT3[:4], "--overwrite"),
            0,
            setup=["old_outputs"],
            runner="sigkill:slow_gpkg",
            replaces=True,
            expect=OUTS[:2],
        ),
        case(
            "stale_temporary_cleaned",
            6,
            rec("{scene}", *o),
            0,
            setup=["stale_temp", "user_dot_file"],
            replaces=False,
            expect=["{out}/b.gpkg", "{out}/.notes.part.gpkg"],
            gone=["{out}/.b.gpkg.mlsbrn-STALE.part.gpkg"],
            check="stale_removed",
        ),
        case(
            "record_relative_paths",
            6,
            rec("{scene}", *o),
            0,
            expect=["{out}/b.gpkg"],
            check="record_relative",
        ),
        case(
            "record_absolute_paths",
            6,
            rec("{scene}", *o, "--record-absolute-paths"),
            0,
            expect=["{out}/b.gpkg"],
            check="record_absolute",
        ),
    ]


def cases() -> List[Dict[str, Any]]:
    """Every case, in a stable order."""
    out = group1() + group2() + group3() + group4() + group5() + group6()
    ids = [c["id"] for c in out]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    return out


def main() -> None:
    CASES_JSON.write_text(json.dumps(cases(), indent=1) + "\n")
    print(f"{len(cases())} cases -> {CASES_JSON}")


if __name__ == "__main__":
    main()
