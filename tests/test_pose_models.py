"""RTMPose pieces: shapes per preset, the GAU on two tokens, SimCC round trip, flip test (exact values), loss,
converter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from synloc_exp.models import StateDictMismatch, check_state_dict, load_mmpose_weights
from synloc_exp.models.convert_mmpose import (
    COCO17_KEYPOINTS,
    DROPPED_PREFIXES,
    HALPE26_KEYPOINTS,
    SYNLOC_FROM_COCO17,
    SYNLOC_FROM_HALPE26,
    convert_mmpose_state_dict,
    map_key,
)
from synloc_exp.models.cspnext import PRESETS
from synloc_exp.models.rtmcc import RTMCCBlock, RTMCCHead, ScaleNorm
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.models.simcc import KLDiscretLoss, SimCCCodec, flip_average, flip_back_x, simcc_sigma


@pytest.mark.parametrize("size", sorted(PRESETS))
def test_rtmpose_output_shapes_per_preset(size):
    net = RTMPose.from_preset(size, input_size=(64, 96)).eval()
    with torch.no_grad():
        x, y = net(torch.rand(2, 3, 96, 64) * 255)
    assert x.shape == (2, 2, 128) and y.shape == (2, 2, 192)


def test_rtmpose_x_head_layout_at_288x384():
    head = RTMCCHead(1280, num_keypoints=2, input_size=(288, 384), in_featuremap_size=(9, 12))
    shapes = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    assert shapes["final_layer.weight"] == (2, 1280, 7, 7)
    assert shapes["mlp.1.weight"] == (256, 108)
    assert shapes["gau.uv.weight"] == (2 * 512 + 128, 256)
    assert shapes["gau.o.weight"] == (256, 512)
    assert shapes["cls_x.weight"] == (576, 256) and shapes["cls_y.weight"] == (768, 256)
    x, y = head(torch.randn(1, 1280, 12, 9))
    assert x.shape == (1, 2, 576) and y.shape == (1, 2, 768)


def test_rtmpose_sides_that_are_multiples_of_16():
    net = RTMPose(input_size=(48, 64)).eval()
    assert net.head.in_featuremap_size == (2, 2)
    with torch.no_grad():
        x, y = net(torch.rand(1, 3, 64, 48) * 255)
    assert x.shape == (1, 2, 96) and y.shape == (1, 2, 128)


def test_rtmpose_on_the_stride_16_map_drops_the_last_stage():
    net = RTMPose(input_size=(64, 96), feature_stride=16).eval()
    assert net.backbone.layers == ["stem", "stage1", "stage2", "stage3"] and not hasattr(net.backbone, "stage4")
    assert net.head.in_featuremap_size == (4, 6) and net.head.final_layer.in_channels == 192
    with torch.no_grad():
        x, y = net(torch.rand(1, 3, 96, 64) * 255)
    assert x.shape == (1, 2, 128) and y.shape == (1, 2, 192)
    with pytest.raises(ValueError, match="feature_stride"):
        RTMPose(feature_stride=4)


def test_rtmpose_rejects_wrong_input_size():
    with pytest.raises(ValueError, match="multiples of 16"):
        RTMPose(input_size=(100, 128))
    net = RTMPose(input_size=(64, 96))
    with pytest.raises(ValueError, match="RGB crops"):
        net(torch.zeros(1, 3, 64, 64))


def test_scalenorm_is_scale_invariant():
    norm = ScaleNorm(16)
    x = torch.randn(3, 2, 16)
    torch.testing.assert_close(norm(x), norm(5 * x))
    torch.testing.assert_close(norm(x).norm(dim=-1), torch.full((3, 2), 4.0))  # sqrt(16)


def test_gau_on_two_tokens_matches_hand_computation():
    torch.manual_seed(0)
    gau = RTMCCBlock(dim=8, s=4, expansion_factor=2)
    x = torch.randn(3, 2, 8)
    u, v, kernel = gau.attention(x)
    assert kernel.shape == (3, 2, 2) and (kernel >= 0).all()
    # Explicit formula with the two tokens written out.
    base = torch.nn.functional.silu(gau.uv(gau.ln(x)))[..., 2 * gau.e :]
    q = base * gau.gamma[0] + gau.beta[0]
    k = base * gau.gamma[1] + gau.beta[1]
    expected = torch.stack(
        [torch.stack([torch.relu((q[:, i] * k[:, j]).sum(-1) / 2.0) ** 2 for j in range(2)], -1) for i in range(2)],
        -2,
    )
    torch.testing.assert_close(kernel, expected)
    out = gau(x)
    torch.testing.assert_close(out, x * gau.res_scale.scale + gau.o(u * (kernel @ v)))


def test_gau_mixes_the_two_tokens():
    torch.manual_seed(0)
    gau = RTMCCBlock(dim=8, s=4)
    x = torch.randn(1, 2, 8)
    y = x.clone()
    y[0, 1] += 1.0
    # Changing token 1 changes token 0's output: the 2x2 attention couples pelvis and ground point.
    assert not torch.allclose(gau(x)[0, 0], gau(y)[0, 0])


def test_sigma_per_input_size():
    assert simcc_sigma((192, 256)) == (4.9, 5.66)
    assert simcc_sigma((288, 384)) == (6.0, 6.93)
    sx, sy = simcc_sigma((96, 128))
    assert sx == pytest.approx(2.45) and sy == pytest.approx(2.83)


def test_simcc_round_trip_within_a_bin():
    codec = SimCCCodec((96, 128))
    torch.manual_seed(1)
    keypoints = torch.rand(50, 2, 2) * torch.tensor([95.0, 127.0])
    tx, ty, w = codec.encode(keypoints, torch.ones(50, 2))
    assert tx.shape == (50, 2, 192) and ty.shape == (50, 2, 256) and (w == 1).all()
    assert tx.max() == pytest.approx(1.0)
    decoded, scores = codec.decode(tx, ty)
    assert (decoded - keypoints).abs().max() <= 0.5 / codec.split + 1e-6
    assert (scores > 0).all()


def test_simcc_weights_invisible_and_far_outside():
    codec = SimCCCodec((96, 128))
    keypoints = torch.tensor([[[10.0, 10.0], [10.0, 10.0]], [[-40.0, 10.0], [95.0, 400.0]]])
    visible = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    tx, ty, w = codec.encode(keypoints, visible)
    assert w.tolist() == [[1.0, 0.0], [0.0, 0.0]]
    assert tx[0, 1].abs().sum() == 0 and ty[1, 0].abs().sum() == 0


def test_decode_score_is_min_of_axis_maxima():
    codec = SimCCCodec((32, 32))
    lx = torch.zeros(1, 1, 64)
    ly = torch.zeros(1, 1, 64)
    lx[0, 0, 10], ly[0, 0, 20] = 0.7, 0.4
    kp, score = codec.decode(lx, ly)
    assert kp.tolist() == [[[5.0, 10.0]]] and score.item() == pytest.approx(0.4)


def _log_gaussian_logits(centre: float, bins: int, sigma: float) -> torch.Tensor:
    # softmax(beta * logits) of these is a Gaussian around ``centre`` (no floor far from the peak).
    b = torch.arange(bins, dtype=torch.float32)
    return (1 - (b - centre) ** 2 / (2 * sigma**2)).reshape(1, 1, bins)


def test_expectation_decode_resolves_below_a_bin():
    # Peaks between bins 20 and 21 (x) and at 30.3 (y): argmax is off by up to half a bin, the expectation
    # under softmax(beta * logits) finds the centre of a symmetric peak.
    lx, ly = _log_gaussian_logits(20.5, 64, 6.0), _log_gaussian_logits(30.3, 64, 6.0)
    argmax = SimCCCodec((32, 32)).decode(lx, ly)[0]
    expected, score = SimCCCodec((32, 32), decode="expectation").decode(lx, ly)
    assert (argmax * 2).tolist() in ([[[20.0, 30.0]]], [[[21.0, 30.0]]])
    assert expected[0, 0, 0].item() * 2 == pytest.approx(20.5, abs=1e-3)
    assert expected[0, 0, 1].item() * 2 == pytest.approx(30.3, abs=0.02)
    assert score.item() == pytest.approx(min(lx.max(), ly.max()).item())


def test_expectation_decode_of_labels_pulls_towards_the_centre_by_a_fraction_of_a_pixel():
    # softmax(beta * label) keeps a floor of weight 1 on every bin (the peak has e^beta), so the mean of a label
    # sits slightly towards the middle of the axis: at 64x96 by at most a quarter pixel, at the edges.
    codec = SimCCCodec((64, 96), decode="expectation")
    keypoints = torch.tensor([[[4.0, 4.0], [32.0, 48.0], [60.0, 92.0]]])
    tx, ty, _ = codec.encode(keypoints, torch.ones(1, 3))
    error = codec.decode(tx, ty)[0] - keypoints
    assert error.abs().max() < 0.25
    assert (error[0, 0] > 0.05).all() and (error[0, 2] < -0.05).all()
    assert error[0, 1].abs().max() < 0.01


def test_codec_rejects_unknown_decode():
    with pytest.raises(ValueError, match="decode must be one of"):
        SimCCCodec((32, 32), decode="soft")
    with pytest.raises(ValueError, match="decode_beta must be positive"):
        SimCCCodec((32, 32), decode="expectation", decode_beta=0)


def test_kl_loss_is_zero_with_zero_gradient_at_target():
    codec = SimCCCodec((64, 96))
    tx, ty, w = codec.encode(torch.tensor([[[20.0, 30.0], [40.0, 80.0]]]), torch.ones(1, 2))
    px, py = tx.clone().requires_grad_(True), ty.clone().requires_grad_(True)
    loss = KLDiscretLoss()((px, py), (tx, ty), w)
    loss.backward()
    assert loss.item() == pytest.approx(0.0, abs=1e-6)
    assert px.grad.abs().max() < 1e-7 and py.grad.abs().max() < 1e-7
    shifted = KLDiscretLoss()((tx.roll(3, -1), ty), (tx, ty), w)
    assert shifted.item() > 1e-3


def test_kl_loss_ignores_zero_weight_keypoints():
    loss = KLDiscretLoss()
    pred = (torch.randn(2, 2, 16), torch.randn(2, 2, 16))
    target = (torch.rand(2, 2, 16), torch.rand(2, 2, 16))
    weight = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    changed = (pred[0].clone(), pred[1].clone())
    changed[0][:, 1] += 5.0
    torch.testing.assert_close(loss(pred, target, weight), loss(changed, target, weight))


def _peaked(bins: int, centre, sigma: float = 2.0) -> torch.Tensor:
    """(N, 1, bins) logits, a quadratic (Gaussian log-density) peaking at each ``centre`` bin."""
    b = torch.arange(bins, dtype=torch.float64)
    return (-((b - torch.as_tensor(centre, dtype=torch.float64)[:, None]) ** 2) / (2 * sigma**2))[:, None]


@pytest.mark.parametrize("split", [2.0, 1.5, 1.0])
def test_flip_back_x_reads_the_mirror_at_the_mirrored_pixel(split):
    """A keypoint at crop pixel x is at W - 1 - x in the mirrored crop (bin split * (W - 1 - x)); mapped back
    it must peak at bin split * x, by argmax and by the mean, edge pixels included."""
    width = 8
    bins = int(width * split)
    x = torch.tensor([0.0, 0.5, 2.0, 3.5, 6.0, 7.0])
    mirrored = _peaked(bins, split * (width - 1 - x))
    back = flip_back_x(mirrored, split, "exact")
    whole = split * x == (split * x).round()  # keypoints on a bin: the argmax is that bin, no tie
    if split == int(split):  # whole shifts: the mirror's distribution itself, moved
        assert back.argmax(-1)[whole, 0].tolist() == (split * x[whole]).tolist()
    codec = SimCCCodec((width, 4), simcc_split_ratio=split, decode="expectation", decode_beta=10.0)
    unmirrored = codec._expected_bin(_peaked(bins, split * x))
    # The last split - 1 bins are beyond the mirror; between bins (split 1.5) the logits are interpolated
    # linearly, which moves the mean by under 0.01 bins.
    interior = x <= width - 2
    atol = 1e-4 if split == int(split) else 1e-2
    np.testing.assert_allclose(codec._expected_bin(back)[interior, 0], unmirrored[interior, 0], atol=atol)


def test_mmpose_flip_mode_is_one_bin_to_the_right():
    """mmpose reverses the bins: bin Wb - 1 - b, which at split 2 is half an input pixel right of the keypoint."""
    width, split = 8, 2.0
    x = torch.tensor([1.0, 2.5, 4.0])
    mirrored = _peaked(int(width * split), split * (width - 1 - x))
    back = flip_back_x(mirrored, split, "mmpose")
    assert back.argmax(-1)[:, 0].tolist() == (split * x + split - 1).tolist()
    torch.testing.assert_close(back, mirrored.flip(-1))
    with pytest.raises(ValueError, match="flip_back_x"):
        flip_back_x(mirrored, split, "reversed")


@pytest.mark.parametrize("decode", ["argmax", "expectation"])
def test_exact_flip_average_decodes_the_keypoint_where_mmpose_is_off(decode):
    width, height, split = 16, 8, 2.0
    x, y = torch.tensor([3.0, 7.5, 10.25]), torch.tensor([2.0, 4.5, 5.0])
    logits = (_peaked(int(width * split), split * x), _peaked(int(height * split), split * y))
    mirrored = (_peaked(int(width * split), split * (width - 1 - x)), logits[1])
    codec = SimCCCodec((width, height), simcc_split_ratio=split, decode=decode)
    exact, _ = codec.decode(*flip_average(logits, mirrored, [0], split, "exact"))
    mmpose, _ = codec.decode(*flip_average(logits, mirrored, [0], split, "mmpose"))
    unflipped, _ = codec.decode(*logits)
    torch.testing.assert_close(exact, unflipped)
    if decode == "expectation":  # the average of two branches, one of them half a pixel right
        torch.testing.assert_close(mmpose[..., 0] - exact[..., 0], torch.full((3, 1), 0.25), atol=1e-4, rtol=0)


def test_flip_average_swaps_channels_by_flip_indices():
    lx, ly = torch.arange(2 * 4.0).view(1, 2, 4), torch.zeros(1, 2, 3)
    fx, fy = flip_average((torch.zeros(1, 2, 4), ly), (lx, ly), [1, 0])
    torch.testing.assert_close(fx[0, 0], lx[0, 1].flip(-1) / 2)


# ---- converter ------------------------------------------------------------------------------------------
def _mmpose_like_state_dict(net: RTMPose, source_keypoints: int = 17) -> dict[str, torch.Tensor]:
    """An mmpose-named RTMPose state dict: this model's names (identical to mmpose's) with random values and a
    final layer of ``source_keypoints`` rows."""
    state = {}
    for key, value in net.state_dict().items():
        if key.startswith("head.final_layer."):
            value = torch.randn((source_keypoints,) + tuple(value.shape[1:]))
        elif value.is_floating_point():
            value = torch.randn_like(value)
        state[key] = value.clone()
    return state


def _save(path: Path, state: dict[str, torch.Tensor], meta: dict | None = None, legacy: bool = False) -> Path:
    """An mmengine-style checkpoint (``meta``, ``state_dict`` with DDP's ``module.`` prefix)."""
    checkpoint = {"meta": meta or {}, "state_dict": {f"module.{k}": v for k, v in state.items()}}
    torch.save(checkpoint, path, _use_new_zipfile_serialization=not legacy)
    return path


@pytest.fixture(scope="module")
def tiny_t():
    """RTMPose-t at 192x256, the smallest published configuration."""
    return RTMPose.from_preset("t", input_size=(192, 256))


# Keys that appear in mmpose's RTMPose checkpoints (names from mmpose 1.3, shapes for RTMPose-t).
KNOWN_MMPOSE_KEYS = {
    "backbone.stem.0.conv.weight": (12, 3, 3, 3),
    "backbone.stage1.1.blocks.0.conv2.depthwise_conv.conv.weight": (24, 1, 5, 5),
    "backbone.stage1.1.attention.fc.bias": (48,),
    "backbone.stage4.1.conv2.conv.weight": (384, 768, 1, 1),
    "head.final_layer.weight": (17, 384, 7, 7),
    "head.mlp.0.g": (1,),
    "head.mlp.1.weight": (256, 48),
    "head.gau.uv.weight": (1152, 256),
    "head.gau.gamma": (2, 128),
    "head.gau.res_scale.scale": (256,),
    "head.gau.ln.g": (1,),
    "head.cls_x.weight": (384, 256),
    "head.cls_y.weight": (512, 256),
}


def test_converter_covers_every_key_and_selects_coco_rows(tiny_t):
    source = _mmpose_like_state_dict(tiny_t)
    for key, shape in KNOWN_MMPOSE_KEYS.items():
        assert tuple(source[key].shape) == shape, key
    source["data_preprocessor.mean"] = torch.zeros(3)
    converted, report = convert_mmpose_state_dict(source, tiny_t)
    assert report.dropped == ["data_preprocessor.mean"] and DROPPED_PREFIXES == ("data_preprocessor.",)
    assert set(converted) == set(tiny_t.state_dict()) and report.keypoint_sources == SYNLOC_FROM_COCO17
    assert sorted(report.keypoint_rows) == ["head.final_layer.bias", "head.final_layer.weight"]
    assert len(report.copied) + 2 == len(converted)
    w = source["head.final_layer.weight"]
    torch.testing.assert_close(converted["head.final_layer.weight"][0], (w[11] + w[12]) / 2)
    torch.testing.assert_close(converted["head.final_layer.weight"][1], (w[15] + w[16]) / 2)
    torch.testing.assert_close(converted["backbone.stem.0.conv.weight"], source["backbone.stem.0.conv.weight"])
    assert [COCO17_KEYPOINTS[i] for group in SYNLOC_FROM_COCO17 for i in group] == [
        "left_hip",
        "right_hip",
        "left_ankle",
        "right_ankle",
    ]


def test_halpe26_head_maps_to_the_mid_hip_and_the_feet_by_default(tiny_t):
    """The published RTMPose-X Body-7 384x288 checkpoint has a Halpe-26 head."""
    assert HALPE26_KEYPOINTS[:17] == COCO17_KEYPOINTS and len(HALPE26_KEYPOINTS) == 26
    assert [HALPE26_KEYPOINTS[i] for i in SYNLOC_FROM_HALPE26[0]] == ["hip"]
    assert [HALPE26_KEYPOINTS[i] for i in SYNLOC_FROM_HALPE26[1]] == [
        "left_big_toe",
        "right_big_toe",
        "left_heel",
        "right_heel",
    ]
    source = _mmpose_like_state_dict(tiny_t, source_keypoints=26)
    converted, report = convert_mmpose_state_dict(source, tiny_t)
    assert report.keypoint_sources == SYNLOC_FROM_HALPE26
    for key in ("head.final_layer.weight", "head.final_layer.bias"):
        rows = source[key]
        torch.testing.assert_close(converted[key][0], rows[19])
        torch.testing.assert_close(converted[key][1], (rows[20] + rows[21] + rows[24] + rows[25]) / 4)


def test_another_row_count_needs_keypoint_sources(tiny_t, tmp_path):
    path = _save(tmp_path / "wholebody.pth", _mmpose_like_state_dict(tiny_t, source_keypoints=21))
    with pytest.raises(ValueError, match=r"wholebody\.pth.* 21 keypoints.*keypoint_sources"):
        load_mmpose_weights(tiny_t, path)
    report = load_mmpose_weights(tiny_t, path, keypoint_sources=[(11, 12), (20,)])
    assert report.keypoint_sources == ((11, 12), (20,))
    with pytest.raises(ValueError, match="target keypoint 1 takes source rows \\[21\\]"):
        load_mmpose_weights(tiny_t, path, keypoint_sources=[(11, 12), (21,)])
    with pytest.raises(ValueError, match="keypoint_sources gives 3 keypoints, the model has 2"):
        load_mmpose_weights(tiny_t, path, keypoint_sources=[(0,), (1,), (2,)])


def test_all_coco_rows_kept_give_the_checkpoint_network_exactly(tmp_path):
    """``keypoint_sources=[(i,) for i in range(17)]``: a 17-keypoint model computes what the checkpoint does."""
    torch.manual_seed(0)
    net = RTMPose.from_preset("t", input_size=(192, 256), num_keypoints=17).eval()
    source = _mmpose_like_state_dict(net)
    path = _save(tmp_path / "coco17.pth", source)
    report = load_mmpose_weights(net, path, keypoint_sources=[(i,) for i in range(17)])
    assert report.dropped == [] and report.resized == []
    for key, value in net.state_dict().items():
        torch.testing.assert_close(value, source[key], rtol=0, atol=0)
    with pytest.raises(ValueError, match="keypoint_sources gives 2 keypoints, the model has 17"):
        load_mmpose_weights(net, path)


def test_missing_unexpected_and_misshaped_keys_are_named(tiny_t, tmp_path):
    source = _mmpose_like_state_dict(tiny_t)
    del source["backbone.stage2.1.attention.fc.bias"]
    source["backbone.stage2.1.extra.weight"] = torch.zeros(3)
    source["head.gau.gamma"] = torch.zeros(3, 128)
    path = _save(tmp_path / "broken.pth", source)
    before = {k: v.clone() for k, v in tiny_t.state_dict().items()}
    with pytest.raises(StateDictMismatch) as err:
        load_mmpose_weights(tiny_t, path)
    message = str(err.value)
    assert str(path) in message
    assert "1 model keys missing from the checkpoint: backbone.stage2.1.attention.fc.bias" in message
    assert "1 checkpoint keys the model does not have: backbone.stage2.1.extra.weight" in message
    assert "head.gau.gamma (model [2, 128], checkpoint [3, 128])" in message
    assert err.value.mismatched == {"head.gau.gamma": ((2, 128), (3, 128))}
    # Nothing was loaded.
    assert all(torch.equal(v, before[k]) for k, v in tiny_t.state_dict().items())


def test_only_the_documented_prefixes_are_dropped(tiny_t):
    source = _mmpose_like_state_dict(tiny_t)
    source["data_preprocessor.std"] = torch.ones(3)
    source["neck.conv.weight"] = torch.zeros(1)
    with pytest.raises(StateDictMismatch, match="checkpoint keys the model does not have: neck.conv.weight"):
        convert_mmpose_state_dict(source, tiny_t)
    assert map_key("module.backbone.stem.0.conv.weight") == "backbone.stem.0.conv.weight"
    assert map_key("data_preprocessor.mean") is None
    assert map_key("module.neck.conv.weight") == "neck.conv.weight"


def test_check_state_dict_names_up_to_ten_keys_per_kind():
    model = {f"k{i:02d}": torch.zeros(2) for i in range(12)}
    check_state_dict(model, dict(model), "ok.pth")
    with pytest.raises(StateDictMismatch, match=r"x\.pth: .*12 model keys missing.*k09, \.\.\. \(2 more\); see") as err:
        check_state_dict(model, {}, "x.pth", hint="; see")
    assert err.value.missing == sorted(model) and err.value.unexpected == [] and err.value.path == "x.pth"


def test_converter_resizes_to_another_input_size(tiny_t, tmp_path):
    path = _save(tmp_path / "rtmpose.pth", _mmpose_like_state_dict(tiny_t))
    net = RTMPose.from_preset("t", input_size=(96, 128))
    with pytest.raises(StateDictMismatch, match=r"trained at 192x256.*pass src_input_size=\(192, 256\)"):
        load_mmpose_weights(net, path)
    with pytest.raises(
        ValueError,
        match=r"not trained at src_input_size 288x384.*head.cls_x.weight has shape \[384, 256\], not 576 bins",
    ):
        load_mmpose_weights(net, path, src_input_size=(288, 384))
    report = load_mmpose_weights(net, path, src_input_size=(192, 256))
    assert sorted(report.resized) == ["head.cls_x.weight", "head.cls_y.weight", "head.mlp.1.weight"]
    with torch.no_grad():
        x, y = net(torch.rand(1, 3, 128, 96) * 255)
    assert x.shape == (1, 2, 192) and torch.isfinite(x).all() and torch.isfinite(y).all()


def test_converter_rejects_another_model_size(tiny_t):
    source = _mmpose_like_state_dict(RTMPose.from_preset("s", input_size=(192, 256)))
    with pytest.raises(StateDictMismatch, match="another shape.*another RTMPose size"):
        convert_mmpose_state_dict(source, tiny_t)


# ---- configs --------------------------------------------------------------------------------------------
POSE_CONFIGS = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "conf" / "pose").glob("*.yaml"))


@pytest.mark.parametrize("name", POSE_CONFIGS)
def test_pose_config_composes_and_instantiates(name, tmp_path):
    from hydra.utils import instantiate

    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.models import build_module

    cfg = compose(["task=train_pose", f"pose={name}"])
    module = build_module(cfg, "pose")
    w, h = cfg.pose.input_size
    assert module.net.input_size == (w, h) and module.codec.bins == (2 * w, 2 * h)
    data = instantiate(cfg.pose.data, root=str(tmp_path), cache_dir=str(tmp_path), _convert_="all")
    assert data.settings.input_size == (w, h) and data.augment is not None
    assert cfg.pose.trainer.max_epochs >= 1


def test_paper_pose_preset_is_rtmpose_x_at_288x384():
    from synloc_exp.orchestration.config import compose

    cfg = compose(["task=train_pose", "pose=rtmpose_x"])
    assert list(cfg.pose.input_size) == [288, 384]
    assert (cfg.pose.net.deepen_factor, cfg.pose.net.widen_factor) == (1.33, 1.25)
    assert cfg.pose.module.optimizer.lr == 1e-4 and cfg.pose.module.scheduler.min_lr == 5e-6


class _NotAllowed:
    """A pickled object of a class the safe loader must refuse."""


# What parse_pose_metainfo puts into an mmengine checkpoint's meta.dataset_meta (numpy arrays, numpy scalars).
DATASET_META = {
    "dataset_name": "coco",
    "num_keypoints": 17,
    "flip_indices": [0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15],
    "keypoint_colors": np.zeros((17, 3), dtype=np.uint8),
    "skeleton_link_colors": np.zeros((19, 3), dtype=np.uint8),
    "sigmas": np.linspace(0.025, 0.1, 17).astype(np.float32),
    "joint_weights": np.ones(17, dtype=np.float32),
    "n": np.int64(17),
    "area": np.float64(0.5),
}


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
def test_a_checkpoint_as_mmengine_saves_it_loads_with_the_safe_loader(tiny_t, tmp_path, legacy):
    """mmengine's Runner writes numpy arrays into ``meta.dataset_meta``: they load without trusted=True, from the
    zip format (``save_checkpoint``) and from the legacy one (mmpose's ``publish_model``)."""
    state = _mmpose_like_state_dict(tiny_t)
    path = _save(tmp_path / "rtmpose.pth", state, meta={"dataset_meta": DATASET_META}, legacy=legacy)
    if not legacy:
        assert torch.serialization.get_unsafe_globals_in_checkpoint(path), "the file needs numpy globals"
    report = load_mmpose_weights(tiny_t, path)
    assert report.dropped == []
    torch.testing.assert_close(tiny_t.state_dict()["head.gau.uv.weight"], state["head.gau.uv.weight"])


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
def test_the_safe_loader_refuses_any_other_global_unless_trusted(tiny_t, tmp_path, legacy):
    state = _mmpose_like_state_dict(tiny_t)
    meta = {"dataset_meta": DATASET_META, "hook": _NotAllowed()}
    path = _save(tmp_path / "refused.pth", state, meta=meta, legacy=legacy)
    with pytest.raises(ValueError, match=r"refused\.pth.*_NotAllowed.*trusted=True"):
        load_mmpose_weights(tiny_t, path)
    report = load_mmpose_weights(tiny_t, path, trusted=True)
    assert report.dropped == []


def test_a_missing_or_weightless_checkpoint_is_named(tiny_t, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        load_mmpose_weights(tiny_t, tmp_path / "nowhere.pth")
    torch.save({"meta": {"epoch": 3}}, tmp_path / "meta_only.pth")
    with pytest.raises(ValueError, match="meta_only.pth: checkpoint: expected a dict of tensors"):
        load_mmpose_weights(tiny_t, tmp_path / "meta_only.pth")
