"""The run loop: dataset -> SLAM system -> results folder and viewer.

``Pipeline`` owns I/O: it builds the dataset and the system from a ``RunConfig``, feeds frames,
writes results as they are produced, and evaluates against ground truth at the end. A crash or
Ctrl-C still leaves a readable results folder (poses, keyframes, timings, map so far).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.config import RunConfig, dump_config
from app.results import ResultsWriter, make_run_dir
from app.viewer import NullViewer, Viewer
from slam.backend import Backend
from slam.datasets import Dataset, build_dataset
from slam.errors import SemslamError
from slam.metrics import evaluate
from slam.system import SlamSystem

log = logging.getLogger(__name__)


@dataclass
class RunSummary:
    """What a finished (or interrupted) run reports."""

    run_dir: Path
    n_frames: int = 0
    n_keyframes: int = 0
    n_map_points: int = 0
    n_lost: int = 0
    fps: float = 0.0
    interrupted: bool = False
    metrics: dict | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


def build_predictor(cfg: RunConfig):
    """The learned depth network for ``--depth net``, or None when no weights are configured."""
    if cfg.slam.depth.source != "net" or not cfg.slam.depth.weights:
        return None
    try:
        from nets.depth import load_depth_predictor  # the depth-network issue delivers this
    except ImportError:
        from slam.errors import DepthError

        raise DepthError("--depth net: the depth network module (nets/depth.py) is not part of this version yet; use --depth sensor or stereo") from None
    return load_depth_predictor(cfg.slam.depth.weights)


def build_semantic_map(cfg: RunConfig, camera, system: SlamSystem):
    """The semantic map with the configured detector, attached to ``system``; None when turned off.

    A detector whose weights are missing is a warning, not a failure: the run goes on without labels.
    """
    name = cfg.detector.name
    if name == "none":
        return None
    from maps.semantic_map import SemanticMap
    from slam.errors import SemslamError

    if name == "oracle":
        from maps.oracle import OracleDetector

        log.warning("semantic map uses the oracle stand-in (ground-truth boxes of the synthetic scene), not a detector")
        detector = OracleDetector()
    else:
        from nets.detector import build_detector

        try:
            detector = build_detector(cfg.detector)
        except SemslamError as e:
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

        return GemPlaceEncoder(lc.weights)
    if lc.encoder in ("auto", "orb_bow"):
        from slam.bow import OrbBowPlaceEncoder, OrbVocabulary

        return OrbBowPlaceEncoder(OrbVocabulary.load(lc.vocabulary) if lc.vocabulary else None)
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
        self.system = SlamSystem(cfg.slam, self.dataset.camera, predictor=build_predictor(cfg))
        self.semantic = build_semantic_map(cfg, self.dataset.camera, self.system)
        mode = cfg.loops.graph_mode
        if mode == "auto":
            mode = "sim3" if cfg.slam.depth.source == "net" else "se3"
        bcfg = cfg.backend.model_copy(update={"pose_graph": cfg.backend.pose_graph.model_copy(update={"mode": mode})})
        self._writer: ResultsWriter | None = None
        self.backend = Backend(bcfg, self.system.frontend, build_place_encoder(cfg), on_record=self._on_loop)
        self.system.add_keyframe_listener(self.backend.on_keyframe)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(cfg.torch_threads)
        self.viewer = viewer or NullViewer()
        self.trajectory: list[tuple[int, float, np.ndarray]] = []
        """Per frame: (index, timestamp_s, T_world_cam as tracked); corrected poses come from the back end."""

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
        cfg, ds = self.cfg, self.dataset
        run_dir = make_run_dir(cfg.output.out_dir, ds.loader_name, ds.sequence or None)
        writer = ResultsWriter(run_dir)
        self._writer = writer
        writer.write_config(dump_config(cfg))
        summary = RunSummary(run_dir)
        gt = None
        if ds.gt_poses is not None:
            gt = ds.gt_poses[self.indices.start:self.indices.stop]
            writer.write_gt(ds.timestamps_s[self.indices.start:self.indices.stop], gt)
        log.info("run %s on %s, frames %d..%d, depth %s", run_dir, ds.description, self.indices.start, self.indices.stop - 1, cfg.slam.depth.source)
        self.viewer.start(ds.camera, gt)
        totals: dict[str, float] = {}
        t_start = time.perf_counter()
        bar = _progress(progress, len(self.indices))
        try:
            for i in self.indices:
                t0 = time.perf_counter()
                frame = ds[i]
                t_load = (time.perf_counter() - t0) * 1000.0
                result, depth = self.system.process(frame)
                self.backend.add_frame(result)
                kfs = self.system.keyframes
                t_out = time.perf_counter()
                if result.keyframe_id is not None:
                    writer.keyframe(kfs[result.keyframe_id])
                    if result.keyframe_id % cfg.output.map_every_n_keyframes == 0:
                        writer.map_points(self.system.frontend.map)
                        if self.semantic is not None:
                            self.semantic.write(writer.dir)
                self.trajectory.append((i, result.timestamp_s, result.T_world_cam))
                t_out = (time.perf_counter() - t_out) * 1000.0
                total = (time.perf_counter() - t0) * 1000.0
                writer.frame(result, total)
                for k, v in {"load": t_load, **result.timings_ms, "output": t_out, "total": total}.items():
                    totals[k] = totals.get(k, 0.0) + v
                summary.n_frames += 1
                summary.n_lost += result.state == "LOST"
                self.viewer.update(frame, result, depth, self)
                if bar is not None:
                    bar.step(result, len(kfs), self.system.frontend.map.n_alive)
        except KeyboardInterrupt:
            summary.interrupted = True
            log.warning("interrupted after %d frames; writing what was computed", summary.n_frames)
        finally:
            if bar is not None:
                bar.close()
            self._finish(writer, summary, totals, time.perf_counter() - t_start)
            self.viewer.close()
        return summary

    def _finish(self, writer: ResultsWriter, summary: RunSummary, totals: dict, wall_s: float) -> None:
        """Rewrite poses with keyframe corrections, write the map and the metrics."""
        sysm = self.system
        summary.n_keyframes = len(sysm.keyframes)
        summary.n_map_points = sysm.frontend.map.n_alive
        summary.fps = summary.n_frames / wall_s if wall_s > 0 else 0.0
        summary.timings_ms = {k: v / max(summary.n_frames, 1) for k, v in totals.items()}
        if summary.n_frames:
            ts, poses = self.final_poses()
            writer.poses.rewrite(ts, poses)
            writer.rewrite_keyframes(sysm.keyframes)
            writer.map_points(sysm.frontend.map)
            metrics = {
                "frames": summary.n_frames, "keyframes": summary.n_keyframes, "map_points": summary.n_map_points,
                "lost_frames": summary.n_lost, "fps": summary.fps, "interrupted": summary.interrupted,
                "timings_ms_per_frame": summary.timings_ms,
            }
            ds = self.dataset
            if ds.gt_poses is not None and summary.n_frames >= 3:
                sl = slice(self.indices.start, self.indices.start + summary.n_frames)
                try:
                    metrics["trajectory"] = evaluate(ts, poses, ds.timestamps_s[sl], ds.gt_poses[sl])
                    if self.backend.n_corrections:
                        t_tr, P_tr = self.tracked_poses()
                        metrics["trajectory_before_loops"] = evaluate(t_tr, P_tr, ds.timestamps_s[sl], ds.gt_poses[sl])
                except SemslamError as e:
                    log.warning("evaluation failed: %s", e)
            metrics["mapping"] = sysm.frontend.mapper.summary()
            metrics["loops"] = self.backend.summary()
            if self.semantic is not None:
                self.semantic.write(writer.dir)
                metrics["semantic"] = self.semantic.summary()
            summary.metrics = metrics
            writer.metrics(metrics)
        writer.close()
        if self.cfg.output.plots and summary.metrics and "trajectory" in summary.metrics:
            _write_plots(writer.dir)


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
