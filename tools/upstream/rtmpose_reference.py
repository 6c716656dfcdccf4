"""mmpose's own RTMPose with random weights: the checkpoint, an input image and the SimCC logits it computes.

Run by the side venv's Python (``make upstream-venv``), never imported by the project::

    python rtmpose_reference.py OUT_DIR CONFIG [CONFIG ...] [--seed N]

``CONFIG`` names a file of mmpose's ``configs/body_2d_keypoint/rtmpose/body8/`` without ``.py``. For each,
``OUT_DIR/CONFIG/`` receives:

- ``checkpoint.pth``: written by mmengine's ``save_checkpoint`` as a Runner would, ``meta.dataset_meta`` full
  of numpy arrays (the dataset's parsed metainfo);
- ``outputs.npz``: ``image`` (B, 3, H, W) RGB pixels 0..255 as float32, ``logits_x`` / ``logits_y`` of the
  backbone + head forward in eval mode, ``preprocessor_diff`` (the hand normalisation against mmpose's own
  ``PoseDataPreprocessor`` fed the BGR image);
- ``config.json``: the values of the config that the project's ``RTMPose`` must equal.

The weights are random and the BatchNorm statistics randomized as a trained network's look: running variances
log-uniform in 1e-3..1, random running means and affine parameters. Each conv is rescaled per channel so that
what reaches its BatchNorm has roughly those statistics (a calibration pass with hooks): the activations stay
of order one through the depth of RTMPose-X, while the eps of every BatchNorm still matters.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import shims

shims.install()

import mmpose  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mmengine.config import Config  # noqa: E402
from mmengine.model import revert_sync_batchnorm  # noqa: E402
from mmengine.runner.checkpoint import save_checkpoint  # noqa: E402
from mmpose.datasets.datasets.utils import parse_pose_metainfo  # noqa: E402
from mmpose.registry import MODELS  # noqa: E402
from mmpose.structures import PoseDataSample  # noqa: E402
from mmpose.utils import register_all_modules  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn.modules.batchnorm import _BatchNorm  # noqa: E402

MIM = Path(mmpose.__file__).parent / ".mim"
BODY8 = MIM / "configs" / "body_2d_keypoint" / "rtmpose" / "body8"
BATCH = 2
# The keypoint sets of the body8 configs: COCO-17 and Halpe-26.
DATASET_OF_KEYPOINTS = {17: "coco.py", 26: "halpe26.py"}


def build(config: str) -> tuple[nn.Module, Config]:
    cfg = Config.fromfile(str(BODY8 / f"{config}.py"))
    cfg.model.backbone.pop("init_cfg", None)  # a URL: nothing is downloaded
    model = revert_sync_batchnorm(MODELS.build(cfg.model))
    return model.eval(), cfg


def randomize(model: nn.Module, generator: torch.Generator, calibration: torch.Tensor) -> None:
    """Random weights everywhere, then BatchNorm statistics as described in the module docstring."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if ".bn." in name and leaf == "weight" or leaf in ("g", "scale"):
                p.copy_(torch.rand(p.shape, generator=generator) + 0.5)
            elif leaf == "bias" or leaf in ("gamma", "beta"):
                p.copy_(torch.randn(p.shape, generator=generator) * (0.2 if ".bn." in name else 0.5))
            else:
                fan_in = p[0].numel() if p.ndim > 1 else p.numel()
                p.copy_(torch.randn(p.shape, generator=generator) / math.sqrt(fan_in))
    modules = dict(model.named_modules())
    handles = []
    for name, bn in modules.items():
        if isinstance(bn, _BatchNorm):
            conv = modules[name.rsplit(".", 1)[0] + ".conv"]
            handles.append(bn.register_forward_pre_hook(_calibrate(conv, generator)))
    with torch.no_grad():
        model.head.forward(model.extract_feat(calibration))
    for handle in handles:
        handle.remove()


def _calibrate(conv: nn.Conv2d, generator: torch.Generator):
    """A pre-hook that rescales ``conv`` (no bias, so its output scales with it) per output channel and sets
    the BatchNorm's running statistics near what it then receives."""

    def hook(bn: _BatchNorm, args):
        (x,) = args
        channels = x.shape[1]
        var = 10 ** (-3 * torch.rand(channels, generator=generator))  # log-uniform in 1e-3..1
        mismatch = torch.rand(channels, generator=generator) + 0.5  # running stats never fit a batch exactly
        scale = var.sqrt() / x.std(dim=(0, 2, 3)).clamp(min=1e-6) * mismatch
        conv.weight.mul_(scale.view(-1, *([1] * (conv.weight.ndim - 1))))
        x = x * scale.view(1, -1, 1, 1)
        noise = torch.randn(channels, generator=generator) * var.sqrt() * 0.5
        bn.running_mean.copy_(x.mean(dim=(0, 2, 3)) + noise)
        bn.running_var.copy_(var)
        bn.num_batches_tracked.fill_(int(torch.randint(1, 10**6, (1,), generator=generator)))
        return (x,)

    return hook


def reference(config: str, out: Path, seed: int) -> None:
    model, cfg = build(config)
    w, h = cfg.codec.input_size
    generator = torch.Generator().manual_seed(seed)
    randomize(model, generator, torch.randn(4, 3, h, w, generator=generator))

    image = torch.randint(0, 256, (BATCH, 3, h, w), generator=generator).float()  # RGB, as the project reads
    pre = cfg.model.data_preprocessor
    # bgr_to_rgb=True: mmpose's pipeline loads BGR, the preprocessor flips to RGB, then normalises with the
    # RGB-ordered mean/std; feeding it the BGR version of our RGB image must give the same tensor.
    assert pre.bgr_to_rgb, f"{config}: expected bgr_to_rgb=True"
    mean = torch.tensor(pre.mean).view(1, 3, 1, 1)
    std = torch.tensor(pre.std).view(1, 3, 1, 1)
    normalised = (image - mean) / std
    with torch.no_grad():
        data = model.data_preprocessor(
            {"inputs": list(image.flip(1)), "data_samples": [PoseDataSample() for _ in range(BATCH)]}, False
        )
        logits_x, logits_y = model.head.forward(model.extract_feat(normalised))
    preprocessor_diff = float((data["inputs"] - normalised).abs().max())

    out.mkdir(parents=True, exist_ok=True)
    dataset_file = MIM / "configs" / "_base_" / "datasets" / DATASET_OF_KEYPOINTS[cfg.model.head.out_channels]
    dataset_meta = parse_pose_metainfo(dict(from_file=str(dataset_file)))
    save_checkpoint(
        {
            "meta": {"dataset_meta": dataset_meta, "mmpose_version": mmpose.__version__, "seed": seed},
            "state_dict": model.state_dict(),
        },
        str(out / "checkpoint.pth"),
    )
    np.savez(
        out / "outputs.npz",
        image=image.numpy(),
        logits_x=logits_x.numpy(),
        logits_y=logits_y.numpy(),
        preprocessor_diff=np.float64(preprocessor_diff),
    )
    backbone, head, gau = cfg.model.backbone, cfg.model.head, cfg.model.head.gau_cfg
    values = {
        "deepen_factor": backbone.deepen_factor,
        "widen_factor": backbone.widen_factor,
        "expand_ratio": backbone.expand_ratio,
        "channel_attention": backbone.channel_attention,
        "arch": backbone.arch,
        "out_indices": list(backbone.out_indices),
        "num_keypoints": head.out_channels,
        "in_channels": head.in_channels,
        "input_size": list(head.input_size),
        "in_featuremap_size": list(head.in_featuremap_size),
        "simcc_split_ratio": head.simcc_split_ratio,
        "final_layer_kernel_size": head.final_layer_kernel_size,
        "hidden_dims": gau.hidden_dims,
        "s": gau.s,
        "expansion_factor": gau.expansion_factor,
        "act_fn": gau.act_fn,
        "use_rel_bias": gau.use_rel_bias,
        "pos_enc": gau.pos_enc,
        "mean": list(pre.mean),
        "std": list(pre.std),
        "bn_eps": sorted({m.eps for m in model.modules() if isinstance(m, _BatchNorm)}),
        "bn_momentum": sorted({m.momentum for m in model.modules() if isinstance(m, _BatchNorm)}),
        "keypoint_names": [dataset_meta["keypoint_id2name"][i] for i in range(dataset_meta["num_keypoints"])],
        "state_dict_keys": len(model.state_dict()),
    }
    (out / "config.json").write_text(json.dumps(values, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("configs", nargs="+")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    register_all_modules()
    torch.set_num_threads(1)
    for config in args.configs:
        reference(config, args.out_dir / config, args.seed)


if __name__ == "__main__":
    main()
