"""YOLO26, the paper's detector: ultralytics' own ``DetectionModel`` built from its ``yolo26.yaml`` (the scale
letter n, s, m, l or x picks the size) with one class, behind the interface of
:class:`~synloc_exp.models.rtmdet.RTMDet`.

**An optional extra.** ultralytics is AGPL-3.0, so it is never part of the default install: ``pip install -e
'.[yolo26]'`` (the headless build of ultralytics 8.4.190; :data:`INSTALL_COMMAND`). This module imports it only
when a YOLO26 is built or loaded (:func:`import_ultralytics`); without it that fails with an ``ImportError``
naming the extra, and so does the config validation of a run that would build one.

**Offline.** Before ultralytics is first imported, its offline mode is set (``YOLO_OFFLINE=1``: no online check)
and its settings directory, unless the user has chosen one (``YOLO_CONFIG_DIR``), is a temporary folder of this
process, removed at exit: building, loading a local checkpoint, training and predicting open no connection
(``tests/test_yolo26.py`` guards the sockets). What its import changes in the whole process and this project
relies on is put back: ``torch.save`` (ultralytics wraps it in retries), OpenCV's thread count (it sets 0),
numpy's print options and an unset ``OMP_NUM_THREADS`` (it sets 1 for subprocesses).

**Output.** ``forward`` takes (B, 3, H, W) RGB pixels in 0..255 (H, W multiples of 32) and returns a
:class:`YOLO26Output`: the four fields of RTMDet's ``DetectorOutput`` (class logits (B, A, C); boxes (B, A, 4)
xyxy in input pixels; anchor points (A, 2) at ``(j + 0.5) * stride``, stride 8 first; their strides) decoded as
ultralytics' ``Detect`` head decodes them, plus ``head``, the head's raw output that its loss reads. The same
``models.detection.postprocess`` (score floor, top-k, NMS) then makes the detections, so every tiling, the
localizer and the evaluation take a YOLO26 as they take an RTMDet.

**Which head is decoded.** YOLO26 has two heads on the same features: one-to-many (top-10 assignment, needs NMS)
and one-to-one (one positive per object, NMS-free; trained on detached features). Both are trained (ultralytics'
``E2ELoss``: :mod:`synloc_exp.training.detector.yolo26_loss`); ``branch`` picks the one decoded, by default
``one2many``: it is ultralytics 8.4.190's own default for prediction and validation (``nms=None``, "external
NMS"; the NMS-free head only with ``nms=False``), so it is what ``yolo predict`` and ``yolo val`` run, and this
project's decoding and its tiling merge run NMS on every detector anyway.
``branch="one2one"`` decodes the NMS-free head instead (its boxes go through the same NMS, which then has
little to remove).

**Starting weights.** :func:`load_ultralytics_weights` fills a YOLO26 from a local ultralytics checkpoint (e.g.
the COCO ``yolo26l.pt``; nothing is downloaded), keeping COCO's person row (0). Every tensor must fit, but for
YOLO26-n's classification towers: they are ``max(P3 width, min(classes, 100))`` wide, 64 with one class and 80
with COCO's, so they keep their initialization, as ultralytics' own fine-tuning leaves them (s, m, l and x fit
whole). An ultralytics ``.pt`` pickles whole modules (its ``DetectionModel``), not a state dict: the file is
unpickled, which can run any code it holds, so name only a checkpoint you trust (ultralytics' release, or your
own).

Sizes: with COCO's 80 classes, fused (BatchNorm folded, the unused head dropped) as ultralytics reports them,
n 2.41M, s 9.50M, m 20.41M, l 24.81M, x 55.73M parameters (``tests/test_yolo26_slow.py`` checks them against
ultralytics' own model). YOLO26-L is the class of RTMDet-m (24.7M).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import importlib.util
import logging
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from synloc_exp.models.checkpoint_io import check_state_dict, checkpoint_file, read_checkpoint

log = logging.getLogger(__name__)

EXTRA = "yolo26"
INSTALL_COMMAND = "pip install -e '.[yolo26]'"
ULTRALYTICS_VERSION = "8.4.190"  # the pin of the extra in pyproject.toml
SCALES = ("n", "s", "m", "l", "x")
BRANCHES = ("one2many", "one2one")
# The ``network`` entry of :attr:`YOLO26.config`, which tells ``load_detector`` what to rebuild.
NETWORK = "yolo26"
COCO_PERSON = 0
# The ultralytics modules this project uses, imported together under :func:`import_ultralytics`.
ULTRALYTICS_MODULES = (
    "ultralytics",
    "ultralytics.cfg",
    "ultralytics.nn.tasks",
    "ultralytics.utils.loss",
    "ultralytics.utils.tal",
)


def missing_extra_message() -> str:
    """What to do when ultralytics is not installed."""
    return (
        f"YOLO26 (detector=yolo26_*) needs the optional extra [{EXTRA}]: ultralytics {ULTRALYTICS_VERSION}, licensed "
        f"AGPL-3.0 and so not part of the default install; install it with `{INSTALL_COMMAND}`"
    )


def ultralytics_available() -> bool:
    """Whether ultralytics can be imported, without importing it."""
    if "ultralytics" in sys.modules:
        return sys.modules["ultralytics"] is not None  # None: an import made to fail (as tests do)
    return importlib.util.find_spec("ultralytics") is not None


def _offline_environment() -> None:
    os.environ["YOLO_OFFLINE"] = "1"
    if not os.environ.get("YOLO_CONFIG_DIR"):
        folder = tempfile.mkdtemp(prefix="synloc-ultralytics-")
        atexit.register(shutil.rmtree, folder, True)
        os.environ["YOLO_CONFIG_DIR"] = folder


@contextlib.contextmanager
def _process_state_kept() -> Iterator[None]:
    """Puts back what importing ultralytics changes in the whole process (module docstring)."""
    import cv2
    import numpy as np

    save, threads, printoptions = torch.save, cv2.getNumThreads(), np.get_printoptions()
    omp = os.environ.get("OMP_NUM_THREADS")
    try:
        yield
    finally:
        torch.save = save
        cv2.setNumThreads(threads)
        np.set_printoptions(**printoptions)
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)


def import_ultralytics():
    """The ``ultralytics`` package, imported offline with its settings out of the user's home (module docstring);
    an ``ImportError`` naming the extra and its install command when it is not installed."""
    first = "ultralytics" not in sys.modules
    if first:
        _offline_environment()
    try:
        with _process_state_kept() if first else contextlib.nullcontext():
            modules = [importlib.import_module(name) for name in ULTRALYTICS_MODULES]
    except ImportError as err:
        raise ImportError(f"{missing_extra_message()} (importing ultralytics failed: {err})") from err
    ultralytics = modules[0]
    if first and getattr(ultralytics, "__version__", None) != ULTRALYTICS_VERSION:
        log.warning(
            "ultralytics %s installed; the [yolo26] extra pins %s", ultralytics.__version__, ULTRALYTICS_VERSION
        )
    if not first and os.environ.get("YOLO_OFFLINE") != "1":
        # Imported by someone else first: its online check has run and its settings are in the user's home.
        log.warning("ultralytics was imported before synloc_exp could set YOLO_OFFLINE=1 and YOLO_CONFIG_DIR")
        os.environ["YOLO_OFFLINE"] = "1"  # later online checks read it
    return ultralytics


def model_yaml(scale: str) -> Path:
    """The model file ultralytics resolves ``yolo26<scale>.yaml`` to (``cfg/models/26/yolo26.yaml`` at that scale)."""
    return Path(import_ultralytics().__file__).parent / "cfg" / "models" / "26" / f"yolo26{scale}.yaml"


class YOLO26Output(NamedTuple):
    """RTMDet's ``DetectorOutput`` fields (cls_logits (B, A, C); boxes (B, A, 4) xyxy in input pixels; points
    (A, 2); strides (A,)) of the decoded head, and ``head``: the raw output of both heads,
    ``{"one2many": {"boxes": (B, 4, A), "scores": (B, C, A), "feats": [...]}, "one2one": {...}}``."""

    cls_logits: torch.Tensor
    boxes: torch.Tensor
    points: torch.Tensor
    strides: torch.Tensor
    head: dict[str, dict[str, Any]]


class YOLO26(nn.Module):
    """YOLO26 (ultralytics', see the module docstring) as a one-stage person detector.

    Args:
        scale: the size, one of :data:`SCALES` (ultralytics' ``yolo26<scale>.yaml``).
        num_classes: 1 (person) for SynLoc; 80 for COCO.
        branch: the head decoded by ``forward``, ``one2many`` (ultralytics' default, with NMS) or ``one2one``.

    ``model`` is ultralytics' ``DetectionModel``; its ``args`` hold ultralytics' default hyperparameters, which its
    criterion reads (``model.loss(batch)`` works as in ultralytics).
    """

    strides: tuple[int, ...] = (8, 16, 32)

    def __init__(self, scale: str = "l", num_classes: int = 1, branch: str = "one2many") -> None:
        super().__init__()
        if scale not in SCALES:
            raise ValueError(f"YOLO26 scale must be one of {list(SCALES)}, got {scale!r}")
        if branch not in BRANCHES:
            raise ValueError(f"YOLO26 branch must be one of {list(BRANCHES)}, got {branch!r}")
        import_ultralytics()
        from ultralytics.cfg import get_cfg
        from ultralytics.nn.tasks import DetectionModel, yaml_model_load
        from ultralytics.utils import DEFAULT_CFG

        definition = yaml_model_load(model_yaml(scale))
        definition["nc"] = int(num_classes)  # as DetectionModel(nc=...) sets it, without its log line
        self.model = DetectionModel(definition, nc=num_classes, verbose=False)
        self.model.args = get_cfg(DEFAULT_CFG)
        if tuple(int(s) for s in self.model.stride) != self.strides:
            raise ValueError(f"YOLO26 strides {self.model.stride.tolist()}, expected {list(self.strides)}")
        self.scale, self.num_classes, self.branch = scale, int(num_classes), branch
        # What ``load_detector`` rebuilds the network from (the weights come from the checkpoint).
        self.config = {"network": NETWORK, "scale": scale, "num_classes": self.num_classes, "branch": branch}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> YOLO26:
        """The network of a :attr:`config` (as a checkpoint stores it)."""
        return cls(**{k: v for k, v in config.items() if k != "network"})

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, images: torch.Tensor) -> YOLO26Output:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"YOLO26 expects (B, 3, H, W) images, got shape {tuple(images.shape)}")
        if images.shape[-2] % 32 or images.shape[-1] % 32:
            raise ValueError(f"YOLO26 input height and width must be multiples of 32, got {tuple(images.shape[-2:])}")
        from ultralytics.utils.tal import make_anchors

        head_module = self.model.model[-1]
        out = self.model(images.to(next(self.model.parameters()).dtype) / 255)
        # Training: the raw output of both heads; evaluation: (ultralytics' own decoding, the raw output).
        head = out[1] if isinstance(out, tuple) else out
        raw = head[self.branch]
        anchors, stride = make_anchors(raw["feats"], head_module.stride, 0.5)  # grid units, (A, 2) and (A, 1)
        points = anchors * stride
        distances = head_module.dfl(raw["boxes"]).transpose(1, 2) * stride  # (B, A, 4) ltrb in pixels
        boxes = torch.cat([points - distances[..., :2], points + distances[..., 2:]], dim=-1)
        return YOLO26Output(raw["scores"].transpose(1, 2), boxes, points, stride.squeeze(-1), head)


def class_row_keys(model: YOLO26) -> set[str]:
    """The state-dict keys of the last convolution of every classification branch (both heads): one row per class."""
    head = model.model.model[-1]
    last = {id(seq[-1]) for branch in (head.cv3, getattr(head, "one2one_cv3", None)) if branch for seq in branch}
    return {f"{name}.{p}" for name, m in model.named_modules() if id(m) in last for p in ("weight", "bias")}


def load_ultralytics_weights(
    model: YOLO26, path: str | os.PathLike, class_rows: Sequence[int] | None = (COCO_PERSON,)
) -> None:
    """Fill a :class:`YOLO26` from a local ultralytics checkpoint (``yolo26l.pt`` as ultralytics publishes it, or
    one its trainer wrote; nothing is downloaded), exactly: every key, every shape, else a ``ValueError`` naming
    them; only YOLO26-n's classification towers, narrower with one class than with 80, keep their
    initialization (module docstring). The EMA weights are taken where the file has them (as ultralytics does),
    in float32.

    ``class_rows``: the COCO class rows kept, in order (default person, row 0; None keeps all, for a model with as
    many classes). The file is **unpickled** (module docstring): only for a checkpoint you trust.
    """
    path = checkpoint_file(path, "ultralytics checkpoint")  # before the extra is needed to unpickle it
    import_ultralytics()  # the checkpoint pickles ultralytics' classes
    log.info("unpickling the ultralytics checkpoint %s (a trusted file: unpickling can run code)", path)
    ckpt = read_checkpoint(path, trusted=True)
    source = None
    if isinstance(ckpt, Mapping):
        source = ckpt.get("ema") if ckpt.get("ema") is not None else ckpt.get("model")
    if not isinstance(source, nn.Module):
        raise ValueError(
            f"{path}: not an ultralytics checkpoint (no 'model' or 'ema' module); a YOLO26 starts from a .pt"
        )
    scale = getattr(source, "yaml", {}).get("scale")
    if scale and scale != model.scale:
        raise ValueError(f"{path}: a YOLO26-{scale} checkpoint, the model is YOLO26-{model.scale}")
    state = {f"model.{k}": v.float() if v.is_floating_point() else v for k, v in source.state_dict().items()}
    if class_rows is not None:
        rows = list(class_rows)
        for key in class_row_keys(model) & state.keys():
            value = state[key]
            if not rows or min(rows) < 0 or max(rows) >= value.shape[0]:
                raise ValueError(f"{key}: class_rows {rows} outside the checkpoint's {value.shape[0]} classes")
            state[key] = value[rows]
    ours = model.state_dict()
    # The classification towers are max(P3 width, min(classes, 100)) wide: YOLO26-n's (P3 width 64) is narrower
    # with one class than with COCO's 80. Those tensors keep their initialization, as ultralytics' own
    # fine-tuning leaves every tensor whose shape differs; anything else must fit exactly.
    head = next(name for name, m in model.named_modules() if m is model.model.model[-1])
    towers = tuple(f"{head}.{branch}." for branch in ("cv3", "one2one_cv3"))
    differ = {
        k.rpartition(".")[0]
        for k, v in state.items()
        if k.startswith(towers) and k in ours and v.shape != ours[k].shape
    }
    narrower = [k for k in state if k.rpartition(".")[0] in differ and k in ours]  # whole layers (a conv's bias too)
    if narrower:
        log.warning(
            "%s: %d tensors of YOLO26-%s's classification towers (%d classes) differ in shape from the checkpoint's "
            "and keep their initialization, e.g. %s",
            path,
            len(narrower),
            model.scale,
            model.num_classes,
            narrower[0],
        )
        state.update({k: ours[k] for k in narrower})
    check_state_dict(ours, state, path, " (a checkpoint of another YOLO26 size or of a fused model?)")
    model.load_state_dict(state)
    log.info(
        "loaded ultralytics YOLO26-%s weights from %s (%d tensors, class rows %s)", scale, path, len(state), class_rows
    )


__all__ = [
    "BRANCHES",
    "EXTRA",
    "INSTALL_COMMAND",
    "SCALES",
    "YOLO26",
    "YOLO26Output",
    "import_ultralytics",
    "load_ultralytics_weights",
    "missing_extra_message",
    "ultralytics_available",
]
