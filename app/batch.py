"""Many runs, one table: ``semslam batch SPEC.yaml`` executes a matrix of runs as Ray tasks.

Ray is the engine (https://docs.ray.io: ``ray.init``, ``@ray.remote``, ``ray.wait``); this module
only expands the matrix, hands each run to ``Pipeline(cfg).run()`` (the entry point of
``semslam run``) inside a Ray task, and collects what each run wrote. ``ray.init()`` starts a
local Ray on this machine unless ``address`` names a running cluster (``ray start --head``);
every node of a cluster needs semslam installed and the dataset paths readable at the same place.

A spec (YAML; unknown keys are errors)::

    out_dir: results/batch/kitti-ablation   # the batch folder (runs/, table, plot)
    repeats: 1                             # default repeats of every entry
    resources: {num_cpus: 1, num_gpus: 0}  # Ray resources of one run (threads follow num_cpus)
    overrides: {detector: {name: none}}    # RunConfig keys applied to every run
    runs:
      - name: kitti06
        loader: kitti
        path: ../shared/data/kitti_odometry_06_f0000-0050_stereo
        sequence: "06"
        config: configs/kitti_stereo.yaml  # a preset, as ``semslam run --config``
        n_frames: 30
      - name: synthetic
        loader: synthetic
        depth: sensor
        options: {n_frames: 60}
        variants:                          # the matrix axis: one run per variant (x repeats)
          noise0: {dataset: {options: {n_frames: 60, depth_noise_m: 0.0}}}
          noise8mm: {dataset: {options: {n_frames: 60, depth_noise_m: 0.008}}}
        repeats: 2

Runs are ``entries x variants x repeats``; each has an id (``<name>[-<variant>][-r<k>]``) and
writes ``<out_dir>/runs/<id>/`` holding ``batch_run.json`` (the run's spec, status, one-line error,
wall time, results folder; written when it starts and when it ends) and the usual results folder
``<dataset>-<sequence>/<timestamp>/`` of ``semslam run``. A run whose ``batch_run.json`` and results
say ``finished`` is skipped when the batch is run again (resume), unless its overrides or preset
changed since (``RunTask.fingerprint``); any other is run again. A run
that fails (bad path, tracking failure, crash) is recorded with its one-line error and the batch
goes on. The table (``table.csv``, ``table.md``) and the plot (``comparison.png``) are rebuilt
from the folders after every run, so a batch killed half-way leaves them readable, and
``semslam batch --report DIR`` rebuilds them from any batch folder.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import logging
import os
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from slam.errors import ConfigError, SemslamError
from slam.files import atomic_write_text

log = logging.getLogger(__name__)

RUN_RECORD = "batch_run.json"
"""The per-run record of a batch, in ``<out_dir>/runs/<id>/``."""



RUN_DEFAULTS: dict = {"slam": {"concurrent": False}}
"""Under every run's overrides: a batch runs each run sequentially (``--sync``). Ray already spreads
the runs over the CPUs, one reserved CPU each, and a sync run gives the same figures when repeated."""

class Resources(BaseModel):
    """Ray resources of one run (``ray.remote(num_cpus=..., num_gpus=...)``)."""

    model_config = ConfigDict(extra="forbid")

    num_cpus: float = Field(1.0, gt=0)
    """CPUs Ray reserves for the run; OpenCV, torch and BLAS threads are set to this (at least 1)."""
    num_gpus: float = Field(0.0, ge=0)
    """GPUs Ray reserves for the run (fractions share a GPU)."""


class RunEntry(BaseModel):
    """One line of the matrix: a dataset with its options, expanded over ``variants`` and ``repeats``."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9_.+-]+$")
    """Names the entry's runs (letters, digits, ``_ . + -``)."""
    loader: str
    """Dataset loader, as ``semslam run LOADER`` (``semslam datasets`` lists them)."""
    path: str | None = None
    """Dataset path (relative paths are taken from the folder the batch is started in)."""
    sequence: str | None = None
    """Sequence inside the dataset (KITTI ``06``)."""
    config: str | None = None
    """A YAML preset, as ``semslam run --config``."""
    depth: Literal["sensor", "stereo", "net"] | None = None
    """Depth source, as ``--depth``."""
    depth_weights: str | None = None
    """Depth checkpoint for ``depth: net``, as ``--depth-weights``."""
    start: int | None = Field(None, ge=0)
    """First frame, as ``--start``."""
    n_frames: int | None = Field(None, ge=1)
    """Frames to process, as ``--n-frames``."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Loader options, as ``--opt KEY=VALUE``."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    """RunConfig keys (nested), over the batch's ``overrides``."""
    variants: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Variant name -> RunConfig overrides (over the entry's); one run per variant, none: one run."""
    repeats: int | None = Field(None, ge=1)
    """Repeats of each variant (default: the batch's)."""
    resources: Resources | None = None
    """Ray resources of each run (default: the batch's)."""


class BatchSpec(BaseModel):
    """A ``semslam batch`` spec file."""

    model_config = ConfigDict(extra="forbid")

    out_dir: str = "results/batch"
    """The batch folder: ``runs/<id>/``, ``table.csv``, ``table.md``, ``comparison.png``."""
    repeats: int = Field(1, ge=1)
    """Default repeats of each entry's variants."""
    resources: Resources = Resources()
    """Default Ray resources of one run."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    """RunConfig keys (nested) applied to every run, under each entry's."""
    runs: list[RunEntry] = Field(min_length=1)
    """The matrix."""


@dataclass
class RunTask:
    """One run of the expanded matrix: what the Ray task receives (plain, picklable data)."""

    run_id: str
    entry: str
    variant: str | None
    repeat: int
    sequence_label: str
    """``<loader>-<sequence>`` (or the path's name): the x-axis group of the comparison plot."""
    config_label: str
    """``<entry>[/<variant>]``: the configuration compared within a sequence."""
    config_path: str | None
    overrides: dict
    """The run's RunConfig overrides (dataset, depth, frames, output folder included)."""
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    spec: dict = field(default_factory=dict)
    """The entry as written in the spec, recorded in batch_run.json."""

    @property
    def fingerprint(self) -> str:
        """sha1 of what decides the run's result: its overrides and its preset's text. A finished run
        is skipped on re-run only when its recorded fingerprint is this one (a changed spec runs again)."""
        import hashlib

        preset = Path(self.config_path).read_text() if self.config_path and Path(self.config_path).is_file() else None
        key = json.dumps({"config": self.config_path, "preset": preset, "overrides": self.overrides}, sort_keys=True, default=str)
        return hashlib.sha1(key.encode()).hexdigest()


def _merge(base: dict, over: dict) -> dict:
    """``over`` into ``base``, recursively (loader options included); neither is modified."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_spec(path: str | Path) -> BatchSpec:
    """Read and validate a spec; a bad file, key or loader is a ``ConfigError`` naming it."""
    import yaml

    from slam.datasets import available_datasets

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: batch spec not found; expected a YAML file with a 'runs' list")
    try:
        data = yaml.safe_load(p.read_text())
    except (UnicodeDecodeError, OSError) as e:
        raise ConfigError(f"{p}: cannot read it as text ({type(e).__name__}); expected a YAML batch spec") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: does not parse as YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping with a 'runs' list at the top level")
    try:
        spec = BatchSpec.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"{p}: {where}: {err['msg']}") from None
    loaders = available_datasets()
    for k, r in enumerate(spec.runs):
        if r.loader not in loaders:
            raise ConfigError(f"{p}: runs.{k} ({r.name}): unknown loader {r.loader!r}; expected one of {', '.join(sorted(loaders))}")
    return spec


def expand(spec: BatchSpec, source: str | Path = "spec") -> list[RunTask]:
    """The runs of ``spec``: entries x variants x repeats, each with its composed overrides.

    Every run's configuration is validated here (``app.config.load_config``), so a wrong key or a
    missing preset stops the batch before anything runs; a missing dataset does not (that run
    fails alone, recorded). Duplicate run ids are an error. Relative paths (dataset, preset,
    depth weights, out_dir) are made absolute here, from the folder the batch is started in, so
    that a Ray worker anywhere reads the same files.
    """
    from app.config import load_config

    def absolute(p: str | None) -> str | None:
        return None if p is None else os.path.abspath(os.path.expanduser(p))

    out_root = Path(absolute(spec.out_dir))
    tasks: list[RunTask] = []
    for k, e in enumerate(spec.runs):
        base: dict = {"dataset": {"loader": e.loader, "path": absolute(e.path)}}
        if e.sequence is not None:
            base["dataset"]["sequence"] = e.sequence
        if e.options:
            base["dataset"]["options"] = dict(e.options)
        if e.start is not None:
            base["dataset"]["start"] = e.start
        if e.n_frames is not None:
            base["dataset"]["n_frames"] = e.n_frames
        if e.depth is not None or e.depth_weights is not None:
            base["slam"] = {"depth": {k2: v for k2, v in (("source", e.depth), ("weights", absolute(e.depth_weights))) if v is not None}}
        res = e.resources or spec.resources
        repeats = e.repeats or spec.repeats
        seq = e.sequence or (Path(e.path).name if e.path else None)
        sequence_label = f"{e.loader}-{seq}" if seq else e.loader
        for variant, vover in (e.variants.items() if e.variants else [(None, {})]):
            for r in range(repeats):
                run_id = e.name + (f"-{variant}" if variant else "") + (f"-r{r}" if repeats > 1 else "")
                over = _merge(_merge(_merge(_merge(RUN_DEFAULTS, spec.overrides), base), e.overrides), vover)
                over = _merge(over, {"output": {"out_dir": str(out_root / "runs" / run_id)}})
                where = f"runs.{k} ({run_id})"
                if e.config is not None and not Path(e.config).is_file():
                    raise ConfigError(f"{source}: {where}: config {e.config}: file not found")
                try:
                    load_config(absolute(e.config), over)
                except ConfigError as err:
                    raise ConfigError(f"{source}: {where}: {err}") from None
                tasks.append(RunTask(run_id, e.name, variant, r, sequence_label,
                                     e.name + (f"/{variant}" if variant else ""), absolute(e.config), over,
                                     res.num_cpus, res.num_gpus, e.model_dump(exclude_defaults=True)))
    seen: set[str] = set()
    for t in tasks:
        if t.run_id in seen:
            raise ConfigError(f"{source}: two runs are named {t.run_id!r}; give the entries different names")
        seen.add(t.run_id)
    return tasks


# ---------------------------------------------------------------- one run (inside a Ray task)

def _set_threads(n: int) -> None:
    """OpenCV, torch and BLAS threads of this process: one run per reserved CPU, no oversubscription."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)
    import cv2

    cv2.setNumThreads(n)
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


def _error_line(e: BaseException) -> str:
    """The line ``semslam run`` prints for ``e`` (without ``semslam: error:``), notes included."""
    text = " ".join(str(e).split()) or type(e).__name__
    if not isinstance(e, SemslamError):
        text = f"internal error: {type(e).__name__}: {text}"
    notes = getattr(e, "__notes__", None)
    return text + (f" ({'; '.join(notes)})" if notes else "")


def _write_record(run_root: Path, record: dict) -> None:
    run_root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_root / RUN_RECORD, json.dumps(record, indent=2, default=str))


def _newest_results(run_root: Path, since: float) -> Path | None:
    """The newest results folder (one with metrics.json) made under ``run_root`` after ``since``."""
    found = [m.parent for m in run_root.glob("*/*/metrics.json") if not m.parent.is_symlink() and m.parent.stat().st_mtime >= since - 1]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def execute_run(task: RunTask) -> dict:
    """Run one task through ``Pipeline(cfg).run()`` (what ``semslam run`` does) and record it.

    Returns the record also written to ``runs/<id>/batch_run.json``: ``status`` is the run's own
    (finished, failed, interrupted, crashed) or ``error`` when it stopped before making a results
    folder (a missing dataset); ``error`` is the one line ``semslam run`` would print.
    """
    from app.config import load_config
    from app.pipeline import Pipeline

    threads = max(1, int(task.num_cpus))
    _set_threads(threads)
    run_root = Path(task.overrides["output"]["out_dir"])
    t0, cpu0 = time.time(), time.process_time()
    record = {**{k: v for k, v in asdict(task).items() if k != "overrides"}, "fingerprint": task.fingerprint,
              "status": "running", "error": None,
              "results": None, "host": os.uname().nodename, "pid": os.getpid(), "threads": threads,
              "started": dt.datetime.now().astimezone().isoformat(timespec="seconds"), "wall_s": None, "cpu_s": None}
    _write_record(run_root, record)
    try:
        cfg = load_config(task.config_path, _merge(task.overrides, {"torch_threads": threads}))
        summary = Pipeline(cfg).run(progress=False)
        record.update(status=summary.status, error=summary.error, results=str(summary.run_dir))
    except Exception as e:  # noqa: BLE001 (any failure is this run's, recorded; the batch goes on)
        made = _newest_results(run_root, t0)
        record.update(status="crashed" if made else "error", error=_error_line(e), results=str(made) if made else None)
    record["wall_s"] = round(time.time() - t0, 3)
    record["cpu_s"] = round(time.process_time() - cpu0, 3)
    _write_record(run_root, record)
    return record


# ---------------------------------------------------------------- the batch (driver)

def is_done(out_dir: str | Path, task: RunTask) -> bool:
    """True when ``runs/<id>`` holds a finished run of this very task (its record and its
    metrics.json say finished, and the record's fingerprint is the task's)."""
    from app.results import read_status

    rec = _read_json(Path(out_dir) / "runs" / task.run_id / RUN_RECORD)
    if not rec or rec.get("status") != "finished" or not rec.get("results") or rec.get("fingerprint") != task.fingerprint:
        return False
    m = read_status(rec["results"])
    return bool(m) and m.get("status") == "finished"


def _read_json(p: Path) -> dict | None:
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


@dataclass
class BatchResult:
    """What ``run_batch`` did: every run's record (skipped ones included), and the outputs."""

    records: list[dict]
    skipped: list[str]
    wall_s: float
    table_csv: Path
    table_md: Path
    plot: Path | None

    @property
    def not_finished(self) -> list[dict]:
        return [r for r in self.records if r.get("status") != "finished"]


def run_batch(tasks: list[RunTask], out_dir: str | Path, address: str | None = None, workers: int | None = None,
              progress: bool = True) -> BatchResult:
    """Execute ``tasks`` as Ray tasks (finished ones skipped), rebuilding the report as they end.

    address: a running Ray cluster (``ray start --head`` prints it; ``auto`` finds a local one);
    None starts a local Ray for this batch with ``workers`` CPUs (default: all of them) and stops
    it at the end; a process already connected to Ray (``ray.init`` done) uses that one. A run that fails is recorded; a Ray worker that dies (killed, out of memory)
    is recorded as that run's error too.
    """
    import ray

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    skipped = [t.run_id for t in tasks if is_done(out, t)]
    todo = [t for t in tasks if t.run_id not in set(skipped)]
    t0 = time.perf_counter()
    records: dict[str, dict] = {}
    started_ray = False
    if todo and not ray.is_initialized():  # (a process that already joined a Ray uses it)
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
            started_ray = True
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    old_term = _sigterm_as_interrupt()
    try:
        remote = ray.remote(execute_run)
        pending = {remote.options(num_cpus=t.num_cpus, num_gpus=t.num_gpus, max_retries=0).remote(t): t for t in todo}
        with _BatchBar(progress, len(tasks), len(skipped)) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                task = pending.pop(done[0])
                try:
                    rec = ray.get(done[0])
                except ray.exceptions.RayError as e:  # the worker died: no record from inside the task
                    rec = {**{k: v for k, v in asdict(task).items() if k != "overrides"}, "status": "error",
                           "error": f"ray: {type(e).__name__}: {' '.join(str(e).split())[:300]}", "results": None}
                    _write_record(out / "runs" / task.run_id, rec)
                records[task.run_id] = rec
                bar.step(rec)
                write_report(out)
    finally:
        if started_ray:
            ray.shutdown()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        csv_p, md_p, plot_p = write_report(out)  # also after Ctrl-C: the runs in flight read "killed"
    all_records = [records.get(t.run_id) or _read_json(out / "runs" / t.run_id / RUN_RECORD) or {"run_id": t.run_id} for t in tasks]
    return BatchResult(all_records, skipped, time.perf_counter() - t0, csv_p, md_p, plot_p)


def _sigterm_as_interrupt():
    """SIGTERM stops the batch as Ctrl-C does (Ray shut down, the runs in flight end as killed and
    run again on resume); returns the previous handler (None outside the main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)


class _BatchBar:
    """A rich progress bar over the whole batch (runs done of all, finished / not finished)."""

    def __init__(self, on: bool, total: int, skipped: int):
        self.p = None
        self.ok, self.bad = skipped, 0
        if on:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.p = Progress(TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                              TextColumn("{task.fields[info]}"))
            self.task = self.p.add_task("batch", total=total, completed=skipped, info=self._info(skipped and "resumed" or ""))

    def _info(self, last: str) -> str:
        return f"{self.ok} finished, {self.bad} not  {last}"

    def __enter__(self) -> "_BatchBar":
        if self.p is not None:
            self.p.start()
        return self

    def step(self, rec: dict) -> None:
        ok = rec.get("status") == "finished"
        self.ok += ok
        self.bad += not ok
        if self.p is not None:
            self.p.update(self.task, advance=1, info=self._info(f"{rec.get('run_id')}: {rec.get('status')}"))

    def __exit__(self, *exc) -> None:
        if self.p is not None:
            self.p.stop()


# ---------------------------------------------------------------- the report

TABLE_COLUMNS = ("run_id", "sequence", "config", "repeat", "status", "frames", "ate_se3_m", "ate_sim3_m", "sim3_scale",
                 "rpe_trans_m", "rpe_rot_deg", "t_rel_percent", "r_rel_deg_per_100m", "t_rel_short_percent", "fps",
                 "lost_frames", "frames_before_init", "keyframes", "loops_accepted", "loops_rejected", "objects",
                 "wall_s", "cpu_s", "results", "error")
"""One row per run. ATE: RMSE after SE(3) / Sim(3) alignment (metres); RPE: RMSE over one frame;
t_rel / r_rel: the KITTI devkit's drift over 100-800 m segments (None on shorter runs), t_rel_short
over 10-50 m; fps, lost frames, keyframes, loops and objects as ``metrics.json`` has them; wall_s
and cpu_s: the run's wall time and the CPU time of its process (every thread) inside its task."""


def _get(d: dict | None, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def collect_rows(batch_dir: str | Path) -> list[dict]:
    """One row per run found under ``batch_dir``, from each ``batch_run.json`` and its results'
    ``metrics.json`` (``app.results.read_status``: a killed run reads ``killed``).

    A folder without batch records (plain ``semslam run`` results) gives one row per results
    folder, its sequence the ``<dataset>-<sequence>`` folder and its config the run's timestamp.
    """
    from app.results import _pid_alive, read_status

    root = Path(batch_dir)
    records = sorted(root.glob(f"runs/*/{RUN_RECORD}"))
    rows: list[dict] = []
    if records:
        items = [(_read_json(p) or {"run_id": p.parent.name, "status": "unreadable record"}, p.parent) for p in records]
    else:
        items = [({"run_id": f"{m.parent.parent.name}/{m.parent.name}", "sequence_label": m.parent.parent.name,
                   "config_label": m.parent.name, "results": str(m.parent)}, None)
                 for m in sorted(root.rglob("metrics.json")) if not m.parent.is_symlink()]
    for rec, _ in items:
        m = read_status(rec["results"]) if rec.get("results") else None
        traj = _get(m, "trajectory")
        status = rec.get("status", "?")
        if m and status in ("running", "?", None) or (m and m.get("status") == "killed"):
            status = m["status"]  # a run stopped from outside: its metrics.json knows best
        if status == "running" and rec.get("host") == os.uname().nodename and isinstance(rec.get("pid"), int) \
                and not _pid_alive(rec["pid"]):
            status = "killed"  # stopped before its results folder existed
        rows.append({
            "run_id": rec.get("run_id"), "sequence": rec.get("sequence_label"), "config": rec.get("config_label"),
            "repeat": rec.get("repeat"), "status": status, "frames": _get(m, "frames"),
            "ate_se3_m": _get(traj, "ate_se3", "rmse"), "ate_sim3_m": _get(traj, "ate_sim3", "rmse"),
            "sim3_scale": _get(traj, "ate_sim3", "scale"), "rpe_trans_m": _get(traj, "rpe_trans", "rmse"),
            "rpe_rot_deg": _get(traj, "rpe_rot", "rmse"), "t_rel_percent": _get(traj, "kitti_drift", "t_rel_percent"),
            "r_rel_deg_per_100m": _get(traj, "kitti_drift", "r_rel_deg_per_100m"),
            "t_rel_short_percent": _get(traj, "kitti_drift_short", "t_rel_percent"),
            "fps": _get(m, "fps"), "lost_frames": _get(m, "lost_frames"), "frames_before_init": _get(m, "frames_before_init"),
            "keyframes": _get(m, "keyframes"), "loops_accepted": _get(m, "loops", "loops_accepted"),
            "loops_rejected": _get(m, "loops", "loops_rejected"), "objects": _get(m, "semantic", "objects"),
            "wall_s": rec.get("wall_s"), "cpu_s": rec.get("cpu_s"), "results": rec.get("results"), "error": rec.get("error") or _get(m, "error"),
        })
    return rows


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def write_report(batch_dir: str | Path) -> tuple[Path, Path, Path | None]:
    """``table.csv``, ``table.md`` and ``comparison.png`` of every run under ``batch_dir`` (atomic
    rewrites). Returns their paths (the plot None when no run has a trajectory metric)."""
    root = Path(batch_dir)
    rows = collect_rows(root)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=TABLE_COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r[k] is None else r[k]) for k in TABLE_COLUMNS})
    csv_p = atomic_write_text(root / "table.csv", buf.getvalue())
    md_cols = [c for c in TABLE_COLUMNS if c != "results"]
    lines = ["| " + " | ".join(md_cols) + " |", "|" + "---|" * len(md_cols)]
    lines += ["| " + " | ".join(_fmt(r[c]).replace("|", "/") for c in md_cols) + " |" for r in rows]
    md_p = atomic_write_text(root / "table.md", "\n".join(lines) + "\n")
    plot_p = None
    if any(r["ate_se3_m"] is not None for r in rows):
        from app.plots import plot_batch

        try:
            plot_p = plot_batch(rows, root / "comparison.png")
        except Exception as e:  # noqa: BLE001 (a figure must not lose the table)
            log.warning("no comparison plot: %s", e)
    return csv_p, md_p, plot_p
