"""The run loop: dataset -> SLAM system -> results folder and viewer.

``Pipeline`` owns I/O: it builds the dataset and the system from a ``RunConfig``, feeds frames,
writes results as they are produced, and evaluates against ground truth at the end. A crash,
Ctrl-C or SIGTERM still leaves a readable results folder (poses, keyframes, timings, map so far)
whose ``metrics.json`` says how the run ended (``status``, see ``app.results.STATUSES``); the
first Ctrl-C or SIGTERM stops the run after the current frame, a second Ctrl-C at once.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import threadpoolctl

from app.config import RunConfig, dump_config
from app.results import ResultsWriter, make_run_dir, point_latest
from app.viewer import NullViewer, Viewer
from slam.backend import Backend
from slam.depth import resolve_depth_source
from slam.datasets import Dataset, build_dataset
from slam.errors import ConfigError, DepthError, OutputError, SemslamError
from slam.files import describe_os_error
from slam.metrics import evaluate
from slam.place_memory import PlaceMemory
from slam.relocalization import Relocalizer
from slam.paths import DEFAULT_DEPTH_WEIGHTS, default_depth_weights
from slam.system import SlamSystem

log = logging.getLogger(__name__)


TRACKED_STATES = ("INIT", "OK", "RELOCALIZED")
"""Frame states with an estimated pose; ``WAIT`` (before the map started) and ``LOST`` have none."""


@dataclass
class RunSummary:
    """What a run reports, however it ended.

    ``status``: "finished", "interrupted" (Ctrl-C / SIGTERM: ``signal`` names it), "crashed"
    (``error`` says why) or "failed" (it ran to the end but never initialised, or tracked fewer
    than ``min_tracked_fraction`` of its frames: ``error`` says so). ``n_before_init``: frames
    before the first map started; ``n_lost``: frames whose pose is only a prediction.
    """

    run_dir: Path
    n_frames: int = 0
    n_keyframes: int = 0
    n_map_points: int = 0
    n_lost: int = 0
    n_before_init: int = 0
    fps: float = 0.0
    status: str = "running"
    signal: str | None = None
    error: str | None = None
    metrics: dict | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def interrupted(self) -> bool:
        """True when the run stopped before the end of its frames (interrupted or crashed)."""
        return self.status in ("interrupted", "crashed")

    @property
    def n_tracked(self) -> int:
        return self.n_frames - self.n_lost - self.n_before_init


class _StopRequest:
    """SIGINT / SIGTERM while running: the first one asks the loop to stop after the current frame
    (so every file ends on a whole frame); a second SIGINT raises KeyboardInterrupt at once.
    Installed only in the main thread (elsewhere Python has no signal handlers)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def __enter__(self) -> "_StopRequest":
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        log.warning("%s: stopping after the current frame (Ctrl-C again to stop at once)", signal.Signals(signum).name)

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def build_predictor(cfg: RunConfig):
    """The learned depth network for ``--depth net``, or None when no weights are configured."""
    if cfg.slam.depth.source != "net" or not cfg.slam.depth.weights:
        return None
    try:
        from nets.depth import load_depth_predictor  # the depth-network issue delivers this
    except ImportError:
        raise DepthError("--depth net: the depth network module (nets/depth.py) is not part of this version yet; use --depth sensor or stereo") from None
    return load_depth_predictor(cfg.slam.depth.weights, backend=cfg.slam.depth.net_backend)


def build_semantic_map(cfg: RunConfig, camera, system: SlamSystem):
    """The semantic map with the configured detector, attached to ``system``; None when turned off.

    A detector whose weights are missing from the default places is a warning, not a failure: the
    run goes on without labels. An unknown name, or weights given explicitly that cannot be
    loaded, is an error.
    """
    name = cfg.detector.name
    if name == "none":
        return None
    from maps.semantic_map import SemanticMap
    from nets.detector import available_detectors

    if name not in ("oracle", *available_detectors()):
        raise ConfigError(f"detector.name: unknown detector {name!r}; expected one of none, oracle, {', '.join(available_detectors())}")
    if cfg.detector.weights and not Path(cfg.detector.weights).expanduser().exists():
        raise ConfigError(f"detector.weights: {cfg.detector.weights}: no such file or folder")
    for cls, model in (cfg.semantic.object_models or {}).items():
        if not Path(model).expanduser().is_file():
            raise ConfigError(f"semantic.object_models.{cls}: {model}: no such file; expected a PLY/PCD point cloud in metres")
    if name == "oracle":
        from maps.oracle import OracleDetector

        log.warning("semantic map uses the oracle stand-in (ground-truth boxes of the synthetic scene), not a detector")
        detector = OracleDetector()
    else:
        from nets.detector import build_detector

        try:
            detector = build_detector(cfg.detector)
        except SemslamError as e:
            if cfg.detector.weights:
                raise
            log.warning("no semantic map: %s", e)
            return None
    return SemanticMap(cfg.semantic, detector, camera).attach(system)


def build_place_encoder(cfg: RunConfig):
    """The configured place encoder for loop proposals, or None (loop closing off)."""
    lc = cfg.loops
    if lc.encoder == "none":
        return None
    if lc.encoder == "gem":
        from nets.place_gem import GemPlaceEncoder

        if lc.weights:
            return _load_weights(GemPlaceEncoder, lc.weights, "MobileNetV2 weights for the GeM place encoder")
        return GemPlaceEncoder(None)
    if lc.encoder in ("auto", "orb_bow"):
        from slam.bow import OrbBowPlaceEncoder, OrbVocabulary

        vocabulary = _load_weights(OrbVocabulary.load, lc.vocabulary, "an ORB vocabulary .npz") if lc.vocabulary else None
        return OrbBowPlaceEncoder(vocabulary)
    from nets.place_db import MetricNetEncoderConfig, build_metricnet_encoder

    return build_metricnet_encoder(MetricNetEncoderConfig(weights=lc.weights, checkpoint=lc.checkpoint))


class Pipeline:
    """One SLAM run over a dataset."""

    def __init__(self, cfg: RunConfig, viewer: Viewer | None = None, dataset: Dataset | None = None):
        self.cfg = cfg
        d = cfg.dataset
        self.dataset = dataset or build_dataset(d.loader, d.path, d.sequence, **d.options)
        n = len(self.dataset)
        if n == 0:
            raise SemslamError(f"{d.path or d.loader}: the sequence has no frames")
        if d.start >= n:
            raise SemslamError(f"--start {d.start} is past the end of the sequence ({n} frames)")
        stop = n if d.n_frames is None else min(n, d.start + d.n_frames)
        self.indices = range(d.start, stop)
        depth = cfg.slam.depth
        shipped = default_depth_weights() if depth.shipped_weights and not depth.weights else None
        resolved = resolve_depth_source(depth.source, self.dataset.has_depth, self.dataset.has_stereo, depth.weights,
                                        shipped is not None and depth.auto_shipped_net)
        update: dict = {}
        if resolved != depth.source:
            log.info("depth auto: %s", resolved)
            update["source"] = resolved
        if resolved == "net" and not depth.weights and shipped is not None:
            log.info("depth net: the shipped model %s", shipped)
            update["weights"] = str(shipped)
        elif depth.weights and (real := str(Path(depth.weights).expanduser().resolve())) != depth.weights:
            # Recorded as the real file: a path through results/.../latest would point into this run's
            # own folder once it becomes the latest (and break a later --from-run on it).
            update["weights"] = real
        if update:
            cfg = cfg.model_copy(update={"slam": cfg.slam.model_copy(update={"depth": depth.model_copy(update=update)})})
            self.cfg = cfg
        _check_depth_source(cfg, self.dataset)
        self.system = SlamSystem(cfg.slam, self.dataset.camera, predictor=build_predictor(cfg))
        self.semantic = build_semantic_map(cfg, self.dataset.camera, self.system)
        mode = cfg.loops.graph_mode
        if mode == "auto":
            mode = "sim3" if cfg.slam.depth.source in ("net", "mono") else "se3"
        bcfg = cfg.backend.model_copy(update={"pose_graph": cfg.backend.pose_graph.model_copy(update={"mode": mode})})
        self._writer: ResultsWriter | None = None
        encoder = build_place_encoder(cfg)
        places = None if encoder is None else PlaceMemory(encoder)
        self.backend = Backend(bcfg, self.system.frontend, places, on_record=self._on_loop)
        self.system.add_keyframe_listener(self.backend.on_keyframe, prepare=self.backend.prepare)
        fe = self.system.frontend
        fe.relocalizer = Relocalizer(cfg.slam.relocalization, self.dataset.camera, fe.keyframes, fe.map, places)
        self.loaded_map = self._load_map()
        self.map_stats: dict = {"save_ms": [], "bytes": None}
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(cfg.torch_threads)
        self.viewer = viewer or NullViewer()
        self.trajectory: list[tuple[int, float, np.ndarray]] = []
        """Per frame: (index, timestamp_s, T_world_cam as tracked); corrected poses come from the back end."""
        self.latency_ms: list[float] = []
        """Per frame: its time on the tracking thread (sync: load, depth, tracking, outputs; concurrent:
        from the end of the previous frame, waits included), whose mean is 1 / fps."""
        self._before_init: set[int] = set()
        """Frames before the map started (``WAIT``): they have no pose and stay out of the evaluation."""

    def _load_map(self):
        """Start from the saved map of ``--map`` (``maps.map_file``); None without one."""
        mc = self.cfg.map
        if mc.localize and not mc.load:
            raise ConfigError("--localize needs --map MAP: localisation tracks against a saved map")
        if not mc.load:
            return None
        from maps.map_file import read_map, restore_map

        saved = read_map(mc.load)
        restore_map(saved, self.system, self.backend, self.semantic)
        self.system.frontend.localize_only = mc.localize
        return saved

    def _save_map(self, writer: ResultsWriter) -> None:
        """Write ``map.npz`` (atomically) into the results folder."""
        if not self.cfg.map.save or not self.system.keyframes:
            return
        from maps.map_file import MAP_FILE, map_contents, save_map

        t0 = time.thread_time()
        d = self.cfg.dataset
        sessions = list(self.loaded_map.manifest.get("sessions", [])) if self.loaded_map is not None else []
        sessions.append({"results": str(writer.dir), "frames": [self.indices.start, self.indices.stop - 1],
                         "mode": "localize" if self.cfg.map.localize else "mapping",
                         "loaded": None if self.loaded_map is None else str(self.loaded_map.path)})
        manifest, arrays = map_contents(self.system, self.backend, self.semantic,
                                        {"loader": d.loader, "path": d.path, "sequence": d.sequence}, sessions=sessions)
        path = save_map(writer.dir / MAP_FILE, manifest, arrays)
        self.map_stats["save_ms"].append((time.thread_time() - t0) * 1000.0)
        self.map_stats["bytes"] = path.stat().st_size

    def map_summary(self) -> dict:
        """The ``map`` section of ``metrics.json``: what was loaded, relocalisations, the saved file."""
        fe = self.system.frontend
        out = {"loaded": None, "localize_only": fe.localize_only,
               "relocalization_calls": fe.relocalizer.n_calls if fe.relocalizer is not None else 0}
        if self.loaded_map is not None:
            c = self.loaded_map.manifest["counts"]
            out["loaded"] = {"path": str(self.loaded_map.path), "keyframes": c["keyframes"],
                             "map_points": c["map_points_alive"], "read_ms": self.loaded_map.load_ms}
        n_kf = len(self.system.keyframes)
        save = self.map_stats["save_ms"]
        out.update({"saved_bytes": self.map_stats["bytes"], "keyframes": n_kf,
                    "bytes_per_keyframe": None if not self.map_stats["bytes"] else self.map_stats["bytes"] / max(n_kf, 1),
                    "save_cpu_ms_last": save[-1] if save else None})
        return out

    def _on_loop(self, row: dict) -> None:
        if self._writer is not None:
            self._writer.loop(row)
        if self.semantic is not None and row.get("status") == "accepted":
            self.semantic.on_correction()

    def tracked_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and poses (N, 4, 4) of every processed frame as tracked (before loop corrections)."""
        return (np.array([t for _, t, _ in self.trajectory]),
                np.array([T for _, _, T in self.trajectory]).reshape(-1, 4, 4))

    def final_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and poses (N, 4, 4) of every processed frame, following pose-graph corrections."""
        t_tracked, P_tracked = self.tracked_poses()
        idx, poses = self.backend.trajectory()
        if len(idx) != len(t_tracked):
            # Frames before the first keyframe (no map yet) keep their tracked pose.
            by_index = dict(zip(idx.tolist(), poses))
            poses = np.array([by_index.get(i, P_tracked[k]) for k, (i, _, _) in enumerate(self.trajectory)]).reshape(-1, 4, 4)
        return t_tracked, poses

    def run(self, progress: bool = True) -> RunSummary:
        """Process the frames, writing results as they come; returns the summary.

        A finished, failed or interrupted run returns its summary (``status`` says which); an
        exception is re-raised after the crash record is written (status "crashed", a note on the
        exception names the results folder). BLAS and OpenCV keep to ``blas_threads`` and
        ``opencv_threads`` meanwhile (restored afterwards).
        """
        import cv2

        cv_threads = cv2.getNumThreads()
        n_cv = self.cfg.opencv_threads or (1 if self.system.concurrent else cv_threads)
        with threadpoolctl.threadpool_limits(self.cfg.blas_threads, user_api="blas"):
            cv2.setNumThreads(n_cv)
            try:
                return self._run(progress)
            finally:
                cv2.setNumThreads(cv_threads)

    def _run(self, progress: bool) -> RunSummary:
        cfg, ds = self.cfg, self.dataset
        run_dir = make_run_dir(cfg.output.out_dir, ds.loader_name, ds.sequence or None)
        writer = ResultsWriter(run_dir)
        self._writer = writer
        summary = RunSummary(run_dir)
        try:
            writer.write_config(dump_config(cfg))
            if ds.gt_poses is not None:
                gt = ds.gt_poses[self.indices.start:self.indices.stop]
                writer.write_gt(ds.timestamps_s[self.indices.start:self.indices.stop], gt)
            writer.metrics(self._live_metrics(summary))
        except BaseException:
            writer.close()
            raise
        gt = None if ds.gt_poses is None else ds.gt_poses[self.indices.start:self.indices.stop]
        log.info("run %s on %s, frames %d..%d, depth %s", run_dir, ds.description, self.indices.start, self.indices.stop - 1, cfg.slam.depth.source)
        totals: dict[str, float] = {}
        t_start = time.perf_counter()
        bar = None
        frames = None
        lock = _HeldLock(self.system.lock)
        error: BaseException | None = None
        with _StopRequest() as stop:
            try:
                self.viewer.start(ds.camera, gt)
                bar = _progress(progress, len(self.indices))
                t_flush = time.perf_counter()
                kf_flushed = 0
                maps_due = _MapWrites(cfg.output.map_every_n_keyframes, cfg.output.map_write_growth)
                frames = self._frames()
                t_end = time.perf_counter()
                for i, (frame, t_load, depth_pre, t_depth, detected), _ in frames:
                    if stop.signum is not None:
                        break
                    t0 = time.perf_counter()
                    result, depth = self.system.process(frame, depth_pre, detected)
                    if t_depth is not None:
                        result.timings_ms["depth"] = t_depth  # computed ahead, in the prefetch thread (features too)
                    t_out = time.perf_counter()
                    lock.__enter__()
                    self.system.frontend.follow_reference(result)
                    self.backend.add_frame(result)
                    kfs = self.system.keyframes
                    self.trajectory.append((i, result.timestamp_s, result.T_world_cam))
                    # The frame's row first, then its keyframe: keyframes.csv never runs ahead of the poses.
                    writer.frame(result, (time.perf_counter() - t0) * 1000.0, self.system.frontend.map_id)
                    if result.keyframe_id is not None:
                        writer.keyframe(kfs[result.keyframe_id])
                        if maps_due.due(len(kfs)):
                            self._write_maps(writer)
                            maps_due.written(len(kfs))
                            kf_flushed, t_flush = len(kfs), time.perf_counter()
                    summary.n_frames += 1
                    summary.n_lost += result.state == "LOST"
                    if result.state == "WAIT":
                        summary.n_before_init += 1
                        self._before_init.add(i)
                    if summary.n_frames == 1:
                        point_latest(run_dir)
                    if time.perf_counter() - t_flush > cfg.output.status_every_s:
                        # A killed run (kill -9) keeps map points and a status at most this old (the
                        # semantic files, costlier to build, follow map_every_n_keyframes).
                        if len(kfs) > kf_flushed:
                            writer.map_points(self.system.frontend.map, kfs)
                            kf_flushed = len(kfs)
                        writer.metrics(self._live_metrics(summary))
                        t_flush = time.perf_counter()
                    t_out = (time.perf_counter() - t_out) * 1000.0
                    self.viewer.update(frame, result, depth, self)
                    lock.__exit__()
                    # The frame's time on the tracking thread, from the end of the previous frame (so
                    # it includes waiting for the prefetched frame); its mean is 1 / fps.
                    total, t_end = (time.perf_counter() - t_end) * 1000.0, time.perf_counter()
                    if not self.system.concurrent:
                        total = (t_end - t0) * 1000.0 + t_load  # sync: load, depth and tracking in turn
                    for k, v in {"load": t_load, **result.timings_ms, "output": t_out, "total": total}.items():
                        totals[k] = totals.get(k, 0.0) + v
                    self.latency_ms.append(total)
                    if bar is not None:
                        bar.step(result, len(kfs), self.system.frontend.map.n_alive)
            except KeyboardInterrupt:
                stop.signum = signal.SIGINT
            except BaseException as e:  # noqa: BLE001 (recorded, then re-raised)
                error = e
            lock.release_if_held()
            if frames is not None:
                frames.close()
            error = self._stop_workers(error)
            if error is None and stop.signum is not None:
                summary.status, summary.signal = "interrupted", signal.Signals(stop.signum).name
                log.warning("interrupted (%s) after %d frames; writing what was computed", summary.signal, summary.n_frames)
            elif error is not None:
                summary.status, summary.error = "crashed", _one_line(error)
            if bar is not None:
                bar.close()
            error = self._finish(writer, summary, totals, time.perf_counter() - t_start, error)
            try:
                self.viewer.close()
            except Exception as e:  # noqa: BLE001 (the results are written; the viewer is not worth a crash)
                log.warning("viewer: %s", _one_line(e))
        if error is not None:
            error.add_note(f"the run stopped after {summary.n_frames} frames; partial results in {run_dir} (status crashed)")
            raise error
        return summary

    def _frames(self):
        """(index, (frame, load ms, depth or False, depth ms, features), ms) per frame: read here
        (sync), or by a prefetch thread two frames ahead with the frame's depth and features
        (concurrent, ``SlamSystem.prepare``)."""
        ds = self.dataset
        if not self.system.concurrent:
            return _SyncFrames(ds, self.indices)
        from slam.concurrency import Prefetcher

        def load(i):
            t0 = time.perf_counter()
            frame = ds[i]
            return frame, (time.perf_counter() - t0) * 1000.0, *self.system.prepare(frame)

        return Prefetcher(load, self.indices, depth=2)

    def _stop_workers(self, error: BaseException | None) -> BaseException | None:
        """Concurrent mode: let the keyframe worker finish every queued keyframe (a Ctrl-C too: the
        keyframes tracked so far are mapped and written), then stop it (and the BA process, if any)."""
        try:
            self.system.close()
        except Exception as e:  # noqa: BLE001 (the worker's error: the run crashed)
            if error is None:
                return e
            log.warning("keyframe worker: %s", _one_line(e))
        except KeyboardInterrupt:
            log.warning("keyframe worker not drained (second Ctrl-C); writing what is mapped")
        return error

    def _write_maps(self, writer: ResultsWriter) -> None:
        writer.map_points(self.system.frontend.map, self.system.keyframes)
        if self.semantic is not None:
            self.semantic.write(writer.dir)
        self._save_map(writer)

    def _live_metrics(self, summary: RunSummary) -> dict:
        """The counts so far, as ``metrics.json`` holds them while the run goes."""
        return {"status": summary.status, "signal": summary.signal, "error": summary.error,
                "interrupted": summary.interrupted, "frames": summary.n_frames,
                "frames_planned": len(self.indices), "frames_tracked": summary.n_tracked,
                "frames_before_init": summary.n_before_init, "lost_frames": summary.n_lost,
                "keyframes": len(self.system.keyframes), "map_points": self.system.frontend.map.n_alive,
                "depth_source": self.cfg.slam.depth.source,
                "depth_weights": self.cfg.slam.depth.weights if self.cfg.slam.depth.source == "net" else None,
                "init_frame": self.system.frontend.init_frame}

    def _judge(self, summary: RunSummary) -> None:
        """A run that ran to the end but never initialised or tracked too little is "failed"."""
        n, cfg = summary.n_frames, self.cfg
        if summary.status != "finished" or n == 0:
            return
        counts = f"{summary.n_before_init} before initialisation, {summary.n_lost} lost"
        if summary.n_keyframes == 0 and cfg.slam.depth.source == "mono":
            summary.status = "failed"
            summary.error = (f"tracking never started: no two of the {n} frames gave a monocular initialisation "
                             f"(too little texture or parallax, or a camera that only rotates?); the last attempt: "
                             f"{self.system.frontend.initializer.last_reason or 'no reference frame'}")
        elif summary.n_keyframes == 0:
            need = cfg.slam.frontend.min_init_points
            summary.status = "failed"
            summary.error = (f"tracking never started: none of the {n} frames had the {need} keypoints with valid "
                             f"{cfg.slam.depth.source} depth a map needs (uniform, dark or depthless images?)")
        elif summary.n_tracked < cfg.min_tracked_fraction * n:
            summary.status = "failed"
            summary.error = (f"tracked only {summary.n_tracked} of {n} frames ({100.0 * summary.n_tracked / n:.0f} %; "
                             f"{counts}), under min_tracked_fraction {cfg.min_tracked_fraction}")

    def _finish(self, writer: ResultsWriter, summary: RunSummary, totals: dict, wall_s: float,
                error: BaseException | None) -> BaseException | None:
        """Rewrite poses with keyframe corrections, write the map and the metrics with the run's status.

        Returns the error that stopped the run, or the first one met here (a full disk), else None.
        """
        sysm = self.system
        summary.n_keyframes = len(sysm.keyframes)
        summary.n_map_points = sysm.frontend.map.n_alive
        summary.fps = summary.n_frames / wall_s if wall_s > 0 else 0.0
        summary.timings_ms = {k: v / max(summary.n_frames, 1) for k, v in totals.items()}
        if summary.status == "running":
            summary.status = "finished"
        self._judge(summary)
        if error is not None:
            writer.log_to_file(logging.ERROR, f"run crashed after {summary.n_frames} frames: {summary.error}")
            if not isinstance(error, SemslamError):
                import traceback

                writer.log_to_file(logging.ERROR, "".join(traceback.format_exception(error)).rstrip())
        elif summary.status == "failed":
            writer.log_to_file(logging.ERROR, f"run failed: {summary.error}")
        metrics = self._live_metrics(summary)
        try:
            self._final_outputs(writer, summary, metrics)
        except Exception as e:  # noqa: BLE001 (a disk gone full or read-only, or the error that stopped the run, again)
            # Say so in the status if that still can be written; the first error is the one reported.
            if error is None:
                error = OutputError(f"{e.filename or writer.dir}: cannot write ({describe_os_error(e)})") if isinstance(e, OSError) else e
                summary.status, summary.error = "crashed", _one_line(error)
                writer.log_to_file(logging.ERROR, f"run crashed while writing its results: {summary.error}")
            else:
                writer.log_to_file(logging.WARNING, f"final outputs incomplete: {_one_line(e)}")
            metrics.update(self._live_metrics(summary))
        try:
            summary.metrics = metrics
            writer.metrics(metrics)
        except OutputError as e:
            log.debug("metrics.json not written: %s", e)
        if self.cfg.output.plots and summary.metrics and "trajectory" in summary.metrics:
            _write_plots(writer.dir)
        writer.close()
        return error

    def _final_outputs(self, writer: ResultsWriter, summary: RunSummary, metrics: dict) -> None:
        sysm = self.system
        lat = np.asarray(self.latency_ms)
        metrics.update({"fps": summary.fps, "timings_ms_per_frame": summary.timings_ms,
                        "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                       "max": float(lat.max())} if len(lat) else None,
                        "concurrency": self.system.concurrency_summary()})
        predictor = getattr(sysm.depth_source, "predictor", None)
        if hasattr(predictor, "cost_summary"):
            metrics["depth_net"] = {"weights": self.cfg.slam.depth.weights, **predictor.cost_summary()}
        if not summary.n_frames:
            return
        ts, poses = self.final_poses()
        writer.poses.rewrite(ts, poses)
        recorded = {i for i, _, _ in self.trajectory}
        writer.rewrite_keyframes([kf for kf in sysm.keyframes if kf.frame_index in recorded])
        writer.map_points(sysm.frontend.map, sysm.keyframes)
        ds = self.dataset
        if ds.gt_poses is not None and summary.n_frames >= 3:
            sl = slice(self.indices.start, self.indices.start + summary.n_frames)
            # Frames before initialisation have no pose: the evaluation covers the frames after it.
            has_pose = np.array([i not in self._before_init for i, _, _ in self.trajectory])
            gt_t, gt_P = ds.timestamps_s[sl][has_pose], ds.gt_poses[sl][has_pose]
            try:
                metrics["trajectory"] = evaluate(ts[has_pose], poses[has_pose], gt_t, gt_P)
                if self.backend.n_corrections:
                    t_tr, P_tr = self.tracked_poses()
                    metrics["trajectory_before_loops"] = evaluate(t_tr[has_pose], P_tr[has_pose], gt_t, gt_P)
            except SemslamError as e:
                log.warning("evaluation failed: %s", e)
        metrics["mapping"] = sysm.frontend.mapper.summary()
        metrics["loops"] = self.backend.summary()
        if self.semantic is not None:
            self.semantic.write(writer.dir)
            metrics["semantic"] = self.semantic.summary()
        self._save_map(writer)
        metrics["map"] = self.map_summary()


class _SyncFrames:
    """The frames of ``indices`` read in order on this thread (sync mode), as ``Prefetcher`` yields them."""

    def __init__(self, ds: Dataset, indices: range):
        self.ds, self.indices = ds, indices

    def __iter__(self):
        for i in self.indices:
            t0 = time.perf_counter()
            frame = self.ds[i]
            t_load = (time.perf_counter() - t0) * 1000.0
            yield i, (frame, t_load, False, None, None), t_load

    def close(self) -> None:
        pass


class _MapWrites:
    """When the whole-map files (semantic files, ``map.npz``) are rewritten during a run: at the
    first keyframe, then once the map has ``every`` more keyframes and ``growth`` times as many as
    at the last write (``OutputConfig.map_write_growth``). By keyframe counts alone, so a
    ``--sync`` run writes at the same keyframes every time."""

    def __init__(self, every: int, growth: float):
        self.every, self.growth = every, growth
        self._kf_written: int | None = None

    def due(self, n_keyframes: int) -> bool:
        last = self._kf_written
        return last is None or (n_keyframes - last >= self.every and n_keyframes >= self.growth * last)

    def written(self, n_keyframes: int) -> None:
        self._kf_written = n_keyframes


class _HeldLock:
    """The map lock as the run loop holds it around a frame's outputs; released once after an exception."""

    def __init__(self, lock):
        self._lock, self._held = lock, False

    def __enter__(self):
        self._lock.__enter__()
        self._held = True

    def __exit__(self, *exc):
        self._held = False
        self._lock.__exit__()

    def release_if_held(self) -> None:
        if self._held:
            self.__exit__()


def _load_weights(load, path, what: str):
    """``load(path)``, with any failure to read the file as one ``ConfigError`` naming it."""
    try:
        return load(path)
    except SemslamError:
        raise
    except Exception as e:  # noqa: BLE001 (torch / numpy raise many kinds for a bad file)
        raise ConfigError(f"{path}: not {what} ({_one_line(e)[:160]})") from None


def _one_line(e: BaseException) -> str:
    """The exception as one line: its message (its type too when it is not one of ours)."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text if isinstance(e, SemslamError) else f"{type(e).__name__}: {text}"


def _check_depth_source(cfg: RunConfig, ds: Dataset) -> None:
    """Refuse a depth source the dataset cannot feed, naming the ones it can."""
    src = cfg.slam.depth.source
    can = [f"--depth {s}" for s, ok in (("sensor", ds.has_depth), ("stereo", ds.has_stereo)) if ok]
    others = f"; this dataset also works with {' or '.join(can)}" if can else ""
    if src == "net" and not cfg.slam.depth.weights:
        why = "shipped_weights is off" if not cfg.slam.depth.shipped_weights else f"weights/{DEFAULT_DEPTH_WEIGHTS} is not in this checkout"
        raise DepthError(f"--depth net needs --depth-weights PATH (a checkpoint of `semslam train depth`; {why}){others}")
    if src == "sensor" and not ds.has_depth:
        alt = " or ".join(can + ["--depth net --depth-weights PATH"])
        raise DepthError(f"{ds.loader_name}: the dataset has no depth sensor; use {alt}")
    if src == "stereo" and not ds.has_stereo:
        alt = " or ".join(can + ["--depth net --depth-weights PATH"])
        raise DepthError(f"{ds.loader_name}: the dataset has no rectified stereo pair; use {alt}")


def _write_plots(run_dir: Path) -> None:
    """trajectory.png and errors.png; a figure that cannot be drawn is a warning, never a failed run."""
    try:
        from app.plots import plot_run

        plot_run(run_dir)
    except Exception as e:  # noqa: BLE001 - plotting must not lose a finished run
        log.warning("no plots: %s", e)


class _Bar:
    def __init__(self, total: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("[bold]tracking"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                           TextColumn("{task.fields[info]}"), transient=False)
        self._task = self._p.add_task("run", total=total, info="")
        self._t0 = time.perf_counter()
        self._n = 0
        self._p.start()

    def step(self, result, n_kf: int, n_pts: int) -> None:
        self._n += 1
        fps = self._n / max(time.perf_counter() - self._t0, 1e-9)
        self._p.update(self._task, advance=1, info=f"{fps:5.1f} fps  kf {n_kf}  pts {n_pts}  {result.state} ({result.n_inliers} inl)")

    def close(self) -> None:
        self._p.stop()


def _progress(enabled: bool, total: int) -> _Bar | None:
    return _Bar(total) if enabled else None
