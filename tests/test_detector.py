"""Detector: network shapes per preset, loading mmdet checkpoints (key map, BGR stem, class rows, errors), the
assigner and losses on hand-made cases, the visible-fraction rule, the crop cache, augmentations, decoding
and batched inference."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from synloc_exp.boxes import fit_scale, letterbox
from synloc_exp.inference.detector import detect
from synloc_exp.models.cspnext import CSPNeXt
from synloc_exp.models.detection import postprocess
from synloc_exp.models.rtmdet import (
    MMDET_KEY_MAP,
    PRESETS,
    STEM_KEY,
    DetectorOutput,
    RTMDet,
    load_mmdet_weights,
    map_mmdet_key,
)
from synloc_exp.training.detector.assigner import TaskAlignedAssigner
from synloc_exp.training.detector.data import DetectorDataModule
from synloc_exp.training.detector.loss import DetectionLoss, box_iou_loss, quality_focal_loss, varifocal_loss
from synloc_exp.training.detector.window_cache import (
    WindowCacheSettings,
    build_window_cache,
    clip_to_window,
    frame_windows,
    strided_frames,
)
from synloc_exp.training.detector.windows import WindowDataset, collate

GRASS = (40, 140, 50)
PERSON = (230, 30, 30)


def make_fake_dataset(
    root: Path, frames: dict[str, int], width: int = 480, height: int = 270, people: int = 10, seed: int = 0
) -> Path:
    """A tiny SynLoc-layout dataset: red rectangles ("people") on green frames, boxes exact."""
    from synloc_exp.data import write_annotations

    rng = np.random.default_rng(seed)
    camera = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 10.0]]
    poly = [0.0, 1.0] + [0.0] * 7
    for split, count in frames.items():
        (root / split).mkdir(parents=True, exist_ok=True)
        images, annotations = [], []
        for i in range(count):
            image = np.empty((height, width, 3), np.uint8)
            image[:] = GRASS
            image_id = len(images) + 1
            for _ in range(people):
                h = float(rng.uniform(0.1, 0.3) * height)
                w = h * float(rng.uniform(0.35, 0.5))
                x, y = float(rng.uniform(0, width - w)), float(rng.uniform(0, height - h))
                cv2.rectangle(image, (round(x), round(y)), (round(x + w) - 1, round(y + h) - 1), PERSON, -1)
                annotations.append(
                    {
                        "id": len(annotations) + 1,
                        "image_id": image_id,
                        "category_id": 1,
                        "bbox": [round(x), round(y), round(x + w) - round(x), round(y + h) - round(y)],
                        "keypoints": [x + w / 2, y + h / 2, 2, x + w / 2, y + h, 2],
                        "position_on_pitch": [0.0, 0.0],
                    }
                )
            name = f"{i:06d}.jpg"
            cv2.imwrite(str(root / split / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            images.append(
                {
                    "id": image_id,
                    "file_name": name,
                    "width": width,
                    "height": height,
                    "camera_matrix": camera,
                    "dist_poly": poly,
                    "undist_poly": poly,
                }
            )
        write_annotations(root / "annotations" / f"{split}.json", {"images": images, "annotations": annotations})
    return root


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake"), {"train": 3, "val": 2, "test": 2})


# --- network -------------------------------------------------------------------------------------------

# mmdet's parameter counts of its RTMDet configs (80 classes), as tools/upstream/rtmdet_reference.py prints them
# (mmdet 3.3.0); tests/test_upstream_rtmdet.py checks every size against mmdet itself.
MMDET_PARAMETERS = {"tiny": 4_896_168, "s": 8_886_924, "m": 24_709_188, "l": 52_315_804, "x": 94_855_572}


@pytest.mark.parametrize("size", sorted(PRESETS))
def test_preset_shapes(size):
    torch.manual_seed(0)
    net = RTMDet.from_preset(size)
    out = net(torch.zeros(2, 3, 64, 96, dtype=torch.uint8))
    anchors = sum(math.ceil(64 / s) * math.ceil(96 / s) for s in (8, 16, 32))
    assert out.cls_logits.shape == (2, anchors, 1)
    assert out.boxes.shape == (2, anchors, 4)
    assert out.points.shape == (anchors, 2) and out.strides.shape == (anchors,)
    assert torch.isfinite(out.boxes).all()
    if PRESETS[size]["exp_on_reg"]:  # exp keeps the edge distances positive: boxes contain their anchor point
        assert (out.boxes[..., :2] <= out.points).all() and (out.boxes[..., 2:] >= out.points).all()


@pytest.mark.parametrize("size", ["tiny", "s", "m"])
def test_preset_parameters_are_mmdets(size):
    assert RTMDet.from_preset(size, num_classes=80).num_parameters() == MMDET_PARAMETERS[size]


def test_anchor_points_are_mmdets_priors():
    """Level by level, row-major, at ``(j * stride, i * stride)`` (mmdet's MlvlPointGenerator, offset 0)."""
    points, strides = RTMDet(0.167, 0.125).anchor_points(64, 96, torch.device("cpu"))
    assert points[:3].tolist() == [[0, 0], [8, 0], [16, 0]] and points[12].tolist() == [0, 8]
    assert points[8 * 12].tolist() == [0, 0] and points[8 * 12 + 1].tolist() == [16, 0]
    assert points[-1].tolist() == [64, 32] and strides.unique().tolist() == [8, 16, 32]


def test_bad_input_size_is_rejected():
    with pytest.raises(ValueError, match="multiples of 32"):
        RTMDet(0.167, 0.125)(torch.zeros(1, 3, 50, 64))


def randomized(net: RTMDet, seed: int = 0) -> RTMDet:
    """``net`` in eval mode with a random BatchNorm affine and the running statistics of a random batch, so that
    every tensor differs from its init and the outputs depend on the input."""
    generator = torch.Generator().manual_seed(seed)
    norms = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: one batch gives that batch's statistics
        m.weight.data.uniform_(0.5, 1.5, generator=generator)
        m.bias.data.uniform_(-0.2, 0.2, generator=generator)
    with torch.no_grad():
        net.train()(torch.randint(0, 256, (2, 3, 64, 96), generator=generator).float())
    for m in norms:
        m.momentum = 0.1
    return net.eval()


def to_mmdet_key(key: str) -> str:
    for prefix, ours in MMDET_KEY_MAP:
        if key.startswith(ours):
            return prefix + key[len(ours) :]
    raise AssertionError(key)


def save_as_mmdet(path: Path, net: RTMDet, drop: tuple[str, ...] = (), **extra: torch.Tensor) -> Path:
    """``net`` as mmdet publishes an RTMDet: mmdet's key names, a stem for BGR input, numpy arrays in meta."""
    state = {to_mmdet_key(k): v[:, [2, 1, 0]] if k == STEM_KEY else v for k, v in net.state_dict().items()}
    state = {k: v for k, v in state.items() if k not in drop} | extra
    meta = {"dataset_meta": {"classes": ("person",) * 80, "palette": np.zeros((80, 3), np.uint8)}, "seed": np.int64(0)}
    torch.save({"meta": meta, "state_dict": state}, path)
    return path


@pytest.fixture(scope="module")
def coco_net() -> RTMDet:
    return randomized(RTMDet(0.167, 0.125, num_classes=80))


def test_mmdet_key_map():
    assert map_mmdet_key("bbox_head.rtm_cls.0.weight") == "head.cls_preds.0.weight"
    assert map_mmdet_key("bbox_head.rtm_reg.2.bias") == "head.reg_preds.2.bias"
    assert map_mmdet_key("bbox_head.cls_convs.1.0.bn.running_var") == "head.cls_convs.1.0.bn.running_var"
    assert map_mmdet_key("module.backbone.stem.0.conv.weight") == "backbone.stem.0.conv.weight"
    assert map_mmdet_key("neck.out_convs.0.conv.weight") == "neck.out_convs.0.conv.weight"
    assert map_mmdet_key("data_preprocessor.mean") is None
    assert map_mmdet_key("ema.steps") == "ema.steps"  # unknown: kept, so that it is reported as unexpected


def test_load_mmdet_weights_all_classes(tmp_path, coco_net):
    path = save_as_mmdet(tmp_path / "rtmdet.pth", coco_net, **{"data_preprocessor.mean": torch.zeros(3, 1, 1)})
    net = RTMDet(0.167, 0.125, num_classes=80)
    origin = load_mmdet_weights(net, path, class_rows=None)
    assert origin["head.cls_preds.0.weight"] == "bbox_head.rtm_cls.0.weight" and "data_preprocessor.mean" not in origin
    for key, value in coco_net.state_dict().items():
        assert torch.equal(net.state_dict()[key], value), key


def test_bgr_stem_permutation_is_exact(tmp_path, coco_net):
    """The loaded network on RGB pixels computes what the checkpoint's network computes on BGR ones (in float64,
    where rounding does not hide a difference)."""
    path = save_as_mmdet(tmp_path / "rtmdet.pth", coco_net)
    rgb_net = RTMDet(0.167, 0.125, num_classes=80)
    load_mmdet_weights(rgb_net, path, class_rows=None)
    bgr_net = RTMDet(0.167, 0.125, num_classes=80)
    state = torch.load(path, weights_only=False)["state_dict"]
    bgr_net.load_state_dict({map_mmdet_key(k): v for k, v in state.items()})
    bgr_net.pixel_mean, bgr_net.pixel_std = bgr_net.pixel_mean.flip(1), bgr_net.pixel_std.flip(1)
    rgb_net, bgr_net = rgb_net.double().eval(), bgr_net.double().eval()
    image = torch.randint(0, 256, (1, 3, 64, 96), generator=torch.Generator().manual_seed(0)).double()
    with torch.no_grad():
        ours, theirs, swapped = rgb_net(image), bgr_net(image.flip(1)), bgr_net(image)
    torch.testing.assert_close(ours.cls_logits, theirs.cls_logits, rtol=0, atol=1e-9)
    torch.testing.assert_close(ours.boxes, theirs.boxes, rtol=0, atol=1e-9)
    assert (swapped.cls_logits - theirs.cls_logits).abs().max() > 1.0  # the channel order does matter


def test_load_mmdet_weights_keeps_the_person_row(tmp_path, coco_net):
    path = save_as_mmdet(tmp_path / "rtmdet.pth", coco_net)
    person = RTMDet(0.167, 0.125)
    load_mmdet_weights(person, path)
    for i in range(3):
        head = coco_net.head.cls_preds[i]
        assert torch.equal(person.head.cls_preds[i].weight, head.weight[:1])
        assert torch.equal(person.head.cls_preds[i].bias, head.bias[:1])
    two = RTMDet(0.167, 0.125, num_classes=2)
    load_mmdet_weights(two, path, class_rows=(2, 0))
    assert torch.equal(two.head.cls_preds[1].bias, coco_net.head.cls_preds[1].bias[[2, 0]])
    with pytest.raises(ValueError, match=r"bbox_head\.rtm_cls\.0\.weight: class_rows \[80\]"):
        load_mmdet_weights(person, path, class_rows=(80,))
    with pytest.raises(ValueError, match=r"head\.cls_preds\.0\.weight \(model \[1, 32, 1, 1\], checkpoint \[80, 32"):
        load_mmdet_weights(person, path, class_rows=None)


def test_load_mmdet_weights_names_what_does_not_fit(tmp_path, coco_net):
    net = RTMDet(0.167, 0.125)
    missing = save_as_mmdet(tmp_path / "missing.pth", coco_net, drop=("bbox_head.rtm_reg.1.bias",))
    with pytest.raises(ValueError, match=r"missing\.pth.*1 model keys missing.*head\.reg_preds\.1\.bias"):
        load_mmdet_weights(net, missing)
    extra = save_as_mmdet(tmp_path / "extra.pth", coco_net, **{"bbox_head.rtm_obj.0.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"1 checkpoint keys the model does not have: head\.rtm_obj\.0\.weight"):
        load_mmdet_weights(net, extra)
    wider = save_as_mmdet(tmp_path / "wider.pth", RTMDet(0.167, 0.25, num_classes=80))
    shapes = r"keys of another shape: backbone\.stage1\.0\.bn\.bias \(model \[16\], checkpoint \[32\]\)"
    with pytest.raises(ValueError, match=rf"wider\.pth.*{shapes}"):
        load_mmdet_weights(net, wider)
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        load_mmdet_weights(net, tmp_path / "absent.pth")


def test_backbone_weights_roundtrip_and_mismatches(tmp_path):
    source = randomized(RTMDet(0.167, 0.125))
    path = tmp_path / "backbone.pth"
    torch.save({"state_dict": {f"backbone.{k}": v for k, v in source.backbone.state_dict().items()}}, path)
    loaded = RTMDet(0.167, 0.125, backbone_weights=path)
    for (name, a), b in zip(source.backbone.state_dict().items(), loaded.backbone.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        RTMDet(0.167, 0.125, backbone_weights=tmp_path / "missing.pth")
    wider = tmp_path / "wider.pth"
    torch.save(CSPNeXt(deepen_factor=0.167, widen_factor=0.25).state_dict(), wider)
    shapes = r"keys of another shape: stage1\.0\.bn\.bias \(model \[16\], checkpoint \[32\]\)"
    with pytest.raises(ValueError, match=rf"wider\.pth.*{shapes}"):
        RTMDet(0.167, 0.125, backbone_weights=wider)
    deeper = tmp_path / "deeper.pth"
    torch.save(CSPNeXt(deepen_factor=0.33, widen_factor=0.125).state_dict(), deeper)
    with pytest.raises(ValueError, match=r"deeper\.pth.*checkpoint keys the model does not have: stage2\.1\.blocks\.1"):
        RTMDet(0.167, 0.125, backbone_weights=deeper)


def test_backbone_of_an_mmdet_detector_is_read_as_bgr(tmp_path, coco_net):
    path = save_as_mmdet(tmp_path / "rtmdet.pth", coco_net)
    net = RTMDet(0.167, 0.125, backbone_weights=path)
    for key, value in coco_net.backbone.state_dict().items():
        assert torch.equal(net.backbone.state_dict()[key], value), key


# --- assigner and losses ---------------------------------------------------------------------------------


def grid_points(size: int = 64, stride: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    c = torch.arange(size // stride, dtype=torch.float32) * stride + stride / 2
    ys, xs = torch.meshgrid(c, c, indexing="ij")
    points = torch.stack([xs, ys], -1).reshape(-1, 2)
    return points, torch.full((len(points),), float(stride))


def test_assigner_hand_made():
    points, strides = grid_points()
    num = len(points)
    gt = torch.tensor([[[8.0, 8.0, 32.0, 40.0], [40.0, 40.0, 56.0, 56.0], [0.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    labels = torch.zeros(1, 3, dtype=torch.long)
    # Every anchor predicts the first box exactly, with score 0.5; the second box gets only IoU-zero preds.
    pred = gt[:, :1].expand(1, num, 4).clone()
    scores = torch.full((1, num, 1), 0.5)
    result = TaskAlignedAssigner(topk=4, center_radius=0.0)(scores, pred, points, strides, gt, labels, mask)
    fg, idx = result.fg_mask[0], result.gt_index[0]
    inside_first = (points[:, 0] > 8) & (points[:, 0] < 32) & (points[:, 1] > 8) & (points[:, 1] < 40)
    assert int((fg & (idx == 0)).sum()) == 4 and bool(inside_first[fg & (idx == 0)].all())
    # The second box still gets positives inside it (the in-box tie-break), the padded one none.
    inside_second = (points[:, 0] > 40) & (points[:, 0] < 56) & (points[:, 1] > 40) & (points[:, 1] < 56)
    assert bool(inside_second[fg & (idx == 1)].all()) and int((fg & (idx == 1)).sum()) >= 1
    assert not bool((fg & (idx == 2)).any())
    # Perfect predictions get quality IoU = 1; zero-IoU ones quality 0.
    assert torch.allclose(result.target_scores[0, fg & (idx == 0), 0], torch.ones(4))
    assert torch.all(result.target_scores[0, fg & (idx == 1), 0] == 0)
    assert torch.equal(result.target_boxes[0, fg & (idx == 0)], gt[0, :1].expand(4, 4))
    assert torch.all(result.target_scores[0, ~fg] == 0)


def test_assigner_resolves_shared_anchors_and_tiny_boxes():
    points, strides = grid_points()
    labels = torch.zeros(1, 2, dtype=torch.long)
    mask = torch.ones(1, 2, dtype=torch.bool)
    scores = torch.full((1, len(points), 1), 0.3)
    # Nested boxes, every anchor predicting the inner one: with top-k over all anchors, anchors that are
    # candidates of both go to the inner box (IoU 1 > 0.25), the others to the outer box.
    gt = torch.tensor([[[0.0, 0.0, 64.0, 64.0], [16.0, 16.0, 48.0, 48.0]]])
    pred = gt[:, 1:2].expand(1, len(points), 4).clone()
    result = TaskAlignedAssigner(topk=len(points))(scores, pred, points, strides, gt, labels, mask)
    inner = ((points > 16) & (points < 48)).all(1)
    assert bool(result.fg_mask.all())
    assert bool((result.gt_index[0, inner] == 1).all()) and bool((result.gt_index[0, ~inner] == 0).all())
    # A 2x2 px box between anchor centres gets positives through the centre radius, nearest first.
    tiny = torch.tensor([[[9.0, 9.0, 11.0, 11.0]]])
    pred = torch.cat([points - 2, points + 2], -1)[None]
    result = TaskAlignedAssigner(topk=3)(scores, pred, points, strides, tiny, labels[:, :1], mask[:, :1])
    assert int(result.fg_mask.sum()) == 3
    chosen = points[result.fg_mask[0]]
    assert bool(((chosen - 10).abs() < 20).all())


def test_assigner_without_boxes():
    points, strides = grid_points()
    result = TaskAlignedAssigner()(
        torch.rand(2, len(points), 1),
        torch.rand(2, len(points), 4),
        points,
        strides,
        torch.zeros(2, 0, 4),
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(2, 0, dtype=torch.bool),
    )
    assert not bool(result.fg_mask.any()) and float(result.target_scores.sum()) == 0


@pytest.mark.parametrize("kind", ["giou", "ciou", "diou"])
def test_box_loss_perfect_and_shifted(kind):
    target = torch.tensor([[10.0, 20.0, 50.0, 100.0]])
    assert float(box_iou_loss(target.clone(), target, kind)) < 1e-6
    shifted = box_iou_loss(target + torch.tensor([5.0, 0.0, 5.0, 0.0]), target, kind)
    far = box_iou_loss(target + torch.tensor([30.0, 0.0, 30.0, 0.0]), target, kind)
    assert 0 < float(shifted) < float(far)


def test_classification_losses():
    q = torch.tensor([0.0, 0.3, 0.9])
    logits_exact = torch.logit(q.clamp(1e-4, 1 - 1e-4))
    assert float(quality_focal_loss(logits_exact, q).sum()) < 1e-6
    assert float(quality_focal_loss(torch.zeros(3), q).sum()) > 0.01
    vfl = varifocal_loss(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.8]))
    assert 0 < float(vfl[0]) < float(vfl[1])  # negatives are down-weighted by alpha * p^gamma


def perfect_output(gt: torch.Tensor, points: torch.Tensor, strides: torch.Tensor) -> DetectorOutput:
    """Dense output where every anchor inside the box predicts it exactly and confidently."""
    num = len(points)
    inside = (points[:, 0] > gt[0]) & (points[:, 0] < gt[2]) & (points[:, 1] > gt[1]) & (points[:, 1] < gt[3])
    boxes = torch.cat([points - 4, points + 4], -1)
    boxes[inside] = gt
    logits = torch.full((1, num, 1), -9.0)
    logits[0, inside] = 9.0
    return DetectorOutput(logits, boxes[None], points, strides)


def test_detection_loss_perfect_box_is_near_zero():
    points, strides = grid_points()
    gt = torch.tensor([12.0, 12.0, 36.0, 44.0])
    args = (gt[None, None], torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1, dtype=torch.bool))
    perfect = DetectionLoss()(perfect_output(gt, points, strides), *args)
    assert float(perfect["loss_box"]) < 1e-5 and int(perfect["num_fg"]) > 0
    worse = perfect_output(gt, points, strides)
    worse.boxes[..., 0] -= 6
    assert float(DetectionLoss()(worse, *args)["loss_box"]) > 0.05


def test_ignore_regions_remove_background_loss():
    points, strides = grid_points()
    boxes = torch.cat([points - 4, points + 4], -1)[None]
    out = DetectorOutput(torch.full((1, len(points), 1), 2.0), boxes, points, strides)
    none = (torch.zeros(1, 0, 4), torch.zeros(1, 0, dtype=torch.long), torch.zeros(1, 0, dtype=torch.bool))
    plain = DetectionLoss()(out, *none)["loss_cls"]
    whole = torch.tensor([[[0.0, 0.0, 64.0, 64.0]]])
    ignored = DetectionLoss()(out, *none, whole, torch.ones(1, 1, dtype=torch.bool))["loss_cls"]
    assert float(plain) > 1 and float(ignored) == 0


def test_inverted_predictions_get_no_quality_and_no_box_loss():
    """Raw distances (RTMDet-tiny/s) can invert a box: it overlaps nothing, so its target and weight are 0."""
    points, strides = grid_points()
    gt = torch.tensor([12.0, 12.0, 36.0, 44.0])
    inverted = torch.cat([points + 3, points - 3], -1)[None]  # x1 > x2 and y1 > y2 around every point
    out = DetectorOutput(torch.zeros(1, len(points), 1), inverted, points, strides)
    losses = DetectionLoss()(
        out, gt[None, None], torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1, dtype=torch.bool)
    )
    assert int(losses["num_fg"]) > 0 and float(losses["loss_box"]) == 0 and torch.isfinite(losses["loss"])


# --- the visible-fraction rule, the cache and the datasets ---------------------------------------------


def test_clip_to_window_rule():
    boxes = np.array(
        [
            [10, 10, 30, 50],  # inside
            [90, 10, 130, 50],  # 25 % inside (10 of 40 px wide): kept at 0.25
            [95, 10, 135, 50],  # 12.5 % inside: ignored
            [200, 10, 220, 50],  # outside: dropped
            [50, 99, 70, 140],  # 1 px tall inside: ignored by min_size
        ],
        dtype=np.float64,
    )
    kept, index, ignored = clip_to_window(boxes, (0, 0, 100, 100), 0.25, 2.0)
    assert index.tolist() == [0, 1]
    np.testing.assert_allclose(kept[1], [90, 10, 100, 50])
    np.testing.assert_allclose(ignored, [[95, 10, 100, 50], [50, 99, 70, 100]])
    # Coordinates are relative to the window origin.
    kept, _, _ = clip_to_window(boxes[:1], (5, 5, 100, 100))
    np.testing.assert_allclose(kept, [[5, 5, 25, 45]])


def test_frame_windows_domains():
    np.testing.assert_array_equal(frame_windows(960, 540, "full", 320, 0.2), [[0, 0, 960, 540]])
    grid = frame_windows(960, 540, "sahi_crops", 320, 0.2)
    assert len(grid) == 8 and grid[:, 2].max() == 960 and grid[:, 3].max() == 540
    with pytest.raises(ValueError, match="train_domain"):
        frame_windows(960, 540, "tiles", 320, 0.2)


def test_crop_cache_is_built_once_and_keyed(fake_root, tmp_path, monkeypatch):
    folder = build_window_cache(fake_root, "train", tmp_path, WindowCacheSettings("sahi_crops", 160, 160, 0.2))
    ds = WindowDataset(folder, 160)
    assert len(ds) == 3 * len(frame_windows(480, 270, "sahi_crops", 160, 0.2))
    stamp = (folder / "index.json").stat().st_mtime_ns

    import synloc_exp.data as data

    def no_decoding(*args, **kwargs):
        raise AssertionError("a cached split must not be read again")

    monkeypatch.setattr(data, "SynLocDataset", no_decoding)
    assert build_window_cache(fake_root, "train", tmp_path, WindowCacheSettings("sahi_crops", 160, 160, 0.2)) == folder
    assert (folder / "index.json").stat().st_mtime_ns == stamp
    monkeypatch.undo()
    other = build_window_cache(fake_root, "train", tmp_path, WindowCacheSettings("sahi_crops", 160, 160, 0.3))
    assert other != folder
    full = build_window_cache(fake_root, "train", tmp_path, WindowCacheSettings("full", 160, 160, 0.2))
    assert len(WindowDataset(full, 160)) == 3


def redness(image: np.ndarray, box: np.ndarray) -> float:
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    patch = image[y1 + 1 : y2 - 1, x1 + 1 : x2 - 1].astype(np.float64)
    return float((patch[..., 0] - patch[..., 1]).mean()) if patch.size else 255.0


@pytest.mark.parametrize("mosaic", [0.0, 1.0])
def test_augmented_boxes_follow_the_pixels(fake_root, tmp_path, mosaic):
    folder = build_window_cache(fake_root, "train", tmp_path, WindowCacheSettings("sahi_crops", 160, 160, 0.2))
    ds = WindowDataset(folder, 160, train=True, hsv_gains=(0, 0, 0), mosaic_prob=mosaic, scale_range=(0.7, 1.3))
    torch.manual_seed(0)
    checked = 0
    for i in range(len(ds)):
        sample = ds[i]
        image = sample["image"].permute(1, 2, 0).numpy()
        assert image.shape == (160, 160, 3)
        boxes = sample["boxes"].numpy()
        assert ((boxes >= 0) & (boxes <= 160)).all()
        for box in boxes:
            if min(box[2] - box[0], box[3] - box[1]) > 4:
                assert redness(image, box) > 100, (i, box)
                checked += 1
    assert checked > 10


def test_eval_samples_and_collate(fake_root, tmp_path):
    folder = build_window_cache(fake_root, "val", tmp_path, WindowCacheSettings("full", 160, 160, 0.2))
    ds = WindowDataset(folder, 160)
    sample = ds[0]
    sx, sy = sample["meta"]["scale"]
    assert sx == pytest.approx(160 / 480) and sy == pytest.approx(sx, rel=0.02)
    np.testing.assert_allclose(sample["boxes"].numpy(), sample["meta"]["gt_boxes"] * [sx, sy, sx, sy], atol=1e-3)
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 3, 160, 160) and batch["images"].dtype == torch.uint8
    assert batch["gt_boxes"].shape[:2] == batch["gt_mask"].shape == batch["gt_labels"].shape
    assert int(batch["gt_mask"].sum()) == len(ds[0]["boxes"]) + len(ds[1]["boxes"])
    gt = ds.coco_gt()
    assert len(gt["images"]) == 2 and {a["iscrowd"] for a in gt["annotations"]} <= {0, 1}


def test_datamodule_rejects_bad_settings(fake_root, tmp_path):
    with pytest.raises(ValueError, match="train_domain"):
        DetectorDataModule(fake_root, tmp_path, train_domain="tiles")
    with pytest.raises(ValueError, match="multiple of 32"):
        DetectorDataModule(fake_root, tmp_path, input_size=100)


# --- decoding and inference ----------------------------------------------------------------------------


def test_letterbox_and_fit_scale():
    image = np.zeros((270, 480, 3), np.uint8)
    canvas, (sx, sy) = letterbox(image, 160)
    assert canvas.shape == (160, 160, 3) and (canvas[100:] == 114).all()
    assert fit_scale(480, 270, 160)[2:] == (160, 90) and sx == pytest.approx(1 / 3)


def test_postprocess_nms_and_threshold():
    boxes = torch.tensor([[[0.0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [80, 80, 90, 90]]])
    logits = torch.logit(torch.tensor([[[0.9], [0.8], [0.7], [0.0001]]]))
    ((kept, scores, labels),) = postprocess(logits, boxes, score_threshold=0.01, iou_threshold=0.5)
    assert kept.tolist() == [[0, 0, 10, 10], [50, 50, 60, 60]]
    assert scores.tolist() == pytest.approx([0.9, 0.7])
    # Boxes without area (an inverted regression) are dropped, as mmdet's min_bbox_size=0 does.
    flat = torch.tensor([[[0.0, 0, 10, 10], [30, 30, 20, 40], [50, 50, 60, 50]]])
    ((kept, _, _),) = postprocess(torch.full((1, 3, 1), 3.0), flat, score_threshold=0.01)
    assert kept.tolist() == [[0, 0, 10, 10]]


class FixedBoxNet(RTMDet):
    """Predicts one confident box [8, 8, 40, 72] in network-input pixels, whatever the image."""

    def forward(self, images):
        n = images.shape[0]
        points, strides = self.anchor_points(images.shape[2], images.shape[3], images.device)
        boxes = torch.zeros(n, len(points), 4)
        boxes[:, 0] = torch.tensor([8.0, 8.0, 40.0, 72.0])
        logits = torch.full((n, len(points), 1), -10.0)
        logits[:, 0] = 5.0
        return DetectorOutput(logits, boxes, points, strides)


def test_detect_maps_boxes_to_each_input():
    net = FixedBoxNet(0.167, 0.125)
    images = [np.zeros((320, 320, 3), np.uint8), np.zeros((270, 480, 3), np.uint8), np.zeros((64, 64, 3), np.uint8)]
    results = detect(net, images, input_size=160, score_threshold=0.5, batch_size=2)
    assert len(results) == 3
    np.testing.assert_allclose(results[0][0], [[16, 16, 80, 144]], atol=1e-4)
    np.testing.assert_allclose(results[1][0], [[24, 24, 120, 216]], atol=1e-4)
    np.testing.assert_allclose(results[2][0], [[3.2, 3.2, 16, 28.8]], atol=1e-4)
    assert all(r[1].shape == (1,) and r[1][0] > 0.99 for r in results)


def test_fitting_cuts_no_crop_cache_for_the_test_split(fake_root, tmp_path):
    # Issue 25: the test split's crops were cut with every training; only what a stage reads is cut now.
    datamodule = DetectorDataModule(fake_root, tmp_path, "sahi_crops", input_size=160, slice_size=160)
    datamodule.prepare_data()
    datamodule.setup("fit")
    built = sorted(p.name.split("-")[0] for p in (tmp_path / "detector").iterdir() if p.is_dir())
    assert built == ["train", "val"]
    datamodule.setup("test")
    assert len([p for p in (tmp_path / "detector").iterdir() if p.is_dir() and p.name.startswith("test-")]) == 1


def test_validation_on_a_fixed_strided_subset_of_frames(fake_root, tmp_path):
    assert strided_frames(10, 4) == [0, 3, 6, 9] and strided_frames(3, None) == [0, 1, 2] == strided_frames(3, 5)
    whole = build_window_cache(fake_root, "val", tmp_path, WindowCacheSettings("full", 160))
    subset = build_window_cache(fake_root, "val", tmp_path, WindowCacheSettings("full", 160, max_frames=1))
    assert subset != whole, "the subset is its own cache"
    frames = {item["frame_id"] for item in json.loads((subset / "index.json").read_text())["items"]}
    all_frames = {item["frame_id"] for item in json.loads((whole / "index.json").read_text())["items"]}
    assert len(frames) == 1 and frames < all_frames and min(all_frames) in frames
