"""RTMDet against mmdet 3.3.0's own code (``make test-upstream``): every size built from mmdet's config with random
weights and randomized BatchNorm statistics, saved as mmengine's Runner saves a checkpoint, and run on one image
(``tools/upstream/rtmdet_reference.py``). The project's RTMDet of the same preset, filled by ``load_mmdet_weights``,
gives mmdet's class logits and decoded boxes on the same RGB pixels (mmdet is fed them as BGR, normalized as its
data preprocessor does): to 1e-4 relative in float32 (max |ours - mmdet| / max |mmdet|), and to rounding in
float64. Its parameter count and preset settings are mmdet's config's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from synloc_exp.models import RTMDet, load_mmdet_weights
from synloc_exp.models.rtmdet import PIXEL_MEAN, PIXEL_STD, PRESETS, STEM_KEY
from upstream_env import relative_error, requires_upstream, run_upstream

pytestmark = [pytest.mark.upstream, requires_upstream]

SIZES = ("tiny", "s", "m", "l", "x")
TOLERANCE = 1e-4  # float32
TOLERANCE_F64 = 1e-10


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("rtmdet_reference")
    run_upstream("rtmdet_reference.py", str(out), *SIZES)
    yield out
    for checkpoint in out.glob("*.pth"):  # 0.75 GB for the five sizes
        checkpoint.unlink()


def image_tensor(reference) -> torch.Tensor:
    return torch.from_numpy(np.load(reference / "image.npy")).permute(2, 0, 1)[None].float()


@pytest.mark.parametrize("size", SIZES)
def test_preset_is_mmdets_config(reference, size):
    settings = json.loads((reference / f"{size}.json").read_text())
    assert {k: settings[k] for k in PRESETS[size]} == PRESETS[size]
    assert settings["stacked_convs"] == 2 and settings["num_classes"] == 80
    assert settings["prior_offset"] == 0 and settings["strides"] == list(RTMDet.strides)
    # mmdet normalizes BGR input with these numbers; the project RGB input with the same ones reversed.
    assert settings["mean"][::-1] == list(PIXEL_MEAN) and settings["std"][::-1] == list(PIXEL_STD)
    net = RTMDet.from_preset(size, num_classes=80)
    assert net.num_parameters() == settings["num_parameters"]
    assert net.backbone.out_channels == settings["neck_in_channels"]


@pytest.mark.parametrize("size", SIZES)
def test_loaded_rtmdet_reproduces_mmdet(reference, size):
    expected = dict(np.load(reference / f"{size}.npz"))
    image = image_tensor(reference)
    net = RTMDet.from_preset(size, num_classes=80).eval()
    load_mmdet_weights(net, reference / f"{size}.pth", class_rows=None)
    with torch.no_grad():
        out = net(image)
    assert torch.equal(out.points, torch.from_numpy(expected["priors"]))
    errors = relative_error(out.cls_logits[0], expected["cls_logits"]), relative_error(out.boxes[0], expected["boxes"])
    print(f"RTMDet-{size}: max relative error class logits {errors[0]:.2e}, boxes {errors[1]:.2e}")
    assert max(errors) <= TOLERANCE
    distances = torch.cat([out.points - out.boxes[0, :, :2], out.boxes[0, :, 2:] - out.points], -1)
    assert relative_error(distances, expected["distances"]) <= TOLERANCE

    with torch.no_grad():
        out = net.double()(image.double())
    assert relative_error(out.cls_logits[0], expected["cls_logits_f64"]) <= TOLERANCE_F64
    assert relative_error(out.boxes[0], expected["boxes_f64"]) <= TOLERANCE_F64

    person = RTMDet.from_preset(size).eval()  # the default: COCO's person row only
    load_mmdet_weights(person, reference / f"{size}.pth")
    with torch.no_grad():
        out = person(image)
    assert out.cls_logits.shape[-1] == 1
    assert relative_error(out.cls_logits[0, :, 0], expected["cls_logits"][:, 0]) <= TOLERANCE
    assert relative_error(out.boxes[0], expected["boxes"]) <= TOLERANCE


def test_the_comparison_sees_the_channel_order(reference):
    """Without the stem's BGR -> RGB permutation the logits are far from mmdet's: the check above is not blind."""
    net = RTMDet.from_preset("tiny", num_classes=80).eval()
    load_mmdet_weights(net, reference / "tiny.pth", class_rows=None)
    stem = net.state_dict()[STEM_KEY]
    stem.copy_(stem[:, [2, 1, 0]].clone())
    with torch.no_grad():
        out = net(image_tensor(reference))
    assert relative_error(out.cls_logits[0], np.load(reference / "tiny.npz")["cls_logits"]) > 1e-2
