"""The weights registry: fetch from a loopback HTTP server (resume, checksum), offline fallback, CLI.

Files are served from ``../shared/weights`` (or, for the tests that need no shared data, from a
throw-away entry written to tmp) by a threaded ``http.server`` on 127.0.0.1 that honours ``Range``
and can cut a transfer short. conftest refuses every other connection.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from nets import weights as W
from slam.errors import DetectorError, WeightsError
from slam.paths import shared_dir

SHARED_WEIGHTS = shared_dir() / "weights"
needs_shared = pytest.mark.skipif(not (SHARED_WEIGHTS / "yolox_nano" / "yolox_nano.onnx").is_file(),
                                  reason=f"{SHARED_WEIGHTS} absent (the served files come from there)")


class _Handler(SimpleHTTPRequestHandler):
    """GET with ``Range: bytes=N-`` support; ``server.cut_after`` bytes, then the connection drops."""

    def log_message(self, *args):  # quiet
        pass

    def do_GET(self):
        srv = self.server
        path = Path(self.translate_path(self.path))
        srv.requests.append((self.path, self.headers.get("Range")))
        if not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        start = 0
        rng = self.headers.get("Range")
        if rng and rng.startswith("bytes="):
            start = int(rng[6:].split("-")[0])
            if start >= len(data):
                self.send_error(416)
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        cut = srv.cut_after is not None
        if cut:
            body, srv.cut_after = body[: srv.cut_after], None  # one interrupted transfer
        srv.sent.append(len(body))  # recorded before sending: the client may finish before this thread resumes
        self.wfile.write(body)
        if cut:
            self.wfile.flush()
            self.close_connection = True


@pytest.fixture
def serve():
    """serve(root) -> (base URL, server); the server records ``requests`` and bytes ``sent``."""
    servers = []

    def start(root: Path):
        srv = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Handler, directory=str(root)))
        srv.requests, srv.sent, srv.cut_after = [], [], None
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        servers.append(srv)
        return f"http://127.0.0.1:{srv.server_address[1]}", srv

    yield start
    for srv in servers:
        srv.shutdown()
        srv.server_close()


@pytest.fixture
def clean_env(tmp_path, monkeypatch):
    """No weights anywhere: empty HOME and caches, no ../shared, downloads allowed (to the mirror only)."""
    home = tmp_path / "home"
    home.mkdir()
    for var in ("SEMSLAM_WEIGHTS", "SEMSLAM_WEIGHTS_MIRROR", "SEMSLAM_OFFLINE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_CACHE_HOME", str(home / ".cache"))
    monkeypatch.setenv("TORCH_HOME", str(home / ".cache" / "torch"))
    monkeypatch.setenv("SEMSLAM_SHARED", str(tmp_path / "no-shared"))
    W._DIGESTS.clear()
    return home


@pytest.fixture
def fake_entry(tmp_path):
    """A throw-away registry entry 'fake_model' (600 kB of seeded random bytes) served from tmp/served."""
    data = np.random.default_rng(0).integers(0, 256, 600_000, dtype=np.uint8).tobytes()
    served = tmp_path / "served"
    (served / "fake_model").mkdir(parents=True)
    (served / "fake_model" / "fake.bin").write_bytes(data)
    e = W.register_weights(W.WeightsEntry(
        name="fake_model", file_name="fake.bin", purpose="tests", licence="CC0", url=None, size_bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(), checksum_origin="computed by the test"))
    yield e, served, data
    W.unregister_weights("fake_model")


def test_registry_refuses_duplicate_names():
    with pytest.raises(ValueError, match="already registered"):
        W.register_weights(W.registry()["yolox_nano"])


def test_registry_covers_every_model_semslam_loads():
    from nets.detector import available_detectors

    names = set(W.registry())
    assert set(available_detectors()) <= names
    assert {"imagenet_mobilenet_v2", "imagenet_alexnet"} <= names
    for e in W.registry().values():
        assert e.purpose and e.licence and e.checksum_origin
        assert e.url or e.torchvision, f"{e.name}: no official source"


def test_torchvision_entries_agree_with_torchvision_itself():
    import torchvision.models as tvm

    for e in W.registry().values():
        if not e.torchvision:
            continue
        obj = tvm
        for part in e.torchvision.split("."):
            obj = getattr(obj, part)
        assert obj.url.rsplit("/", 1)[1] == e.torchvision_file
        assert obj.meta["_file_size"] == pytest.approx(e.torchvision_mb)
        if e.url is not None:
            assert e.url == obj.url


@needs_shared
def test_shared_copies_match_the_registry_checksums():
    for name in ("yolox_nano", "fastestdet", "imagenet_mobilenet_v2"):
        e = W.registry()[name]
        path = SHARED_WEIGHTS / name / e.file_name
        assert path.stat().st_size == e.size_bytes
        assert W.sha256_of(path) == e.sha256


def test_fetch_resumes_after_an_interruption(clean_env, fake_entry, serve, monkeypatch):
    e, served, data = fake_entry
    base, srv = serve(served)
    monkeypatch.setenv("SEMSLAM_WEIGHTS_MIRROR", base)
    srv.cut_after = 250_000
    with pytest.raises(WeightsError, match="interrupted after 250000 of 600000 B; run again to resume"):
        W.fetch("fake_model")
    part = W.cache_dir() / "fake_model" / "fake.bin.part"
    assert part.stat().st_size == 250_000
    progress = []
    path = W.fetch("fake_model", progress=lambda done, total: progress.append((done, total)))
    assert path == W.cache_dir() / "fake_model" / "fake.bin" and path.read_bytes() == data and not part.exists()
    assert srv.requests[-1] == ("/fake_model/fake.bin", "bytes=250000-")
    assert srv.sent == [250_000, 350_000]  # only the missing part went over the wire
    assert progress[0][0] > 250_000 and progress[-1] == (600_000, 600_000)
    # A verified copy is not fetched again.
    n = len(srv.requests)
    assert W.fetch("fake_model") == path and len(srv.requests) == n


def test_a_checksum_mismatch_is_an_error_never_a_load(clean_env, fake_entry, serve, monkeypatch):
    e, served, data = fake_entry
    bad = bytearray(data)
    bad[1234] ^= 0xFF
    (served / "fake_model" / "fake.bin").write_bytes(bytes(bad))
    base, _ = serve(served)
    monkeypatch.setenv("SEMSLAM_WEIGHTS_MIRROR", base)
    with pytest.raises(WeightsError, match="checksum mismatch.*deleted"):
        W.fetch("fake_model")
    assert not list((W.cache_dir() / "fake_model").iterdir())
    # A corrupt copy already in the cache is refused by locate (not skipped for another copy).
    (W.cache_dir() / "fake_model" / "fake.bin").write_bytes(bytes(bad))
    with pytest.raises(WeightsError, match="fails its checksum"):
        W.locate("fake_model")


def test_offline_fallback_order_and_no_download(clean_env, fake_entry, serve, monkeypatch, tmp_path):
    e, served, data = fake_entry
    base, srv = serve(served)
    monkeypatch.setenv("SEMSLAM_WEIGHTS_MIRROR", base)
    monkeypatch.setenv("SEMSLAM_OFFLINE", "1")
    with pytest.raises(WeightsError, match="fake.bin not found in .*SEMSLAM_OFFLINE"):
        W.require("fake_model")
    assert srv.requests == []
    # ../shared (the served tree has the same layout), then the cache, then $SEMSLAM_WEIGHTS win in turn.
    monkeypatch.setenv("SEMSLAM_SHARED", str(served.parent))
    served.rename(served.parent / "weights")
    shared_copy = served.parent / "weights" / "fake_model" / "fake.bin"
    assert W.require("fake_model") == shared_copy
    cached = W.cache_dir() / "fake_model" / "fake.bin"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(data)
    assert W.locate("fake_model") == cached
    user = tmp_path / "mine"
    (user / "fake_model").mkdir(parents=True)
    (user / "fake_model" / "fake.bin").write_bytes(data)
    monkeypatch.setenv("SEMSLAM_WEIGHTS", str(user))
    assert W.fetch("fake_model") == user / "fake_model" / "fake.bin"
    assert srv.requests == []


def test_torchvision_hub_file_is_checked_by_its_hash_prefix(clean_env, tmp_path, serve, monkeypatch):
    data = b"not really a checkpoint"
    prefix = hashlib.sha256(data).hexdigest()[:8]
    e = W.register_weights(W.WeightsEntry(
        name="fake_tv", file_name=f"fake-{prefix}.pth", purpose="tests", licence="CC0", url=None, size_bytes=None,
        sha256=None, checksum_origin="test", torchvision="fake", torchvision_file=f"fake-{prefix}.pth"))
    try:
        hub = W.torch_hub_dir()
        hub.mkdir(parents=True)
        (hub / e.torchvision_file).write_bytes(data)
        assert W.locate("fake_tv") == hub / e.torchvision_file
        (hub / e.torchvision_file).write_bytes(data + b"!")
        W._DIGESTS.clear()
        with pytest.raises(WeightsError, match=f"does not start with {prefix}"):
            W.locate("fake_tv")
        # From a mirror, the same rule: a file whose sha256 does not start with its name's prefix is deleted.
        (hub / e.torchvision_file).unlink()
        served = tmp_path / "served" / "fake_tv"
        served.mkdir(parents=True)
        (served / e.file_name).write_bytes(data + b"!")
        base, _ = serve(tmp_path / "served")
        monkeypatch.setenv("SEMSLAM_WEIGHTS_MIRROR", base)
        with pytest.raises(WeightsError, match="does not start with.*deleted"):
            W.fetch("fake_tv")
        assert not (W.cache_dir() / "fake_tv" / e.file_name).exists()
        (served / e.file_name).write_bytes(data)
        assert W.fetch("fake_tv") == W.cache_dir() / "fake_tv" / e.file_name
    finally:
        W.unregister_weights("fake_tv")


@needs_shared
def test_detector_weights_fetched_from_the_server_on_first_use(clean_env, serve, monkeypatch):
    from nets.detector import build_detector

    base, srv = serve(SHARED_WEIGHTS)
    monkeypatch.setenv("SEMSLAM_OFFLINE", "1")
    with pytest.raises(DetectorError, match="yolox_nano.onnx not found"):
        build_detector("yolox_nano")
    monkeypatch.delenv("SEMSLAM_OFFLINE")
    monkeypatch.setenv("SEMSLAM_WEIGHTS_MIRROR", base)
    det = build_detector("yolox_nano")
    assert srv.requests == [("/yolox_nano/yolox_nano.onnx", None)]
    assert (W.cache_dir() / "yolox_nano" / "yolox_nano.onnx").is_file()
    assert det.name == "yolox_nano"


def _cli(*args, env):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=Path(__file__).resolve().parents[1], timeout=600)


@needs_shared
def test_cli_fetch_list_verify_then_the_demo_has_a_semantic_map_and_a_closed_loop(clean_env, serve, tmp_path):
    """A user with no ../shared and an empty HOME: `weights fetch` from the (loopback) mirror, then the demo."""
    base, srv = serve(SHARED_WEIGHTS)
    env = {k: v for k, v in os.environ.items() if k != "SEMSLAM_OFFLINE"}
    env["SEMSLAM_WEIGHTS_MIRROR"] = base
    r = _cli("weights", "fetch", env=env)
    assert r.returncode == 0, r.stderr
    for name in W.DEFAULT_FETCH:
        assert f"{name}: fetched" in r.stdout
    assert sorted(p for p, _ in srv.requests) == sorted(f"/{n}/{W.registry()[n].file_name}" for n in W.DEFAULT_FETCH)
    r = _cli("weights", "verify", env=env)
    assert r.returncode == 0 and r.stdout.count("ok ") == len(W.DEFAULT_FETCH), r.stdout
    r = _cli("weights", "list", env=env)
    assert r.returncode == 0 and all(name in r.stdout for name in W.registry() if not name.startswith("fake"))
    # Offline from here on: the demo uses what was fetched and the committed vocabulary.
    env["SEMSLAM_OFFLINE"] = "1"
    n = len(srv.requests)
    # --sync: whether 80 concurrent frames close their loop depends on timing (3 runs in 6 did, before
    # and after this change), which is not what this test is about; --sync is deterministic.
    r = _cli("demo", "-n", "80", "--sync", "-o", tmp_path / "res", "--no-progress", env=env)
    assert r.returncode == 0, r.stderr
    import json

    m = json.loads((tmp_path / "res" / "synthetic-loop" / "latest" / "metrics.json").read_text())
    assert m["semantic"]["detector"] == "yolox_nano" and m["semantic"]["objects"] >= 1
    assert m["loops"]["loops_accepted"] >= 1
    assert len(srv.requests) == n
    # A corrupted cached file makes verify fail.
    onnx = W.cache_dir() / "yolox_nano" / "yolox_nano.onnx"
    onnx.write_bytes(onnx.read_bytes()[:-1] + b"\0")
    r = _cli("weights", "verify", env=env)
    assert r.returncode == 1 and "BAD yolox_nano" in r.stdout
