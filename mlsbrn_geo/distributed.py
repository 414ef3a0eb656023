"""Many scenes, or one mosaic, on a Dask cluster: :func:`reconstruct_many` (``mlsbrn reconstruct-many``).

Every tile job of every input is one Dask task (:func:`run_tile_task`), run by
:func:`mlsbrn_geo.pipeline.process_tile` in a worker process that opens the model once and keeps it
(:data:`_WORKER_MODELS`, keyed by model path). The client gathers each tile's buildings, saves them to
``OUT/.tiles/INPUT/NNNNNN.json`` and marks the tile done in the run manifest ``OUT/mlsbrn-manifest.json``
(both written atomically). When an input's last tile is in, the client merges its tiles exactly as one
process does (:func:`mlsbrn_geo.pipeline.finish_run`: seam merge, view, assemble, record) and writes
``OUT/INPUT.gpkg``; at the end all inputs go into ``OUT/merged.gpkg`` (column ``input``).

Running the same call again runs only the tiles the manifest does not list; a worker that dies has its
tasks retried by Dask. Ctrl-C or ``cancel`` stops the run between tiles, leaving the manifest and the
finished tiles (resumable) and no half-written GeoPackage.

Dask is an optional extra (``pip install "mlsbrn-geo[distributed]"``), imported only when a run starts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from .errors import Cancelled, InputError, MlsbrnError
from .io_atomic import atomic_path
from .model import Predictor
from .options import ReconstructOptions
from .pipeline import RunPlan, TileSettings, finish_run, plan, process_tile
from .progress import CancelToken, ProgressCallback, check, report
from .raster import RasterSource
from .tiling import TileBuildings, TileJob

PathLike = Union[str, "os.PathLike[str]"]

INSTALL_HINT = 'pip install "mlsbrn-geo[distributed]"'
MANIFEST_NAME = "mlsbrn-manifest.json"
MANIFEST_FORMAT = "mlsbrn-many/1"
TILES_DIR = ".tiles"
MERGED_NAME = "merged.gpkg"
IMAGE_SUFFIXES = (".tif", ".tiff", ".vrt")
#: Dask retries of a tile task whose worker died or that raised (then the run stops).
RETRIES = 2


def require_dask() -> Any:
    """The ``distributed`` module; :class:`MlsbrnError` naming the extra when Dask is missing."""
    try:
        import distributed
    except ImportError:
        raise MlsbrnError(
            f"reconstruct-many needs Dask distributed, which is not installed: {INSTALL_HINT}"
        ) from None
    return distributed


# ---- inputs ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class InputScene:
    """One input of a run: ``key`` names its outputs (``OUT/KEY.gpkg``), ``path`` is absolute."""

    key: str
    path: str


def _is_image(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES


def _folder_images(folder: Path) -> List[Path]:
    """A folder's GeoTIFFs and VRTs, without the GeoTIFFs that one of its VRTs already joins."""
    import rasterio

    found = sorted(p.resolve() for p in folder.iterdir() if _is_image(p))
    joined = set()
    for vrt in (p for p in found if p.suffix.lower() == ".vrt"):
        try:
            with rasterio.open(vrt) as ds:
                joined.update(Path(f).resolve() for f in ds.files if Path(f).resolve() != vrt)
        except Exception as exc:  # rasterio's errors: report the VRT, not a traceback
            raise InputError(f"{vrt}: not a readable VRT ({str(exc)[:80]}); fix or remove it") from None
    return [p for p in found if p not in joined]


def find_inputs(inputs: Union[PathLike, Sequence[PathLike]]) -> List[InputScene]:
    """GeoTIFFs, VRT mosaics and folders of them -> the run's inputs (each file once, unique keys)."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    paths: List[Path] = []
    for given in inputs:
        p = Path(given)
        if p.is_dir():
            images = _folder_images(p)
            if not images:
                raise InputError(f"folder {given} holds no GeoTIFF or VRT (*.tif, *.tiff, *.vrt)")
            paths.extend(images)
        elif p.is_file():
            paths.append(p.resolve())
        else:
            raise InputError(f"input {given} does not exist; give GeoTIFFs, VRT mosaics or folders of them")
    if not paths:
        raise InputError("no inputs given; give GeoTIFFs, VRT mosaics or folders of them")
    scenes: List[InputScene] = []
    seen_paths, keys = set(), set()
    for p in paths:
        if p in seen_paths:
            continue
        seen_paths.add(p)
        key, n = p.stem, 1
        while key in keys or key == Path(MERGED_NAME).stem:
            n += 1
            key = f"{p.stem}_{n}"
        keys.add(key)
        scenes.append(InputScene(key, str(p)))
    return scenes


# ---- the worker side -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneTask:
    """What a worker needs for the tiles of one input (small and picklable): the image path (the same
    on every worker), band choice, per-tile settings, test-time copies and the model's session options."""

    image: str
    bands: Optional[Tuple[int, ...]]
    pixel_coords: bool
    settings: TileSettings
    tta: Optional[int]
    providers: Optional[Tuple[str, ...]]
    threads: Optional[int]


#: Per worker process: the models opened so far, by (path, providers, threads); kept for the worker's life.
_WORKER_MODELS: Dict[Tuple[Any, ...], Predictor] = {}
#: Per worker process: the last few opened images (their scene-wide stretch is computed once).
_WORKER_SOURCES: OrderedDict[Tuple[Any, ...], RasterSource] = OrderedDict()
_MAX_SOURCES = 2


def worker_model(model: Union[str, Predictor], task: SceneTask) -> Predictor:
    """The worker's model: an ``.onnx`` path is opened on first use and kept; a predictor object (Dask
    scattered it to every worker) is used as it is."""
    if not isinstance(model, str):
        return model
    from .model import OnnxModel

    key = (model, task.providers, task.threads)
    if key not in _WORKER_MODELS:
        _WORKER_MODELS[key] = OnnxModel(model, providers=task.providers, threads=task.threads)
    return _WORKER_MODELS[key]


def _worker_source(task: SceneTask) -> RasterSource:
    key = (task.image, task.bands, task.pixel_coords)
    if key in _WORKER_SOURCES:
        _WORKER_SOURCES.move_to_end(key)
        return _WORKER_SOURCES[key]
    while len(_WORKER_SOURCES) >= _MAX_SOURCES:
        _WORKER_SOURCES.popitem(last=False)[1].close()
    source = RasterSource(task.image, bands=task.bands, pixel_coords=task.pixel_coords)
    _WORKER_SOURCES[key] = source
    return source


def run_tile_task(task: SceneTask, model: Union[str, Predictor], job: TileJob) -> Dict[str, Any]:
    """One tile job in a worker: :func:`~mlsbrn_geo.pipeline.process_tile` -> plain data
    (:meth:`TileBuildings.to_dict`, work CRS)."""
    import rasterio

    from .api import _gdal_options
    from .tta import with_tta

    runner, _ = with_tta(worker_model(model, task), task.tta, task.settings.post.score_threshold)
    source = _worker_source(task)
    with rasterio.Env(**_gdal_options(source)):
        return process_tile(source, runner, job, task.settings).to_dict()


# ---- the manifest ----------------------------------------------------------------------------------------
class Manifest:
    """The run manifest ``OUT/mlsbrn-manifest.json``: the run's settings and, per input, its image, its
    tile count, the tiles done (index -> buildings found) and its GeoPackage once written."""

    def __init__(self, out: Path, settings: Dict[str, Any]) -> None:
        self.path = out / MANIFEST_NAME
        self.data: Dict[str, Any] = {"format": MANIFEST_FORMAT, "settings": settings, "inputs": {}}
        self._saved = 0.0
        if self.path.is_file():
            self._load(settings)

    def _load(self, settings: Dict[str, Any]) -> None:
        try:
            old = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(
                f"{self.path} is not a run manifest ({exc}); remove it to start afresh"
            ) from None
        if old.get("format") != MANIFEST_FORMAT or old.get("settings") != settings:
            raise InputError(
                f"{self.path.parent} holds a run with another model or other options; run with the same "
                "ones to resume it, or choose another output folder"
            )
        self.data = old

    def scene(self, scene: InputScene, tiles: int) -> Dict[str, Any]:
        """The input's entry (created empty); :class:`InputError` if its key named another image before."""
        entry = self.data["inputs"].setdefault(scene.key, {"image": scene.path, "tiles": tiles, "done": {}})
        if entry["image"] != scene.path or entry["tiles"] != tiles:
            raise InputError(
                f"{self.path.parent} holds a run where {scene.key} was {entry['image']} ({entry['tiles']} "
                "tiles); choose another output folder"
            )
        entry.setdefault("output", None)
        return entry

    def save(self, force: bool = True) -> None:
        """Write the manifest atomically (at most once a second unless ``force``)."""
        if not force and time.monotonic() - self._saved < 1.0:
            return
        with atomic_path(self.path, overwrite=True) as tmp:
            tmp.write_text(json.dumps(self.data, indent=1), encoding="utf-8")
        self._saved = time.monotonic()


def _tile_path(out: Path, key: str, index: int) -> Path:
    return out / TILES_DIR / key / f"{index:06d}.json"


def save_tile(out: Path, key: str, result: Dict[str, Any]) -> None:
    """A tile's buildings (:meth:`TileBuildings.to_dict`) to ``OUT/.tiles/KEY/NNNNNN.json``, atomically."""
    path = _tile_path(out, key, int(result["index"]))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(result), encoding="utf-8")


def load_tile(out: Path, key: str, index: int) -> TileBuildings:
    return TileBuildings.from_dict(json.loads(_tile_path(out, key, index).read_text(encoding="utf-8")))


# ---- the client side -------------------------------------------------------------------------------------
@dataclass
class ScenePlan:
    """One input planned on the client: its plan, its worker task and its manifest entry."""

    scene: InputScene
    run_plan: RunPlan
    task: SceneTask
    entry: Dict[str, Any]

    def done(self, out: Path) -> Dict[int, int]:
        """Tiles done (index -> buildings) whose saved result is still there."""
        return {
            int(i): int(n)
            for i, n in self.entry["done"].items()
            if _tile_path(out, self.scene.key, int(i)).is_file()
        }

    def finished(self, out: Path) -> bool:
        written = self.entry.get("output")
        return bool(written) and (out / written).is_file() and len(self.done(out)) == len(self.run_plan.tiles)


@dataclass
class ManyResult:
    """What :func:`reconstruct_many` did: a GeoPackage per input key, the merged layer, counts, seconds."""

    outputs: Dict[str, Path]
    merged: Optional[Path]
    manifest: Path
    tiles: int
    tiles_run: int
    buildings: int
    seconds: float
    buildings_per_input: Dict[str, int] = field(default_factory=dict)


def _threads(opts: ReconstructOptions, workers: int, local: bool) -> Optional[int]:
    """onnxruntime threads per worker: the caller's, else (local cluster) this machine's cores shared."""
    if opts.threads is not None or not local:
        return opts.threads
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _plan_scene(
    scene: InputScene, meta: Any, opts: ReconstructOptions, manifest: Manifest, threads: Optional[int]
) -> ScenePlan:
    from .api import _check_out_crs

    with RasterSource(scene.path, bands=opts.bands, pixel_coords=opts.pixel_coords) as source:
        _check_out_crs(source, opts.out_crs)
        run_plan = plan(source, meta, opts)
    bands = tuple(opts.bands) if opts.bands is not None else None
    providers = tuple(opts.providers) if opts.providers is not None else None
    task = SceneTask(scene.path, bands, opts.pixel_coords, run_plan.settings, opts.tta, providers, threads)
    return ScenePlan(scene, run_plan, task, manifest.scene(scene, len(run_plan.tiles)))


def _settings(opts: ReconstructOptions, predictor: Predictor) -> Dict[str, Any]:
    """What a resumed run must share with the first: model and options (JSON-normalised)."""
    meta = predictor.metadata
    path = getattr(predictor, "path", None)
    record = {
        "model": str(Path(path).resolve()) if path is not None else None,
        "model_name": meta.model_name,
        "model_version": meta.model_version,
        "options": {**opts.recorded(), "out_crs": str(opts.out_crs) if opts.out_crs is not None else None},
    }
    return json.loads(json.dumps(record, default=str))


def _open_client(workers: int, scheduler: Any) -> Tuple[Any, List[Any]]:
    """(client, things to close): a LocalCluster of ``workers`` processes, a scheduler address, or a
    :class:`distributed.Client` given by the caller (not closed here)."""
    distributed = require_dask()
    if scheduler is None:
        if int(workers) < 1:
            raise InputError(f"workers={workers}: give at least 1 worker process (CLI: --workers N)")
        cluster = distributed.LocalCluster(
            n_workers=int(workers), threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = distributed.Client(cluster)
        return client, [client, cluster]
    if isinstance(scheduler, str):
        try:
            client = distributed.Client(scheduler, timeout="30s")
        except OSError as exc:
            raise InputError(
                f"no Dask scheduler answers at {scheduler} ({exc}); start one with `dask scheduler`"
            ) from None
        return client, [client]
    return scheduler, []


def _model_path(model: Union[None, PathLike, Predictor]) -> Union[None, str, Predictor]:
    """A model path made absolute (workers open it by this path); predictor objects pass through."""
    if model is None or (hasattr(model, "predict") and hasattr(model, "metadata")):
        return model  # type: ignore[return-value]
    return str(Path(model).resolve())


def reconstruct_many(
    inputs: Union[PathLike, Sequence[PathLike]],
    out: PathLike,
    model: Union[None, PathLike, Predictor] = None,
    options: Optional[ReconstructOptions] = None,
    workers: int = 2,
    scheduler: Any = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    merged: bool = True,
    **kwargs: Any,
) -> ManyResult:
    """Reconstruct every input (GeoTIFFs, VRT mosaics, folders of them) on Dask; one GeoPackage per input
    in ``out`` (a folder, created), plus ``merged.gpkg`` with ``merged``.

    Args:
        model: ``.onnx`` path (every worker opens it by the same path), ``None`` for the embedded default,
            or a picklable predictor object (scattered to the workers once).
        options, kwargs: the reconstruct options (:class:`~mlsbrn_geo.options.ReconstructOptions`).
        workers: worker processes of the LocalCluster started when ``scheduler`` is ``None``.
        scheduler: a scheduler address (``tcp://HOST:8786``) or a :class:`distributed.Client`.
        progress: called with (tiles done, tiles in all, "N buildings, ETA S s") for the whole run.
        cancel: stops the run between tiles (:class:`~mlsbrn_geo.errors.Cancelled`); run again to resume.
    """
    from .api import load_model, parse_crs

    t_start = time.perf_counter()
    require_dask()
    opts = ReconstructOptions.from_kwargs(options, **kwargs).validate()
    opts = dataclasses.replace(opts, out_crs=parse_crs(opts.out_crs, "out_crs (CLI: --out-crs)"))
    scenes = find_inputs(inputs)
    out_dir = _out_folder(out)
    model = _model_path(model)
    predictor = load_model(model, opts.providers, opts.threads)
    manifest = Manifest(out_dir, _settings(opts, predictor))
    threads = _threads(opts, workers, scheduler is None)
    plans = [_plan_scene(s, predictor.metadata, opts, manifest, threads) for s in scenes]
    manifest.save()
    client, owned = _open_client(workers, scheduler)
    try:
        run = _Run(client, out_dir, predictor, opts, manifest, plans, progress, cancel, t_start)
        run.go(model if model is not None else str(predictor.path))
    finally:
        manifest.save()
        for thing in owned:
            thing.close()
    merged_path = write_merged(out_dir, run.outputs) if merged and run.outputs else None
    return ManyResult(
        outputs=run.outputs,
        merged=merged_path,
        manifest=manifest.path,
        tiles=run.total,
        tiles_run=run.ran,
        buildings=sum(run.counts.values()),
        seconds=time.perf_counter() - t_start,
        buildings_per_input=dict(run.counts),
    )


def _out_folder(out: PathLike) -> Path:
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError(f"output {out} is a file; give a folder (it is created) for reconstruct-many")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder {out} ({exc.strerror}); choose another") from None
    return p.resolve()


class _Run:
    """The client's loop: submit the missing tiles, save each as it comes in, finish inputs as they
    complete, report progress, stop on cancel (the manifest keeps what is done)."""

    def __init__(
        self,
        client: Any,
        out: Path,
        predictor: Predictor,
        opts: ReconstructOptions,
        manifest: Manifest,
        plans: List[ScenePlan],
        progress: Optional[ProgressCallback],
        cancel: Optional[CancelToken],
        t_start: float,
    ) -> None:
        self.client, self.out, self.predictor, self.opts = client, out, predictor, opts
        self.manifest, self.plans, self.progress, self.cancel = manifest, plans, progress, cancel
        self.t_start = t_start
        self.total = sum(len(p.run_plan.tiles) for p in plans)
        self.done = {p.scene.key: p.done(out) for p in plans}
        self.ran = 0
        self.outputs: Dict[str, Path] = {}
        self.counts: Dict[str, int] = {}

    def _n_done(self) -> int:
        return sum(len(d) for d in self.done.values())

    def _report(self, t_first: float) -> None:
        n = self._n_done()
        per_tile = (time.perf_counter() - t_first) / self.ran if self.ran else float("nan")
        eta = per_tile * (self.total - n)
        found = sum(self.counts.values()) + sum(
            sum(d.values()) for k, d in self.done.items() if k not in self.counts
        )
        eta_text = f"ETA {eta:.0f} s" if eta == eta else "ETA ?"
        report(self.progress, n, self.total, f"{found} buildings, {eta_text}")

    def _submit(self, model_ref: Any) -> Dict[Any, Tuple[ScenePlan, int]]:
        token = uuid.uuid4().hex[:8]
        futures: Dict[Any, Tuple[ScenePlan, int]] = {}
        for sp in self.plans:
            for job in sp.run_plan.tiles:
                if job.index in self.done[sp.scene.key]:
                    continue
                key = f"mlsbrn-tile-{sp.scene.key}-{job.index}-{token}"
                f = self.client.submit(run_tile_task, sp.task, model_ref, job, key=key, retries=RETRIES)
                futures[f] = (sp, job.index)
        return futures

    def go(self, model: Union[str, Predictor]) -> None:
        """Run what is missing; :class:`Cancelled` (or ``KeyboardInterrupt``) leaves a resumable state."""
        distributed = require_dask()
        for sp in self.plans:  # inputs already complete (a resumed run): finish them now
            self._maybe_finish(sp)
        model_ref = (
            model if isinstance(model, str) else self.client.scatter(model, broadcast=True, hash=False)
        )
        pending = self._submit(model_ref)
        t_first = time.perf_counter()
        self._report(t_first)
        try:
            arrivals = distributed.as_completed(list(pending))
            while pending:
                check(self.cancel)
                ready = arrivals.next_batch(block=False) if arrivals.has_ready() else []
                if not ready:
                    time.sleep(0.05)  # cancel (and Ctrl-C) are seen within this
                    continue
                for f in ready:
                    sp, _ = pending.pop(f)
                    self._take(sp, _result(f))
                    self._report(t_first)
            check(self.cancel)
        except Cancelled:
            raise Cancelled(
                f"cancelled; {self._n_done()} of {self.total} tiles are done and kept in {self.out}: run the "
                "same call again to resume"
            ) from None
        finally:
            if pending:
                self.client.cancel(list(pending))

    def _take(self, sp: ScenePlan, result: Dict[str, Any]) -> None:
        key, index = sp.scene.key, int(result["index"])
        save_tile(self.out, key, result)
        n = len(result["footprints"])
        self.done[key][index] = n
        sp.entry["done"][str(index)] = n
        self.ran += 1
        self.manifest.save(force=False)
        self._maybe_finish(sp)

    def _maybe_finish(self, sp: ScenePlan) -> None:
        """Merge and write the input's GeoPackage once all its tiles are in (kept if written before)."""
        key = sp.scene.key
        if len(self.done[key]) < len(sp.run_plan.tiles) or key in self.outputs:
            return
        if sp.finished(self.out):
            self.outputs[key] = self.out / sp.entry["output"]
            self.counts[key] = int(sp.entry.get("buildings", 0))
            return
        path = finish_scene(self.out, sp, self.predictor, self.opts, self.t_start)
        self.outputs[key] = path
        self.counts[key] = int(sp.entry["buildings"])
        self.manifest.save()


def _result(future: Any) -> Dict[str, Any]:
    """A finished tile task's result; a task that failed on every retry stops the run in one line."""
    try:
        return future.result()
    except MlsbrnError:
        raise
    except Exception as exc:
        if type(exc).__name__ == "KilledWorker":
            raise MlsbrnError(
                f"tile task {future.key} killed its worker {RETRIES + 1} times ({exc}); check the worker "
                "logs and memory (--memory-limit), then run the same command again to resume"
            ) from None
        raise


def finish_scene(
    out: Path, sp: ScenePlan, predictor: Predictor, opts: ReconstructOptions, t_start: float
) -> Path:
    """Merge one input's saved tiles as one process does and write ``OUT/KEY.gpkg``; the manifest entry
    records the file and its building count."""
    from .result import ReconstructionResult
    from .tta import with_tta

    key = sp.scene.key
    results = [load_tile(out, key, job.index) for job in sp.run_plan.tiles]
    _, tta = with_tta(predictor, opts.tta, sp.run_plan.settings.post.score_threshold)
    with RasterSource(sp.scene.path, bands=opts.bands, pixel_coords=opts.pixel_coords) as source:
        done = finish_run(source, predictor, opts, sp.run_plan, results, tta, t_start)
        work_crs = source.work_crs
    choice = done.choice
    res = ReconstructionResult(
        done.buildings,
        done.roofs,
        choice.view,
        choice.source,
        done.run,
        metric_crs=work_crs,
        tiles=done.tiles,
    )
    path = out / f"{key}.gpkg"
    res.to_gpkg(path, overwrite=True)
    sp.entry["output"] = path.name
    sp.entry["buildings"] = len(done.buildings)
    return path


def write_merged(out: Path, outputs: Dict[str, Path]) -> Path:
    """All inputs' buildings and roofs in ``OUT/merged.gpkg`` (the first input's CRS; column ``input``).

    Inputs are not merged with each other: buildings of two overlapping scenes stay two (a VRT mosaic
    is one input, so its scene seams are tile seams and are merged)."""
    import geopandas as gpd
    import pandas as pd

    from .writers.gpkg import write_gpkg

    layers: Dict[str, List[Any]] = {"buildings": [], "roofs": []}
    crs = None
    for key, path in outputs.items():
        for layer in layers:
            gdf = gpd.read_file(path, layer=layer)
            crs = crs if crs is not None else gdf.crs
            if gdf.crs is not None and crs is not None and gdf.crs != crs:
                gdf = gdf.to_crs(crs)
            gdf.insert(0, "input", key)
            layers[layer].append(gdf)
    merged = {k: gpd.GeoDataFrame(pd.concat(v, ignore_index=True), crs=crs) for k, v in layers.items()}
    target = out / MERGED_NAME
    write_gpkg(merged["buildings"], merged["roofs"], target, run={"inputs": list(outputs)}, overwrite=True)
    return target
