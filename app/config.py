"""Run configuration: defaults in code (pydantic), overridden by YAML, then by command-line flags.

Unknown keys are errors so a typo fails loudly. Every run writes its resolved config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from maps.semantic_map import SemanticConfig
from nets.detector import DetectorConfig
from slam.backend import BackendConfig
from slam.depth import DepthConfig
from slam.errors import ConfigError
from slam.system import SlamConfig


class DatasetConfig(BaseModel):
    """Which data to run on."""

    model_config = ConfigDict(extra="forbid")

    loader: str = "synthetic"
    """Dataset loader name (``semslam datasets`` lists them)."""
    path: str | None = None
    """Dataset path (not needed by ``synthetic``)."""
    sequence: str | None = None
    """Sequence inside the dataset (KITTI ``07``), when the loader needs one."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Loader-specific options (e.g. ``camera: fr1`` for TUM, ``n_frames`` for synthetic)."""
    start: int = Field(0, ge=0)
    """First frame to process."""
    n_frames: int | None = Field(None, ge=1)
    """Number of frames to process (all when unset)."""


class OutputConfig(BaseModel):
    """Where and what a run writes."""

    model_config = ConfigDict(extra="forbid")

    out_dir: str = "results"
    """Root of the results folders: ``<out_dir>/<dataset>-<sequence>/<timestamp>/``."""
    map_every_n_keyframes: int = Field(10, ge=1)
    """Rewrite ``map_points.npz``, the semantic files and ``map.npz`` at least this-many keyframes
    apart (and at the end), as ``map_write_growth`` allows."""
    map_write_growth: float = Field(2.0, ge=1.0)
    """The semantic files and ``map.npz`` cost more as the map grows (the semantic map reclusters
    every point; a write holds the map and the frame behind it waits), so after a write at n
    keyframes the next waits for growth x n: the writes at 1, 11, 22, 44, 88, ... keyframes cost
    about growth / (growth - 1) times the last one in all, a share of the run that does not grow
    with its length. The schedule counts keyframes only, so ``--sync`` writes at the same keyframes
    in every run (the recluster carries instance ids over from its last run: a schedule by the
    writes' time, as before, let ``objects.json`` differ between two runs). ``map_points.npz`` and
    ``metrics.json`` still follow ``status_every_s``; after a kill -9 the semantic files and
    ``map.npz`` are those of a map at least 1 / growth of the one reached; the end of a run
    writes them all. 1: every ``map_every_n_keyframes``."""
    status_every_s: float = Field(5.0, gt=0)
    """Rewrite ``metrics.json`` (status "running", counts so far) and, when keyframes were added,
    ``map_points.npz`` at least this often, so a killed run leaves them this fresh (the semantic
    files follow ``map_every_n_keyframes``)."""
    plots: bool = True
    """At the end, write ``trajectory.png`` and ``errors.png`` (``app.plots``) when there is ground truth."""


class MapConfig(BaseModel):
    """The saved map (``maps.map_file``): where a run starts from, and whether it keeps mapping."""

    model_config = ConfigDict(extra="forbid")

    load: str | None = None
    """A saved map (``map.npz``, or the results folder holding it) to start from (``--map``): the
    first frame relocalises into it and the run keeps mapping it (a second session)."""
    localize: bool = False
    """Localisation only (``--localize``, needs ``load``): track against the loaded map, add no
    keyframes or points; lost frames relocalise by place recognition + PnP RANSAC."""
    save: bool = True
    """Write ``map.npz`` into the results folder (with the map points, and at the end)."""


class LoopsConfig(BaseModel):
    """Which place encoder proposes loops, and the graph type."""

    model_config = ConfigDict(extra="forbid")

    encoder: Literal["auto", "gem", "metricnet", "orb_bow", "none"] = "auto"
    """auto: the proposer with the best AP on real loop images, today orb_bow (RTAB-Map corridor set,
    ``semslam eval-loops``: AP 0.650 against GeM 0.495, MetricNet 0.522); gem: GeM over ImageNet
    MobileNetV2 features; metricnet (seed 001; ``checkpoint`` for trained weights); orb_bow: ORB bag
    of words, DBoW2 L1 score (``slam.bow``; ``vocabulary``); none: pose graph without loops."""
    vocabulary: str | None = None
    """ORB vocabulary .npz for orb_bow (default: the committed weights/orb_vocab_k10_L4.npz)."""
    weights: str | None = None
    """MobileNetV2 feature weights for gem/metricnet (default: the registry's ``imagenet_mobilenet_v2``)."""
    checkpoint: str | None = None
    """A trained MetricNet checkpoint (``semslam train metricnet``)."""
    graph_mode: Literal["auto", "se3", "sim3"] = "auto"
    """auto: Sim(3) when depth comes from the learned net (its scale drifts) or there is none (mono:
    the scale drifts too), SE(3) for sensor/stereo.
    Overrides ``backend.pose_graph.mode``."""


class RunConfig(BaseModel):
    """Everything ``semslam run`` uses."""

    model_config = ConfigDict(extra="forbid")

    dataset: DatasetConfig = DatasetConfig()
    """Input data."""
    slam: SlamConfig = SlamConfig(depth=DepthConfig(source="auto"), concurrent=True)
    """Geometric core: depth source (``auto`` by default: sensor, stereo, the network, else mono),
    frontend, and concurrency (on by default; ``--sync`` turns it off)."""
    output: OutputConfig = OutputConfig()
    """Results folder."""
    detector: DetectorConfig = DetectorConfig()
    """Detector run on keyframes for the semantic map (``name: none`` turns the semantic map off;
    ``name: oracle`` uses the synthetic scene's ground-truth boxes, a stand-in for tests and demos)."""
    semantic: SemanticConfig = SemanticConfig()
    """Label fusion and object instances."""
    loops: LoopsConfig = LoopsConfig()
    """Loop proposals."""
    torch_threads: int = Field(1, ge=1)
    """CPU threads for the networks (they run beside the tracker; more threads than cores, or
    sharing cores with other work, makes torch much slower)."""
    blas_threads: int = Field(1, ge=1)
    """Threads of numpy's and scipy's BLAS (OpenBLAS) during a run, set with threadpoolctl. The
    pipeline's own threads already fill the cores, and an idle OpenBLAS thread spins: on KITTI 06
    stereo (2 cores) one BLAS thread gave 9.9 fps against 8.5-8.7 with two."""
    opencv_threads: int | None = Field(None, ge=1)
    """OpenCV's threads during a run (SGBM, ORB). None: one in concurrent mode,
    where the pipeline's threads fill the cores (KITTI 06 stereo: 9.6 / 10.0 fps against 8.9 / 9.2
    with OpenCV on both cores; KITTI 07 unchanged), OpenCV's default in ``--sync``."""
    backend: BackendConfig = BackendConfig()
    """Pose graph and loop verification."""
    map: MapConfig = MapConfig()
    """Saving the map, starting from a saved one, localisation-only mode."""
    min_tracked_fraction: float = Field(0.5, ge=0, le=1)
    """A run that tracks fewer than this fraction of its frames (frames before initialisation and
    lost frames count against it) ends with status "failed" and a non-zero exit; one that never
    initialises always does. 0 turns the fraction check off."""


def _deep_update(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "options" else v
    return out


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Defaults <- YAML file ``path`` <- ``overrides`` (nested dict), validated."""
    data: dict = RunConfig().model_dump()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            y = yaml.safe_load(p.read_text()) or {}
        except (UnicodeDecodeError, OSError) as e:
            raise ConfigError(f"{p}: cannot read it as a text file ({type(e).__name__}); expected a YAML config") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{p}: does not parse as YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(y, dict):
            raise ConfigError(f"{p}: expected a mapping at the top level")
        data = _deep_update(data, y)
    if overrides:
        data = _deep_update(data, overrides)
    try:
        return RunConfig.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        src = f"{path}: " if path else ""
        raise ConfigError(f"{src}{where}: {err['msg']}") from None


def dump_config(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
