"""The project's RTMPose against mmpose 1.3.2's own, on the configs mmpose ships (``make test-upstream``).

``tools/upstream/rtmpose_reference.py`` builds each config in the side venv with random weights and randomized
BatchNorm statistics, saves the checkpoint with mmengine's ``save_checkpoint`` (numpy arrays in ``meta``) and
runs mmpose's backbone + head on a random RGB image. Here the checkpoint goes through the public loader into
``RTMPose.from_preset`` and must give the same SimCC logits.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from synloc_exp.models import RTMPose, load_mmpose_weights
from synloc_exp.models.checkpoint_io import read_checkpoint
from synloc_exp.models.convert_mmpose import HALPE26_KEYPOINTS, SYNLOC_FROM_HALPE26
from synloc_exp.models.cspnext import BN_EPS, BN_MOMENTUM
from synloc_exp.models.rtmpose import MEAN_RGB, STD_RGB
from upstream_env import relative_error, requires_upstream, run_upstream

pytestmark = [pytest.mark.upstream, requires_upstream]

# preset -> mmpose config (body8: COCO-17 heads at 256x192; the X model's only body8 config is Halpe-26).
CONFIGS = {
    "t": "rtmpose-t_8xb256-420e_body8-256x192",
    "s": "rtmpose-s_8xb256-420e_body8-256x192",
    "m": "rtmpose-m_8xb256-420e_body8-256x192",
    "l": "rtmpose-l_8xb256-420e_body8-256x192",
    "x": "rtmpose-x_8xb256-700e_body8-halpe26-384x288",
}
MAX_RELATIVE_ERROR = 1e-4


@pytest.fixture(scope="module")
def references(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rtmpose_upstream")
    run_upstream("rtmpose_reference.py", str(out), *CONFIGS.values())
    return out


def _reference(references: Path, size: str) -> tuple[dict, dict[str, np.ndarray], Path]:
    folder = references / CONFIGS[size]
    config = json.loads((folder / "config.json").read_text())
    return config, dict(np.load(folder / "outputs.npz")), folder / "checkpoint.pth"


def _loaded(size: str, config: dict, checkpoint: Path) -> RTMPose:
    k = config["num_keypoints"]
    net = RTMPose.from_preset(size, input_size=tuple(config["input_size"]), num_keypoints=k).eval()
    load_mmpose_weights(net, checkpoint, keypoint_sources=[(i,) for i in range(k)])
    return net


@pytest.mark.parametrize("size", sorted(CONFIGS))
def test_preset_defaults_are_the_mmpose_config(references, size):
    config, _, _ = _reference(references, size)
    net = RTMPose.from_preset(size, input_size=tuple(config["input_size"]), num_keypoints=config["num_keypoints"])
    ours = net.config
    for key in ("deepen_factor", "widen_factor", "expand_ratio", "channel_attention", "hidden_dims", "s"):
        assert ours[key] == config[key], key
    assert ours["expansion_factor"] == config["expansion_factor"]
    assert ours["simcc_split_ratio"] == config["simcc_split_ratio"]
    assert (config["arch"], config["out_indices"]) == ("P5", [4]) and ours["feature_stride"] == 32
    assert net.head.final_layer.kernel_size == (config["final_layer_kernel_size"],) * 2
    assert net.head.final_layer.in_channels == config["in_channels"]
    assert list(net.head.in_featuremap_size) == config["in_featuremap_size"]
    assert (config["act_fn"], config["use_rel_bias"], config["pos_enc"]) == ("SiLU", False, False)
    assert (config["bn_eps"], config["bn_momentum"]) == ([BN_EPS], [BN_MOMENTUM])
    assert (config["mean"], config["std"]) == (list(MEAN_RGB), list(STD_RGB))
    assert len(net.state_dict()) == config["state_dict_keys"]


@pytest.mark.parametrize("size", sorted(CONFIGS))
def test_loaded_network_reproduces_mmpose_simcc_logits(references, size):
    config, outputs, checkpoint = _reference(references, size)
    assert outputs["preprocessor_diff"] == 0.0, "hand normalisation differs from mmpose's preprocessor"
    net = _loaded(size, config, checkpoint)
    with torch.no_grad():
        logits_x, logits_y = net(torch.from_numpy(outputs["image"]))
    error_x = relative_error(logits_x, outputs["logits_x"])
    error_y = relative_error(logits_y, outputs["logits_y"])
    print(f"RTMPose-{size} {CONFIGS[size]}: max relative error x {error_x:.2e}, y {error_y:.2e}")
    assert error_x <= MAX_RELATIVE_ERROR and error_y <= MAX_RELATIVE_ERROR


def test_the_comparison_would_catch_another_batchnorm_eps(references):
    """The randomized statistics make every BatchNorm's eps matter: mmyolo's 1e-3 would be far off."""
    config, outputs, checkpoint = _reference(references, "t")
    net = _loaded("t", config, checkpoint)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.eps = 1e-3
    with torch.no_grad():
        logits_x, _ = net(torch.from_numpy(outputs["image"]))
    assert relative_error(logits_x, outputs["logits_x"]) > 100 * MAX_RELATIVE_ERROR


def test_published_x_halpe26_checkpoint_loads_into_the_two_keypoint_model(references):
    """The default map of a Halpe-26 head, on a checkpoint as mmengine writes it."""
    config, _, checkpoint = _reference(references, "x")
    assert tuple(config["keypoint_names"]) == HALPE26_KEYPOINTS
    net = RTMPose.from_preset("x", input_size=(288, 384))
    report = load_mmpose_weights(net, checkpoint)
    assert report.keypoint_sources == SYNLOC_FROM_HALPE26 and report.dropped == []
    rows = read_checkpoint(checkpoint)["state_dict"]["head.final_layer.weight"]
    torch.testing.assert_close(net.head.final_layer.weight[0], rows[19])
    torch.testing.assert_close(net.head.final_layer.weight[1], rows[[20, 21, 24, 25]].mean(0))
