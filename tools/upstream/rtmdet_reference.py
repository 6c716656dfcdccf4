"""mmdet's RTMDet on one image, for ``tests/test_upstream_rtmdet.py``: ``python rtmdet_reference.py OUT SIZE...``.

Run by the side venv's Python (``make upstream-venv``). For each size (tiny, s, m, l, x) it builds the model from
mmdet 3.3.0's own ``rtmdet_<size>_8xb32-300e_coco.py`` with random weights and randomized BatchNorm statistics
(running variances from 1e-6 to 1, as in trained checkpoints; see ``randomize``), saves it as mmengine's Runner does
(``OUT/<size>.pth``: ``meta`` with numpy arrays, ``state_dict``), runs it on ``OUT/image.npy`` (written here: RGB
uint8 pixels) normalized as mmdet's data preprocessor does (BGR order, BGR-ordered mean and std), and writes
``OUT/<size>.npz``: the head's raw outputs decoded with mmdet's own prior generator and box coder (``run``), in
float32 and, with the suffix ``_f64``, in float64, and ``OUT/<size>.json``: the parameter count and the config's
network settings.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import shims
import torch

shims.install()

import mmdet  # noqa: E402
from mmdet.utils import register_all_modules  # noqa: E402
from mmengine.config import Config  # noqa: E402
from mmengine.logging import MMLogger  # noqa: E402
from mmengine.model import revert_sync_batchnorm  # noqa: E402
from mmengine.runner.checkpoint import save_checkpoint, weights_to_cpu  # noqa: E402

register_all_modules()
from mmdet.registry import MODELS  # noqa: E402

CONFIGS = Path(mmdet.__file__).parent / ".mim" / "configs" / "rtmdet"
# Not a multiple of 64 and not square, so that level sizes and the row-major order are both exercised.
HEIGHT, WIDTH = 160, 224


def build(size: str):
    MMLogger.get_current_instance().setLevel(logging.WARNING)  # not the init report of every parameter
    cfg = Config.fromfile(str(CONFIGS / f"rtmdet_{size}_8xb32-300e_coco.py"))
    cfg.model.backbone.pop("init_cfg", None)  # points at a URL
    model = revert_sync_batchnorm(MODELS.build(cfg.model))
    model.init_weights()
    return cfg, model.eval()


def randomize(model: torch.nn.Module, x: torch.Tensor, generator: torch.Generator) -> None:
    """Random weights and BatchNorm statistics like a trained network's, with activations of order one.

    Each conv's output channels are scaled by random factors (0.1..1), so that the maps its BatchNorm sees have
    small variances (down to 1e-6, below BatchNorm's eps); the running statistics are those of ``x`` at that
    layer (one pass, every earlier layer already randomized), perturbed; the affine gains are small (0.1..0.4):
    with gains near 1 a random network this deep is chaotic, and its own float32 outputs drift 1e-4 from its
    float64 ones. The prediction convs are redrawn far from the head's N(0, 0.01) init so that logits and
    distances vary over the image.
    """

    def uniform(n: int, low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=generator)

    head = model.bbox_head
    predictions = {id(m) for m in (*head.rtm_cls, *head.rtm_reg)}
    for m in model.modules():
        if isinstance(m, torch.nn.Conv2d) and id(m) in predictions:
            std = 0.5 / m.weight[0].numel() ** 0.5
            m.weight.data.copy_(torch.randn(m.weight.shape, generator=generator) * std)
            m.bias.data.copy_(torch.randn(m.bias.shape, generator=generator) * 0.1)
        elif isinstance(m, torch.nn.Conv2d):
            m.weight.data.mul_(10 ** uniform(m.out_channels, -1.0, 0.0).view(-1, 1, 1, 1))

    def calibrate(m: torch.nn.modules.batchnorm._BatchNorm, inputs: tuple[torch.Tensor]) -> None:
        n, flat = m.num_features, inputs[0].transpose(0, 1).reshape(m.num_features, -1)
        m.running_mean.copy_(flat.mean(1) + 0.1 * flat.std(1) * torch.randn(n, generator=generator))
        m.running_var.copy_(flat.var(1) * uniform(n, 0.5, 2.0))
        m.weight.data.copy_(uniform(n, 0.1, 0.4))
        m.bias.data.copy_(0.2 * torch.randn(n, generator=generator))

    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    hooks = [m.register_forward_pre_hook(calibrate) for m in norms]
    model.eval()
    with torch.no_grad():
        model.bbox_head(model.extract_feat(x))
    for hook in hooks:
        hook.remove()


@torch.no_grad()
def run(model: torch.nn.Module, x: torch.Tensor) -> tuple[np.ndarray, ...]:
    """The head's raw outputs on ``x`` decoded by mmdet: class logits (A, C), boxes (A, 4) xyxy, distances
    (A, 4) in pixels, priors (A, 2), level by level and row-major as mmdet flattens them."""
    head = model.bbox_head
    cls_scores, bbox_preds = head(model.extract_feat(x))
    sizes_hw = [c.shape[-2:] for c in cls_scores]
    priors = torch.cat(head.prior_generator.grid_priors(sizes_hw, dtype=x.dtype, device=x.device))
    cls = torch.cat([c[0].permute(1, 2, 0).reshape(-1, head.cls_out_channels) for c in cls_scores])
    dist = torch.cat([b[0].permute(1, 2, 0).reshape(-1, 4) for b in bbox_preds])
    boxes = head.bbox_coder.decode(priors[:, :2], dist)
    return cls.numpy(), boxes.numpy(), dist.numpy(), priors[:, :2].numpy()


def image(generator: torch.Generator) -> np.ndarray:
    """Smooth colour gradients plus noise, RGB uint8 (H, W, 3); the channels differ so a swap would show."""
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    base = np.stack([255 * xs / WIDTH, 255 * ys / HEIGHT, 128 + 100 * np.sin(xs / 9 + ys / 13)], axis=-1)
    noise = torch.rand(HEIGHT, WIDTH, 3, generator=generator, dtype=torch.float64).numpy() * 40
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def main(out: Path, sizes: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    rgb = image(generator)
    np.save(out / "image.npy", rgb)
    for size in sizes:
        cfg, model = build(size)
        pre = cfg.model.data_preprocessor
        assert pre.bgr_to_rgb is False, "RTMDet is expected to read BGR"
        # In float64, so that the float32 and float64 runs see the same input up to its own rounding.
        bgr = torch.from_numpy(rgb[..., ::-1].copy()).permute(2, 0, 1)[None].double()
        x = (bgr - torch.tensor(pre.mean).view(1, 3, 1, 1)) / torch.tensor(pre.std).view(1, 3, 1, 1)
        randomize(model, x.float(), generator)
        norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        variances = torch.cat([m.running_var for m in norms])
        outputs = {}
        for dtype, suffix in ((torch.float32, ""), (torch.float64, "_f64")):
            cls, boxes, dist, priors = run(model.to(dtype), x.to(dtype))
            outputs |= {f"cls_logits{suffix}": cls, f"boxes{suffix}": boxes, f"distances{suffix}": dist}
        model.float()
        np.savez(out / f"{size}.npz", priors=priors, **outputs)
        meta = {
            "dataset_meta": {"classes": ("person",) * 80, "palette": np.arange(240, dtype=np.uint8).reshape(80, 3)},
            "seed": np.int64(0),
            "mmdet_version": mmdet.__version__,
        }
        save_checkpoint({"meta": meta, "state_dict": weights_to_cpu(model.state_dict())}, str(out / f"{size}.pth"))
        settings = {
            "num_parameters": sum(p.numel() for p in model.parameters()),
            "deepen_factor": cfg.model.backbone.deepen_factor,
            "widen_factor": cfg.model.backbone.widen_factor,
            "neck_in_channels": list(cfg.model.neck.in_channels),
            "neck_channels": cfg.model.neck.out_channels,
            "num_csp_blocks": cfg.model.neck.num_csp_blocks,
            "feat_channels": cfg.model.bbox_head.feat_channels,
            "stacked_convs": cfg.model.bbox_head.stacked_convs,
            "exp_on_reg": cfg.model.bbox_head.exp_on_reg,
            "num_classes": cfg.model.bbox_head.num_classes,
            "prior_offset": cfg.model.bbox_head.anchor_generator.offset,
            "strides": list(cfg.model.bbox_head.anchor_generator.strides),
            "running_var_range": [float(variances.min()), float(variances.max())],
            "mean": list(pre.mean),
            "std": list(pre.std),
        }
        (out / f"{size}.json").write_text(json.dumps(settings, indent=1))
        print(size, settings, flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2:])
