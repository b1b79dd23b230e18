"""Detectors (Faster R-CNN with random weights, the ONNX models, the oracle), VOC evaluation by
hand-computed values, the label space, and a fine-tuning smoke run on a generated VOC folder."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maps.oracle import OracleDetector
from nets.voc_eval import GroundTruth, evaluate_detections, format_eval, read_voc_xml, voc_ap, write_voc_xml
from slam.detection import Detections, box_iou, detect_frame
from slam.errors import DetectorError
from slam.labels import canonical_name, resolve_classes
from slam.paths import shared_dir

WEIGHTS = shared_dir() / "weights"
ONNX_MISSING = not (WEIGHTS / "yolox_nano" / "yolox_nano.onnx").is_file() or not (WEIGHTS / "fastestdet" / "FastestDet.onnx").is_file()


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_slam_and_maps_do_not_import_torch():
    code = ("import sys, slam.system, slam.detection, slam.labels, maps.semantic_map, maps.oracle; "
            "print(any(m in sys.modules for m in ('torch', 'open3d', 'rerun', 'nets')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_label_space():
    assert canonical_name("motorbike") == "motorcycle" and canonical_name("TVMonitor") == "tv"
    assert resolve_classes("indoor5") == ["person", "tv", "dining table", "chair", "couch"]
    assert len(resolve_classes("voc")) == 20 and resolve_classes(None) is None
    assert resolve_classes(["sofa", "couch", "cup"]) == ["couch", "cup"]


def test_voc_ap_by_hand():
    rec, prec = np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])
    # Envelope: precision 1 up to recall 0.5, then 2/3 up to 1: 0.5 * 1 + 0.5 * 2/3.
    assert voc_ap(rec, prec) == pytest.approx(0.5 + 1 / 3)
    # 11-point: t = 0..0.5 -> 1 (6 points), t = 0.6..1.0 -> 2/3 (5 points).
    assert voc_ap(rec, prec, use_07_metric=True) == pytest.approx((6 + 5 * 2 / 3) / 11)
    assert voc_ap(np.array([1.0]), np.array([1.0])) == pytest.approx(1.0)


def test_evaluate_detections_by_hand():
    gts = [GroundTruth(np.array([[0, 0, 10, 10]]), ["cat"]),
           GroundTruth(np.array([[0, 0, 10, 10], [20, 20, 30, 30]]), ["cat", "motorbike"], np.array([False, True]))]
    d0 = Detections(np.array([[0, 0, 10, 10], [1, 0, 10, 10]]), [0, 0], [0.9, 0.8], ["cat", "motorcycle"])
    d1 = Detections(np.array([[20, 20, 30, 30], [0, 0, 10, 11]]), [1, 0], [0.7, 0.6], ["cat", "motorcycle"])
    aps = evaluate_detections([d0, d1], gts)
    # cat: 0.9 TP, 0.8 duplicate FP, 0.6 TP -> recall [.5, .5, 1], precision [1, .5, 2/3].
    assert aps["cat"] == pytest.approx(0.5 + 1 / 3)
    assert "motorcycle" not in aps, "a class whose only ground truth is difficult is not evaluated"
    text = format_eval(aps)
    assert text.splitlines() == ["Eval: cat, AP: 0.8333", "mAP: 0.8333"]
    assert box_iou(np.array([[0, 0, 10, 10]]), np.array([[5, 0, 15, 10]]))[0, 0] == pytest.approx(1 / 3)


def test_voc_xml_round_trip(tmp_path):
    write_voc_xml(tmp_path / "a.xml", "a.jpg", (64, 48), np.array([[3, 4, 20, 30]]), ["sofa"], ["Left"])
    gt = read_voc_xml(tmp_path / "a.xml")
    assert gt.names == ["couch"] and gt.poses == ["Left"] and gt.size_wh == (64, 48)
    assert np.allclose(gt.boxes_xyxy, [[3, 4, 20, 30]])


def test_oracle_is_marked_and_reads_annotations():
    from slam.datasets import build_dataset

    ds = build_dataset("synthetic", None, n_frames=4, width=160, height=120)
    f = ds[0]
    oracle = OracleDetector(score=0.8, with_masks=True)
    d = detect_frame(oracle, f)
    assert d.names == list(f.annotations["labels"]) and np.allclose(d.boxes_xyxy, f.annotations["boxes_xyxy"])
    assert d.source == "oracle" and "oracle" in oracle.name and np.all(d.scores == np.float32(0.8))
    assert d.masks.shape == (len(d), 120, 160) and d.masks.any()
    with pytest.raises(TypeError):
        oracle.detect(f.rgb)


def test_build_detector_errors(tmp_path, monkeypatch):
    from nets.detector import available_detectors, build_detector, register_detector

    assert {"yolox_nano", "fastestdet", "fasterrcnn_resnet50_fpn_v2"} <= set(available_detectors())
    with pytest.raises(DetectorError, match="maps.oracle"):
        build_detector("oracle")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(DetectorError, match=r"fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7\.pth.*hub/checkpoints"):
        build_detector("fasterrcnn_mobilenet_v3_large_fpn")
    with pytest.raises(ValueError, match="already registered"):
        register_detector("yolox_nano")(lambda *a: None)


def test_faster_rcnn_random_weights(tmp_path):
    import torch

    from nets.detector import build_detector

    det = build_detector("fasterrcnn_mobilenet_v3_large_320_fpn", score_floor=0.0, min_size=128, allow_random=True)
    img = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    d = det.detect(img)
    assert isinstance(d, Detections) and d.boxes_xyxy.dtype == np.float32 and d.class_ids.dtype == np.int64
    assert d.class_names[:2] == ["person", "bicycle"] and len(d.class_names) == 80
    assert np.all((d.boxes_xyxy[:, 2] <= 128) & (d.boxes_xyxy[:, 3] <= 96)) and np.all(d.class_ids < 80)
    # A checkpoint of another architecture is refused by name (fine-tuned checkpoints: see the training test).
    torch.save({"model": {}, "class_names": ["tv"], "arch": "fasterrcnn_mobilenet_v3_large_320_fpn"}, tmp_path / "ft.pth")
    with pytest.raises(DetectorError, match="not fasterrcnn_resnet50_fpn_v2"):
        build_detector("fasterrcnn_resnet50_fpn_v2", weights=str(tmp_path / "ft.pth"))


@pytest.mark.skipif(ONNX_MISSING, reason="ONNX weights not in ../shared/weights")
def test_onnx_detectors_find_the_astronaut():
    from nets.detector import build_detector
    from slam.datasets import build_dataset

    f = build_dataset("synthetic", None, n_frames=60)[0]  # 640x480, the astronaut photo fills the right
    (gt_box,) = f.annotations["boxes_xyxy"][[n == "person" for n in f.annotations["labels"]]]
    for name in ("yolox_nano", "fastestdet"):
        d = build_detector(name, score_floor=0.05)
        found = d.detect(f.rgb)
        best = found.select(np.array([n == "person" for n in found.names], bool))
        assert len(best), name
        k = int(np.argmax(best.scores))
        assert best.scores[k] > 0.5 and box_iou(best.boxes_xyxy[k:k + 1], gt_box[None])[0, 0] > 0.7, name
        only = build_detector(name, score_floor=0.05, classes=["cat"]).detect(f.rgb)
        assert set(only.names) <= {"cat"}


@pytest.mark.skipif(ONNX_MISSING, reason="ONNX weights not in ../shared/weights")
def test_onnx_detectors_on_nyu_images(shared_data):
    import cv2

    from nets.detector import build_detector

    folder = shared_data / "nyu_depth_v2_samples" / "densedepth_examples_rgb_only"
    if not folder.is_dir():
        pytest.skip(f"{folder} absent")
    indoor = {"chair", "couch", "bed", "dining table", "tv", "sink", "toilet", "book", "bottle", "cup", "microwave",
              "oven", "refrigerator", "potted plant", "person", "clock", "laptop", "vase", "bowl"}
    for name in ("yolox_nano", "fastestdet"):
        det = build_detector(name, score_floor=0.3)
        found = {}
        for p in sorted(folder.glob("*.png")):
            d = det.detect(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB))
            found[p.name] = set(d.names)
        assert sum(bool(v & indoor) for v in found.values()) >= 10, (name, found)
        assert "chair" in found["267_image.png"] and "bed" in found["119_image.png"], (name, found)


@pytest.mark.skipif(ONNX_MISSING, reason="ONNX weights not in ../shared/weights")
def test_onnx_cost_matches_published_figures():
    from nets.bench_detectors import onnx_cost

    params, macs = onnx_cost(WEIGHTS / "yolox_nano" / "yolox_nano.onnx", 416)
    assert 0.85e6 < params < 0.95e6 and 0.45e9 < macs < 0.6e9  # YOLOX-Nano: 0.91 M, 1.08 GFLOPs
    params, macs = onnx_cost(WEIGHTS / "fastestdet" / "FastestDet.onnx", 352)
    assert 0.2e6 < params < 0.3e6  # FastestDet: 0.24 M


def _tiny_voc(root: Path, n: int = 5) -> None:
    import cv2

    (root / "Annotations").mkdir(parents=True)
    (root / "JPEGImages").mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        img = rng.integers(0, 60, (64, 80, 3)).astype(np.uint8)
        x0, y0 = int(rng.integers(4, 36)), int(rng.integers(4, 20))
        img[y0:y0 + 32, x0:x0 + 32] = (220, 40, 40)
        cv2.imwrite(str(root / "JPEGImages" / f"{i:03d}.jpg"), img[:, :, ::-1])
        write_voc_xml(root / "Annotations" / f"{i:03d}.xml", f"{i:03d}.jpg", (80, 64), np.array([[x0, y0, x0 + 32, y0 + 32]]),
                      ["tvmonitor"], ["Frontal"])


def test_fine_tuning_two_stage_smoke(tmp_path, caplog):
    from nets.detector import build_detector
    from nets.train_detector import TrainDetectorConfig, train_detector

    _tiny_voc(tmp_path / "voc")
    cfg = TrainDetectorConfig(data_dir=str(tmp_path / "voc"), random_init=True, epochs_rpn=1, epochs_head=4, batch_size=2,
                              min_size=64, out_dir=str(tmp_path / "ckpt"), val_interval=3, hard_negative_mining=True)
    res = train_detector(cfg)
    assert res.stages == ["rpn", "rpn"] + ["head"] * 8
    head = np.array(res.losses[2:])
    assert head[-3:].mean() < 0.8 * head[:3].mean(), f"head loss did not fall: {head}"
    assert re.fullmatch(r"Eval: tv, AP: \d\.\d{4}\nmAP: \d\.\d{4}", res.eval_report())
    assert [e["epoch"] for e in res.evals] == [2, 4]
    det = build_detector("fasterrcnn_mobilenet_v3_large_320_fpn", weights=str(res.last_path), min_size=64, score_floor=0.0)
    assert det.class_names == ["tv"]
    assert set(det.detect(np.zeros((64, 80, 3), np.uint8)).names) <= {"tv"}
    # Resume from the last checkpoint: nothing left to do, the result keeps the best mAP.
    again = train_detector(cfg.model_copy(update={"resume": str(res.last_path)}))
    assert again.losses == [] and again.best_map == pytest.approx(res.best_map)


def test_an_unreadable_onnx_model_is_a_one_line_error(tmp_path):
    from nets.detector_onnx import YoloxNano

    bad = tmp_path / "yolox_nano.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(DetectorError, match=r"yolox_nano: onnxruntime cannot read .*yolox_nano\.onnx") as e:
        YoloxNano(tmp_path)
    assert "\n" not in str(e.value)
