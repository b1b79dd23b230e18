"""Depth networks behind slam's ``DepthPredictor``: building, checkpoints, CPU inference, ONNX, warping.

Architectures (``DEPTH_ARCHS``, a registry that refuses duplicate names): ``fcn8s_vgg16`` (seed 004,
``nets/depth_fcn.py``) and ``mobilenet_v2`` (the fast variant, ``nets/depth_mobilenet.py``).

A semslam depth checkpoint is a ``torch.save`` dict (torchvision's layout plus what rebuilds the
model without any other file)::

    format        "semslam-depth"          version  1
    net           DepthNetConfig as a dict  predictor  PredictorConfig as a dict
    model         state_dict                optimizer / lr_scheduler  state dicts or None
    epoch, iteration  int                   config   the TrainDepthConfig of the run (dict) or None
    metrics       last validation figures (dict) or None

``pack_checkpoint`` strips the optimiser and stores the weights as float16 (the shipped
``weights/depth_mobilenet_kitti.pth``); loading casts them back to float32.

``load_depth_predictor(path)`` rebuilds the right network from it (or opens an exported ``.onnx``)
and wraps it in ``DepthNetPredictor``: rgb (H, W, 3) uint8 -> depth_m (H, W) float32 metres.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch import nn

from slam.errors import ConfigError, DepthError

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "semslam-depth"
CHECKPOINT_VERSION = 1
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
TRAIN_HINT = ("train one with `semslam train depth --config configs/train_depth_kitti.yaml` "
              "(python: nets.train_depth.train_depth), then pass --depth-weights PATH/last.pth")


class DepthNetConfig(BaseModel):
    """Which depth network and its architecture options (stored in every checkpoint)."""

    model_config = ConfigDict(extra="forbid")

    arch: Literal["fcn8s_vgg16", "mobilenet_v2"] = "mobilenet_v2"
    """fcn8s_vgg16: seed 004's FCN-8s (random init, no VGG16 ImageNet weights here); mobilenet_v2: the fast variant."""
    width: float = Field(1.0, gt=0, le=1)
    """fcn8s_vgg16: channel multiplier (1 = VGG16 with 4096-channel fc6/fc7; 1/16 for tests)."""
    dropout: float = Field(0.5, ge=0, lt=1)
    """fcn8s_vgg16: dropout after fc6 and fc7."""
    decoder_channels: tuple[int, ...] = (96, 64, 48, 32)
    """mobilenet_v2: decoder channels after fusing the stride 16, 8, 4 (and 2) skips; 3 values stop at stride 4."""
    frozen_encoder_blocks: int = Field(0, ge=0, le=18)
    """mobilenet_v2: the first this-many encoder blocks are not trained (4: up to stride 4; 14: all of
    stride <= 16, whose features training can then compute once per image; cheaper on a CPU)."""
    coord_channels: bool = False
    """mobilenet_v2: feed normalised pixel coordinates to the decoder (helps road scenes; no rotations then)."""
    encoder_weights: str | None = "imagenet"
    """mobilenet_v2: 'imagenet' (../shared/weights/imagenet_mobilenet_v2), a state-dict path, or None (random)."""
    freeze_encoder_bn: bool = True
    """mobilenet_v2: keep the encoder's BatchNorm statistics fixed while training."""
    depth_activation: Literal["exp", "softplus"] = "exp"
    """How the output logit becomes a positive depth (x = 0 gives depth_prior_m)."""
    depth_prior_m: float = Field(3.0, gt=0)
    """Depth of a zero logit, metres: about the scene's typical depth (3 indoors, 10 for KITTI)."""
    confidence: bool = False
    """Add a confidence output (trained with a Laplace likelihood of the relative error)."""


class PredictorConfig(BaseModel):
    """How the tracker runs the network (stored in the checkpoint; overridable at load time)."""

    model_config = ConfigDict(extra="forbid")

    input_hw: tuple[int, int] = (228, 304)
    """Network input (height, width), pixels; images are resized to it and depth back to theirs."""
    num_threads: int = Field(2, ge=1)
    """torch (or onnxruntime) CPU threads for inference."""
    ba_depth_sigma_rel: float | None = Field(None, gt=0)
    """This network's depth noise for local BA, sigma_z / z: what the tracker uses unless
    ``slam.frontend.mapping.depth_sigma_rel`` is set (``slam.local_mapping``). None: the library's default."""


ArchBuilder = Callable[[DepthNetConfig, bool], nn.Module]
DEPTH_ARCHS: dict[str, ArchBuilder] = {}


def register_depth_arch(name: str) -> Callable[[ArchBuilder], ArchBuilder]:
    """Register ``fn(cfg, pretrained) -> nn.Module`` under ``name`` (duplicates are refused)."""

    def deco(fn: ArchBuilder) -> ArchBuilder:
        if name in DEPTH_ARCHS:
            raise ConfigError(f"depth architecture {name!r} is already registered")
        DEPTH_ARCHS[name] = fn
        return fn

    return deco


@register_depth_arch("fcn8s_vgg16")
def _build_fcn(cfg: DepthNetConfig, pretrained: bool) -> nn.Module:
    from nets.depth_fcn import FCN8sDepth

    return FCN8sDepth(cfg.width, cfg.dropout, cfg.depth_activation, cfg.depth_prior_m, cfg.confidence)


@register_depth_arch("mobilenet_v2")
def _build_mobilenet(cfg: DepthNetConfig, pretrained: bool) -> nn.Module:
    from nets.depth_mobilenet import MobileNetV2Depth

    weights = None
    if pretrained and cfg.encoder_weights:
        if cfg.encoder_weights == "imagenet":
            from nets.weights import require

            weights = require("imagenet_mobilenet_v2")
        else:
            weights = Path(cfg.encoder_weights)
    return MobileNetV2Depth(weights, cfg.decoder_channels, cfg.freeze_encoder_bn, cfg.depth_activation,
                            cfg.depth_prior_m, cfg.confidence, cfg.frozen_encoder_blocks, cfg.coord_channels)


def build_depth_net(cfg: DepthNetConfig, pretrained: bool = True) -> nn.Module:
    """The network ``cfg.arch``; ``pretrained`` loads ImageNet encoder weights where the arch has them
    (off when a checkpoint's full state dict is loaded next)."""
    if cfg.arch not in DEPTH_ARCHS:
        raise ConfigError(f"unknown depth architecture {cfg.arch!r}; known: {', '.join(DEPTH_ARCHS)}")
    return DEPTH_ARCHS[cfg.arch](cfg, pretrained)


# ----------------------------------------------------------------------------------------------
# Checkpoints


def save_checkpoint(path: str | Path, model: nn.Module, net_cfg: DepthNetConfig, predictor_cfg: PredictorConfig,
                    optimizer: torch.optim.Optimizer | None = None, lr_scheduler=None, epoch: int = 0,
                    iteration: int = 0, config: dict | None = None, metrics: dict | None = None) -> Path:
    """Write a semslam depth checkpoint (module docstring) atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "net": net_cfg.model_dump(mode="json"), "predictor": predictor_cfg.model_dump(mode="json"),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "lr_scheduler": lr_scheduler.state_dict() if lr_scheduler is not None else None,
        "epoch": epoch, "iteration": iteration, "config": config, "metrics": metrics,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """Load and check a semslam depth checkpoint (tensors on the CPU). Raises DepthError otherwise."""
    p = Path(path)
    if not p.is_file():
        raise DepthError(f"{p}: depth network weights not found; {TRAIN_HINT}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip or unsupported-type errors all mean "not ours"
        raise DepthError(f"{p}: not a semslam depth checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120]}); {TRAIN_HINT}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DepthError(f"{p}: not a semslam depth checkpoint (no format={CHECKPOINT_FORMAT!r} entry); {TRAIN_HINT}")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise DepthError(f"{p}: semslam depth checkpoint version {ckpt.get('version')}, this semslam reads {CHECKPOINT_VERSION}")
    return ckpt


def model_from_checkpoint(ckpt: dict, source: str = "checkpoint") -> tuple[nn.Module, DepthNetConfig, PredictorConfig]:
    """Rebuild the network stored in a checkpoint dict (from ``read_checkpoint``), in eval mode."""
    try:
        net_cfg = DepthNetConfig(**ckpt["net"])
        pred_cfg = PredictorConfig(**ckpt["predictor"])
    except (KeyError, TypeError, ValidationError) as e:
        raise DepthError(f"{source}: the checkpoint's architecture config is unreadable ({str(e).splitlines()[0]})") from None
    model = build_depth_net(net_cfg, pretrained=False)
    try:
        # A packed checkpoint (``pack_checkpoint``) stores float16: the network always runs in float32.
        state = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in ckpt["model"].items()}
        model.load_state_dict(state)
    except (KeyError, RuntimeError) as e:
        raise DepthError(f"{source}: weights do not fit the stored {net_cfg.arch} architecture ({str(e).splitlines()[0][:160]})") from None
    return model.eval(), net_cfg, pred_cfg


def pack_checkpoint(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write the model of checkpoint ``src`` to ``dst`` without optimiser state, floating-point
    tensors as float16 when ``half`` (the shipped default network: half the size; loading casts
    back to float32). Architecture, predictor, training config and metrics are kept. Returns ``dst``."""
    ckpt = read_checkpoint(src)
    model_from_checkpoint(ckpt, str(src))  # refuse to pack what would not load
    state = {k: v.half() if half and v.is_floating_point() else v for k, v in ckpt["model"].items()}
    packed = {**ckpt, "model": state, "optimizer": None, "lr_scheduler": None}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(packed, tmp)
    tmp.replace(dst)
    return dst


# ----------------------------------------------------------------------------------------------
# Inference


def preprocess(rgb: np.ndarray, input_hw: tuple[int, int]) -> np.ndarray:
    """rgb (H, W, 3) uint8 -> (1, 3, h, w) float32, resized to ``input_hw`` and ImageNet-normalised."""
    import cv2

    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise DepthError(f"depth network input must be (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    h, w = input_hw
    if rgb.shape[:2] != (h, w):
        interp = cv2.INTER_AREA if rgb.shape[0] > h else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (w, h), interpolation=interp)
    x = (rgb.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def _resize_back(m: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if m.shape == hw:
        return m.astype(np.float32, copy=False)
    return cv2.resize(m.astype(np.float32), (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)


class _CostLog:
    """Wall and thread-CPU time of every ``predict`` call, shared by both predictors."""

    ba_depth_sigma_rel: float | None = None
    """The checkpoint's ``PredictorConfig.ba_depth_sigma_rel`` (set by ``load_depth_predictor``)."""

    def _init_costs(self) -> None:
        self.last_ms = self.last_cpu_ms = 0.0
        self._costs: list[tuple[float, float]] = []

    def _record(self, t0: float, c0: float) -> None:
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        self.last_cpu_ms = (time.thread_time() - c0) * 1000.0
        self._costs.append((self.last_ms, self.last_cpu_ms))

    def cost_summary(self) -> dict:
        """``calls``, median ``ms`` (wall) and ``cpu_ms`` (thread CPU) per call, ``input_hw``,
        ``num_threads`` and ``backend`` (torch or onnxruntime)."""
        c = np.array(self._costs).reshape(-1, 2)
        med = np.median(c, axis=0) if len(c) else (float("nan"),) * 2
        return {"calls": len(c), "ms_median": round(float(med[0]), 2), "cpu_ms_median": round(float(med[1]), 2),
                "input_hw": list(self.input_hw), "num_threads": self.num_threads, "backend": self.backend}

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        return self.predict_with_confidence(rgb)[0]


class DepthNetPredictor(_CostLog):
    """A torch depth network as a ``slam.depth.DepthPredictor`` (batch 1, CPU).

    ``predict(rgb)``: rgb (H, W, 3) uint8 -> depth_m (H, W) float32 metres at the input resolution.
    ``predict_with_confidence(rgb)`` also returns confidence (H, W) float32 in (0, 1), or None when
    the network has no confidence head. ``last_ms`` is the wall time of the last call, ``last_cpu_ms``
    the calling thread's CPU time (``time.thread_time``: all of it with ``num_threads=1``; unlike wall
    time it does not grow with other processes' load); ``cost_summary()`` their medians over all calls.
    """

    backend = "torch"

    def __init__(self, model: nn.Module, input_hw: tuple[int, int] = (228, 304), num_threads: int = 2,
                 net_cfg: DepthNetConfig | None = None):
        self.model = model.eval()
        self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        self.num_threads = num_threads
        self.net_cfg = net_cfg
        self._init_costs()

    def predict_with_confidence(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        t0, c0 = time.perf_counter(), time.thread_time()
        if torch.get_num_threads() != self.num_threads:
            torch.set_num_threads(self.num_threads)
        x = torch.from_numpy(preprocess(rgb, self.input_hw))
        with torch.inference_mode():
            out = self.model(x)
        hw = rgb.shape[:2]
        depth = _resize_back(out["depth_m"][0, 0].numpy(), hw)
        conf = _resize_back(out["confidence"][0, 0].numpy(), hw) if "confidence" in out else None
        self._record(t0, c0)
        return depth, conf


class OnnxDepthPredictor(_CostLog):
    """An exported depth network run by onnxruntime (CPU), same interface as ``DepthNetPredictor``.

    The input size is the one baked into the ``.onnx`` graph (read from its input shape). On this
    2-core CPU it is about twice as fast as torch for the shipped network (``semslam bench depth
    --onnx weights/depth_mobilenet_kitti.pth``: 128x416, one thread, 17.8 against 36.6 ms).
    """

    backend = "onnxruntime"

    def __init__(self, path: str | Path, num_threads: int = 2, net_cfg: DepthNetConfig | None = None):
        try:
            import onnxruntime as ort
        except ImportError:
            raise DepthError("onnx depth weights need onnxruntime, which is not installed (pip install onnxruntime)") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = num_threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own Fail / InvalidGraph types
            raise DepthError(f"{path}: not a readable ONNX depth network ({str(e).splitlines()[0][:160]})") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_hw = (int(inp.shape[2]), int(inp.shape[3]))
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.num_threads = num_threads
        self.net_cfg = net_cfg
        self._init_costs()

    def predict_with_confidence(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        t0, c0 = time.perf_counter(), time.thread_time()
        outs = dict(zip(self.output_names, self.session.run(None, {self.input_name: preprocess(rgb, self.input_hw)})))
        hw = rgb.shape[:2]
        depth = _resize_back(outs["depth_m"][0, 0], hw)
        conf = _resize_back(outs["confidence"][0, 0], hw) if "confidence" in outs else None
        self._record(t0, c0)
        return depth, conf


class _OnnxWrapper(nn.Module):
    """Dict outputs -> a tuple in a fixed order for the ONNX exporter."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.names = ["depth_m"] + (["confidence"] if getattr(model, "confidence", False) else [])

    def forward(self, image: torch.Tensor):
        out = self.model(image)
        return tuple(out[k] for k in self.names)


def export_onnx(weights: str | Path, out_path: str | Path, input_hw: tuple[int, int] | None = None, opset: int = 17) -> Path:
    """Export a depth checkpoint to ONNX at a fixed input size (default: the checkpoint's).

    The graph has input ``image`` (1, 3, h, w) float32 (ImageNet-normalised) and outputs
    ``depth_m`` (1, 1, h, w) (and ``confidence``). Uses torch's TorchScript-based exporter
    (``dynamo=False``: no onnxscript needed), which needs the ``onnx`` package; running the file
    needs ``onnxruntime``.
    """
    model, _, pred_cfg = model_from_checkpoint(read_checkpoint(weights), str(weights))
    return _export_model(model, out_path, tuple(input_hw or pred_cfg.input_hw), opset)


def _export_model(model: nn.Module, out_path: str | Path, input_hw: tuple[int, int], opset: int = 17) -> Path:
    """``export_onnx`` of a network already in memory."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise DepthError("ONNX export needs the onnx package, which is not installed (pip install onnx)") from None
    h, w = input_hw
    wrapper = _OnnxWrapper(model).eval()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(wrapper, (torch.zeros(1, 3, h, w),), str(out_path), input_names=["image"],
                          output_names=wrapper.names, opset_version=opset, dynamo=False, do_constant_folding=True)
    return out_path


NetBackend = Literal["auto", "torch", "onnxruntime"]
ONNX_PARITY_REL = 1e-3
"""An export is used only when its depth matches torch's to this relative error on a test image."""


def onnx_cache_dir() -> Path:
    """Where checkpoints exported for onnxruntime are kept: ``$SEMSLAM_ONNX_CACHE``, by default
    ``$XDG_CACHE_HOME/semslam/onnx`` (``~/.cache/semslam/onnx``)."""
    import os

    if os.environ.get("SEMSLAM_ONNX_CACHE"):
        return Path(os.environ["SEMSLAM_ONNX_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "semslam" / "onnx"


def _onnx_export_for(path: Path, model: nn.Module, input_hw: tuple[int, int]) -> Path:
    """The ONNX export of checkpoint ``path`` at ``input_hw``, from the cache or made now (about 5 s).

    The cache name holds the checkpoint's sha256, so a retrained file gets a new export. A new export
    must reproduce torch's depth on a fixed random image (``ONNX_PARITY_REL``) before it is kept."""
    import hashlib
    import tempfile

    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    out = onnx_cache_dir() / f"{path.stem}-{digest}-{input_hw[0]}x{input_hw[1]}.onnx"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        cand = _export_model(model, Path(tmp) / out.name, input_hw)
        rgb = np.random.default_rng(0).integers(0, 255, (*input_hw, 3), dtype=np.uint8)
        ref = DepthNetPredictor(model, input_hw, 1).predict(rgb)
        got = OnnxDepthPredictor(cand, 1).predict(rgb)
        err = float(np.max(np.abs(got / np.maximum(ref, 1e-6) - 1.0)))
        if not err <= ONNX_PARITY_REL:
            raise DepthError(f"{path}: the ONNX export differs from torch by {err:.2g} (relative depth)")
        cand.replace(out)
    log.info("depth network exported for onnxruntime: %s", out)
    return out


def load_depth_predictor(path: str, num_threads: int | None = None, input_hw: tuple[int, int] | None = None,
                         backend: NetBackend = "auto"):
    """The ``DepthPredictor`` stored at ``path``: a semslam depth checkpoint (``.pth``) or an ONNX export.

    The checkpoint carries its architecture and predictor config, so this one call rebuilds the
    right network; ``num_threads`` / ``input_hw`` override the stored inference settings.
    ``backend``: torch runs the checkpoint as it is; onnxruntime runs its export (cached, see
    ``_onnx_export_for``); auto takes onnxruntime when onnx and onnxruntime are installed and the
    export works, else torch (with a warning saying why).
    Raises DepthError (saying how to train one) when the file is missing or not a depth checkpoint.
    """
    p = Path(path)
    if p.suffix == ".onnx" and p.is_file():
        return OnnxDepthPredictor(p, num_threads or 2)
    ckpt = read_checkpoint(p)
    model, net_cfg, pred_cfg = model_from_checkpoint(ckpt, str(p))
    hw = tuple(input_hw or pred_cfg.input_hw)
    threads = num_threads or pred_cfg.num_threads
    pred = None
    if backend != "torch":
        try:
            pred = OnnxDepthPredictor(_onnx_export_for(p, model, hw), threads, net_cfg)
            log.info("depth network %s from %s (input %dx%d, onnxruntime)", net_cfg.arch, p, *hw)
        except (DepthError, ImportError, OSError, RuntimeError) as e:
            if backend == "onnxruntime":
                raise DepthError(f"{p}: cannot run on onnxruntime ({str(e).splitlines()[0][:160]})") from None
            log.warning("%s: running the depth network on torch, not onnxruntime (%s)", p, str(e).splitlines()[0][:160])
    if pred is None:
        log.info("depth network %s from %s (input %dx%d, torch)", net_cfg.arch, p, *hw)
        pred = DepthNetPredictor(model, hw, threads, net_cfg)
    pred.ba_depth_sigma_rel = pred_cfg.ba_depth_sigma_rel
    return pred


# ----------------------------------------------------------------------------------------------
# Keyframe mode: depth of a non-keyframe warped from the last keyframe


def warp_depth(depth_kf: np.ndarray, K: np.ndarray, T_kf_cur: np.ndarray, out_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Forward-warp a keyframe's depth map into the current camera (z-buffer, nearest pixel).

    depth_kf: (H, W) float32 metres, keyframe camera, 0 = invalid. K: (3, 3) pixels (same for both
    frames). T_kf_cur: (4, 4) float64 pose of the current camera in the keyframe camera (maps
    current-camera points into the keyframe), as the tracker has it (``T_kf_cam``).
    Returns depth_cur (H, W) float32 metres in the current camera, 0 where no keyframe pixel lands
    (disocclusions, borders). Each keyframe pixel splats to the 2x2 nearest current pixels so
    that small zooms leave no pinholes.
    """
    h, w = depth_kf.shape if out_hw is None else out_hw
    v, u = np.nonzero(depth_kf > 0)
    z = depth_kf[v, u].astype(np.float64)
    Kinv = np.linalg.inv(K)
    pts_kf = (Kinv @ np.stack([u + 0.0, v + 0.0, np.ones_like(z)])) * z  # (3, N) keyframe camera
    T_cur_kf = np.linalg.inv(T_kf_cur)
    pts = T_cur_kf[:3, :3] @ pts_kf + T_cur_kf[:3, 3:4]
    front = pts[2] > 1e-6
    pts = pts[:, front]
    uv = (K @ pts)[:2] / pts[2]
    zc = pts[2]
    out = np.full(h * w, np.inf)
    for du in (0.0, 1.0):
        for dv in (0.0, 1.0):
            ui = np.floor(uv[0] + du).astype(np.int64)
            vi = np.floor(uv[1] + dv).astype(np.int64)
            ok = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            np.minimum.at(out, vi[ok] * w + ui[ok], zc[ok])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h, w).astype(np.float32)


class KeyframeDepthWarper:
    """Runs the network only on keyframes and warps the keyframe's depth to the frames in between.

    Needs the tracked pose, so the caller (the frontend or pipeline) drives it:
    ``depth(rgb, is_keyframe, T_kf_cur)``: rgb (H, W, 3) uint8; is_keyframe: run the net and make
    this frame the new reference; T_kf_cur: (4, 4) pose of this frame in the last keyframe (the
    motion-model prediction before tracking, or the tracked pose). Returns depth_m (H, W) float32.
    Holes left by the warp are 0 (invalid), which the tracker already treats as "no depth".
    """

    def __init__(self, predictor, K: np.ndarray):
        self.predictor, self.K = predictor, np.asarray(K, dtype=np.float64)
        self.depth_kf: np.ndarray | None = None

    def depth(self, rgb: np.ndarray, is_keyframe: bool, T_kf_cur: np.ndarray | None = None) -> np.ndarray:
        if is_keyframe or self.depth_kf is None or T_kf_cur is None:
            self.depth_kf = self.predictor.predict(rgb)
            return self.depth_kf
        return warp_depth(self.depth_kf, self.K, T_kf_cur, rgb.shape[:2])
