"""Concurrency for the SLAM system: keyframe work off the tracking thread (ORB-SLAM's layout).

ORB-SLAM (Mur-Artal et al. 2015, Sec. II-A) runs tracking, local mapping and loop closing as three
threads. Python threads share one interpreter lock (GIL), so threads only run in parallel where
the heavy calls release it. Measured here: OpenCV (image decoding, SGBM, ORB), torch and large
numpy calls do; **gtsam does not** (a 2 s Levenberg-Marquardt solve let a spinning thread run
twice). The layout is therefore:

- the tracking thread (the caller of ``SlamSystem.process``): depth and ORB extraction without
  the map lock, matching, pose estimation and keyframe insertion with it;
- one keyframe worker thread (``KeyframeWorker``) fed by a bounded queue: local mapping
  (observations, triangulation, fusion, culling), then the keyframe listeners (semantic map,
  pose graph and loop closing), in keyframe order, under the map lock; a listener's lock-free
  part (the detector's forward pass) runs without it;
- local bundle adjustment on the local-mapping thread with the map lock released, the result
  written back under the lock if nothing invalidated it meanwhile (a loop correction; points
  culled or fused are skipped). The tracker waits for each keyframe's mapping by default, so the
  solve holds the GIL only against the listeners and the prefetch thread. With
  ``SlamConfig.track_during_ba`` the tracker runs beside the solve (as ORB-SLAM's tracking races
  its local BA), and the solve goes to a separate process (``BundleAdjustProcess``): the problem
  (numpy arrays) over a pipe;
- frame loading and stateless depth (``Prefetcher``) one frame ahead in a thread.

A full queue blocks the tracker (back-pressure): no keyframe is ever dropped, and the time the
tracker waited is reported. ``--sync`` (``SlamConfig.concurrent = False``) keeps the sequential
order, bit-for-bit deterministic.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator

log = logging.getLogger(__name__)


class MapLock:
    """The lock over the map (points, keyframes, covisibility, back-end state).

    Non-reentrant on purpose: a task holds it once, and ``released()`` gives it up for a long
    lock-free step (the BA solve in its process). In sync mode ``MapLock(enabled=False)`` costs nothing.
    """

    def __init__(self, enabled: bool = True):
        self._lock = threading.Lock() if enabled else None
        self.wait_ms = 0.0
        """Time threads spent waiting for the lock (ms, all threads)."""

    def __enter__(self) -> "MapLock":
        if self._lock is not None:
            if not self._lock.acquire(blocking=False):
                t0 = time.perf_counter()
                self._lock.acquire()
                self.wait_ms += (time.perf_counter() - t0) * 1000.0
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            self._lock.release()

    @contextmanager
    def released(self) -> Iterator[None]:
        """Inside a ``with lock:`` block: let others take the lock for the duration."""
        if self._lock is None:
            yield
            return
        self._lock.release()
        try:
            yield
        finally:
            self.__enter__()


class WorkerError(RuntimeError):
    """A task of a worker thread raised; the tracker re-raises it (with the original as cause)."""


class KeyframeWorker:
    """One worker thread running submitted tasks in order, fed by a bounded queue.

    ``submit`` blocks while the queue is full (back-pressure: the tracker slows down instead of the
    map lagging without bound); the first exception of a task stops the worker and is re-raised by
    the next ``submit`` or ``drain``. ``stats()`` has the counts (submitted, done, dropped: always 0
    while the worker lives), the longest queue and the time the submitter waited.
    """

    def __init__(self, name: str, maxsize: int = 2):
        self.name = name
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self._error: BaseException | None = None
        self.n_submitted = self.n_done = 0
        self.max_queue = 0
        self.wait_ms = 0.0
        self.busy_ms = 0.0
        self.task_ms: list[float] = []
        """ms of each task, in order."""
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], *args) -> None:
        self._raise()
        t0 = time.perf_counter()
        while True:
            try:
                self._q.put((fn, args), timeout=0.5)
                break
            except queue.Full:
                self._raise()
                if not self._thread.is_alive():
                    raise WorkerError(f"{self.name}: the worker thread stopped")
        self.wait_ms += (time.perf_counter() - t0) * 1000.0
        self.n_submitted += 1
        self.max_queue = max(self.max_queue, self._q.qsize())

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until every submitted task is done (False: ``timeout_s`` passed first); re-raises a task's error."""
        t_end = None if timeout_s is None else time.perf_counter() + timeout_s
        while self.n_done < self.n_submitted and self._error is None and self._thread.is_alive():
            if t_end is not None and time.perf_counter() > t_end:
                return False
            time.sleep(0.002)
        self._raise()
        return self.n_done >= self.n_submitted

    def close(self) -> None:
        """Stop after the tasks already queued (call ``drain`` first to wait for them)."""
        self._stop = True
        try:
            self._q.put_nowait(None)
        except queue.Full:
            pass

    @property
    def pending(self) -> int:
        return self.n_submitted - self.n_done

    def stats(self) -> dict:
        return {"submitted": self.n_submitted, "done": self.n_done,
                "dropped": 0 if self._error is None else self.n_submitted - self.n_done,
                "max_queue": self.max_queue, "submit_wait_ms": round(self.wait_ms, 1), "busy_ms": round(self.busy_ms, 1)}

    def raise_error(self) -> None:
        """Re-raise a task's error here (the caller's thread), if one happened."""
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            self._stop = True
            raise WorkerError(f"{self.name}: {type(err).__name__}: {err}") from err

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                if self._stop:
                    return
                continue
            fn, args = item
            t0 = time.perf_counter()
            try:
                fn(*args)
            except BaseException as e:  # noqa: BLE001 (handed to the tracker thread)
                log.error("%s: %s: %s", self.name, type(e).__name__, e)
                self._error = e
                return
            finally:
                ms = (time.perf_counter() - t0) * 1000.0
                self.busy_ms += ms
                self.task_ms.append(ms)
            self.n_done += 1


class BundleAdjustProcess:
    """Local BA solved in one persistent child process, for ``track_during_ba``, where tracking runs
    beside the solve (gtsam holds the GIL through a solve, and the numpy solver through its many small
    steps, so a thread would stall tracking).

    ``solve(pb, K, baseline_m, cfg)`` has ``slam.bundle_adjustment.bundle_adjust``'s signature;
    the problem and the result are numpy arrays, a few hundred kB to pickle per keyframe. The child
    is ``python -m slam.concurrency`` on pipes (not ``multiprocessing``, whose spawn re-imports the
    caller's ``__main__``), in its own session so that Ctrl-C stays the parent's to handle; it
    exits when the parent closes the pipe or dies.
    """

    def __init__(self) -> None:
        import subprocess
        import sys

        # One BLAS thread: the child is one of the run's workers, and BA's products are small; an idle
        # OpenBLAS thread spins and takes a core from tracking (``RunConfig.blas_threads``).
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self._p = subprocess.Popen([sys.executable, "-m", "slam.concurrency"], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, start_new_session=True, env=env)

    def solve(self, pb, K, baseline_m, cfg):
        _send(self._p.stdin, (pb, K, baseline_m, cfg))
        ok, out = _recv(self._p.stdout)
        if not ok:
            raise RuntimeError(f"bundle adjustment process: {out}")
        return out

    def close(self) -> None:
        try:
            self._p.stdin.close()
        except OSError:
            pass
        try:
            self._p.wait(timeout=5)
        except Exception:  # noqa: BLE001 (a child that does not exit is killed)
            self._p.kill()


def _send(f, obj) -> None:
    import pickle

    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(len(data).to_bytes(8, "little"))
    f.write(data)
    f.flush()


def _recv(f):
    import pickle

    head = f.read(8)
    if len(head) < 8:
        raise EOFError("the other end closed the pipe")
    n = int.from_bytes(head, "little")
    return pickle.loads(f.read(n))


def _serve_bundle_adjustment() -> None:
    """The child of ``BundleAdjustProcess``: solve problems from stdin until it closes."""
    import sys

    from slam.bundle_adjustment import bundle_adjust

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            args = _recv(inp)
        except EOFError:
            return
        try:
            res = (True, bundle_adjust(*args))
        except Exception as e:  # noqa: BLE001 (reported to the parent, which raises it)
            res = (False, f"{type(e).__name__}: {e}")
        _send(out, res)


class Prefetcher:
    """Produce ``load(i)`` for ``indices`` in a thread, ``depth`` items ahead (frame decoding and
    stateless depth overlap tracking). Iterating yields ``(i, item, load_ms)``; an error of ``load``
    is raised by the iteration at the index it happened."""

    def __init__(self, load: Callable[[int], Any], indices: Iterable[int], depth: int = 2):
        self._load = load
        self._indices = list(indices)
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for i in self._indices:
            if self._stop.is_set():
                return
            t0 = time.perf_counter()
            try:
                item, err = self._load(i), None
            except BaseException as e:  # noqa: BLE001 (raised in the consumer, at this index)
                item, err = None, e
            out = (i, item, (time.perf_counter() - t0) * 1000.0, err)
            while not self._stop.is_set():
                try:
                    self._q.put(out, timeout=0.2)
                    break
                except queue.Full:
                    continue
            if err is not None:
                return

    def __iter__(self):
        for _ in self._indices:
            i, item, ms, err = self._q.get()
            if err is not None:
                raise err
            yield i, item, ms

    def close(self) -> None:
        self._stop.set()


if __name__ == "__main__":
    _serve_bundle_adjustment()
