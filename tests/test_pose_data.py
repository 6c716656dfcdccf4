"""Pose data, inference and training on tiny fake frames: crop geometry, cache reuse, augmentation,
batched estimation, a training step that lowers the loss, metrics, and resuming ``train_pose``."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from synloc_exp.boxes import apply_affine, box_to_center_scale, compose_affine, invert_affine, warp_matrices
from synloc_exp.data import SynLocDataset, dataset_fingerprint, write_annotations
from synloc_exp.geometry import project_to_image
from synloc_exp.inference.pose import estimate
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.training.optim import parameter_groups
from synloc_exp.training.pose.data import AugmentSettings, CropSettings, PoseCropDataset, build_crop_cache
from synloc_exp.training.pose.metrics import pose_metrics
from synloc_exp.training.pose.module import PoseModule

FRAME_W, FRAME_H = 320, 180


# ---- fake SynLoc data -----------------------------------------------------------------------------------
def pinhole_camera(position, target, hfov_deg: float = 60.0):
    """An OpenCV-style look-at camera in the SynLoc convention: 3x4 [R | t] and the lens polynomials."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    z = (target - position) / np.linalg.norm(target - position)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])
    camera = np.concatenate([rotation, -(rotation @ position)[:, None]], axis=1)
    focal = 0.5 / np.tan(np.deg2rad(hfov_deg) / 2)  # in units of the frame width
    theta = np.linspace(0, 1.2, 200)
    dist_poly = np.polyfit(theta, focal * np.tan(theta), 8)
    r = np.linspace(0, focal * np.tan(1.2), 200)
    undist_poly = np.polyfit(r, np.arctan(r / focal), 8)
    return camera, dist_poly, undist_poly


def make_fake_split(root: Path, split: str, num_frames: int, seed: int, people: int = 6) -> None:
    """Frames with box-shaped "people" (a dark belt at pelvis height) and exact SynLoc annotations."""
    rng = np.random.default_rng(seed)
    (root / split).mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    camera, dist_poly, undist_poly = pinhole_camera([0, -22, 10], [0, 6, 0])
    for f in range(num_frames):
        frame = np.full((FRAME_H, FRAME_W, 3), (40, 120, 40), np.uint8)
        placed = 0
        while placed < people:
            px, py = rng.uniform(-8, 8), rng.uniform(0, 12)
            corners = np.array(
                [[px + dx, py + dy, z] for dx in (-0.25, 0.25) for dy in (-0.15, 0.15) for z in (0, 1.8)]
            )
            belt = np.array([[px + dx, py + dy, z] for dx in (-0.26, 0.26) for dy in (-0.16, 0.16) for z in (0.9, 1.1)])
            uv = project_to_image(camera, dist_poly, corners, FRAME_W, FRAME_H)
            x0, y0 = uv.min(0)
            x1, y1 = uv.max(0)
            if x0 < 1 or y0 < 1 or x1 > FRAME_W - 2 or y1 > FRAME_H - 2:
                continue
            colour = tuple(int(c) for c in rng.integers(120, 255, 3))
            cv2.fillConvexPoly(frame, cv2.convexHull(uv.astype(np.float32)).astype(np.int32), colour)
            belt_uv = project_to_image(camera, dist_poly, belt, FRAME_W, FRAME_H)
            cv2.fillConvexPoly(frame, cv2.convexHull(belt_uv.astype(np.float32)).astype(np.int32), (20, 20, 20))
            kp = project_to_image(camera, dist_poly, np.array([[px, py, 1.0], [px, py, 0.0]]), FRAME_W, FRAME_H)
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": f + 1,
                    "category_id": 1,
                    "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)],
                    "area": float((x1 - x0) * (y1 - y0)),
                    "keypoints": [[float(kp[0, 0]), float(kp[0, 1]), 1], [float(kp[1, 0]), float(kp[1, 1]), 1]],
                    "position_on_pitch": [float(px), float(py)],
                }
            )
            placed += 1
        name = f"{f + 1:06d}.jpg"
        cv2.imwrite(str(root / split / name), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        images.append(
            {
                "id": f + 1,
                "file_name": name,
                "width": FRAME_W,
                "height": FRAME_H,
                "camera_matrix": camera.tolist(),
                "dist_poly": dist_poly.tolist(),
                "undist_poly": undist_poly.tolist(),
            }
        )
    write_annotations(root / "annotations" / f"{split}.json", {"images": images, "annotations": annotations})


def make_fake_root(root: Path) -> Path:
    """A root with a 4-frame train split and a 2-frame val split."""
    make_fake_split(root, "train", 4, seed=0)
    make_fake_split(root, "val", 2, seed=1)
    return root


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory) -> Path:
    return make_fake_root(tmp_path_factory.mktemp("synloc_fake"))


SETTINGS = CropSettings(input_size=(64, 96), margin=1.6)


@pytest.fixture(scope="module")
def train_cache(fake_root, tmp_path_factory):
    dataset = SynLocDataset(fake_root, "train")
    return build_crop_cache(
        dataset, tmp_path_factory.mktemp("cache"), dataset_fingerprint(fake_root, "train"), SETTINGS
    )


# ---- geometry -------------------------------------------------------------------------------------------
def test_center_scale_pads_and_fixes_aspect():
    center, scale = box_to_center_scale(np.array([[10, 20, 30, 90], [0, 0, 90, 30]]), aspect=0.75, padding=1.25)
    np.testing.assert_allclose(center, [[25, 65], [45, 15]])
    np.testing.assert_allclose(scale, [[112.5 * 0.75, 112.5], [112.5, 150.0]])


def test_warp_maps_center_and_flip_and_inverts():
    center, scale = np.array([[100.0, 50.0]]), np.array([[60.0, 80.0]])
    m = warp_matrices(center, scale, (48, 64))
    np.testing.assert_allclose(apply_affine(m, center[:, None]), [[[24, 32]]])
    np.testing.assert_allclose(apply_affine(m, np.array([[[130.0, 90.0]]])), [[[48, 64]]])
    flipped = warp_matrices(center, scale, (48, 64), flip=[True])
    p = np.array([[[110.0, 60.0]]])
    np.testing.assert_allclose(apply_affine(flipped, p)[..., 0], 47 - apply_affine(m, p)[..., 0])
    rotated = warp_matrices(center, scale, (48, 64), rotation_deg=[37.0], flip=[True])
    back = apply_affine(invert_affine(rotated), apply_affine(rotated, p))
    np.testing.assert_allclose(back, p, atol=1e-9)
    np.testing.assert_allclose(compose_affine(invert_affine(m), m), np.eye(3)[None, :2], atol=1e-12)


# ---- cache and dataset ----------------------------------------------------------------------------------
def test_cache_holds_every_person_and_is_reused(fake_root, train_cache, tmp_path):
    assert len(train_cache) == 24
    first = train_cache.read(0)
    assert first.shape == (round(96 * 1.6), round(64 * 1.6), 3)
    dataset = SynLocDataset(fake_root, "train")
    again = build_crop_cache(dataset, train_cache.path.parent.parent, dataset_fingerprint(fake_root, "train"), SETTINGS)
    assert again.path == train_cache.path
    other = build_crop_cache(
        dataset,
        train_cache.path.parent.parent,
        dataset_fingerprint(fake_root, "train"),
        CropSettings((64, 96), margin=2.0),
    )
    assert other.path != train_cache.path
    gt = train_cache.coco()
    assert len(gt["annotations"]) == 24 and len(gt["images"]) == 4


def test_eval_crop_keypoints_land_on_the_drawn_belt(train_cache):
    item = PoseCropDataset(train_cache)[0]
    assert item["image"].shape == (3, 96, 64) and item["image"].dtype == torch.uint8
    assert item["visible"].tolist() == [1.0, 1.0]
    x, y = item["keypoints"][0].round().long().tolist()
    # The pelvis lies on the dark belt drawn at pelvis height.
    assert item["image"][:, y, x].float().mean() < 60
    frame_kp = apply_affine(item["crop_to_frame"].numpy()[None], item["keypoints"].double().numpy()[None])[0]
    np.testing.assert_allclose(frame_kp, train_cache.arrays["keypoints"][0, :, :2], atol=1e-4)


def test_augmented_crops_differ_and_outside_keypoints_get_weight_zero(train_cache):
    torch.manual_seed(0)
    aug = AugmentSettings(shift_prob=1.0, shift_factor=2.0, rotate_prob=1.0, scale_range=(0.3, 0.4))
    dataset = PoseCropDataset(train_cache, aug)
    items = [dataset[0] for _ in range(30)]
    assert not torch.equal(items[0]["image"], items[1]["image"])
    assert any(it["visible"].min() == 0 for it in items)
    for it in items:
        kp, vis = it["keypoints"], it["visible"].bool()
        inside = (kp[:, 0] >= 0) & (kp[:, 0] <= 63) & (kp[:, 1] >= 0) & (kp[:, 1] <= 95)
        assert torch.equal(vis, inside)


def test_augmented_keypoints_follow_the_image(train_cache):
    torch.manual_seed(3)
    dataset = PoseCropDataset(train_cache, AugmentSettings(color_prob=0, blur_prob=0, dropout_prob=0, flip_prob=1.0))
    for _ in range(5):
        item = dataset[1]
        if item["visible"][0]:
            x, y = item["keypoints"][0].round().long().tolist()
            assert item["image"][:, y, x].float().mean() < 80


def test_unknown_augment_key_is_rejected(fake_root, tmp_path):
    from synloc_exp.training.pose.data import PoseDataModule

    with pytest.raises(ValueError, match="rotate_facter"):
        PoseDataModule(fake_root, tmp_path, augment={"rotate_facter": 3})


# ---- inference ------------------------------------------------------------------------------------------
def test_estimate_batches_across_frames_and_matches_single_crops(fake_root):
    torch.manual_seed(0)
    net = RTMPose(input_size=(64, 96)).eval()
    dataset = SynLocDataset(fake_root, "val")
    frames = [dataset[i]["image"] for i in range(2)]
    boxes = [np.array([a["bbox"] for a in dataset[i]["annotations"]]) for i in range(2)]
    batched = estimate(net, frames, boxes, batch_size=5, box_format="xywh")
    assert [o["keypoints"].shape for o in batched] == [(6, 2, 2), (6, 2, 2)]
    single = estimate(net, frames[1:], [boxes[1][2:3]], batch_size=1, box_format="xywh")
    np.testing.assert_allclose(single[0]["keypoints"], batched[1]["keypoints"][2:3], atol=1e-3)
    xyxy = [np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], 1) for b in boxes]
    np.testing.assert_allclose(estimate(net, frames, xyxy)[0]["keypoints"], batched[0]["keypoints"], atol=1e-3)
    assert estimate(net, [frames[0]], [np.zeros((0, 4))])[0]["keypoints"].shape == (0, 2, 2)
    expected = estimate(net, frames, boxes, batch_size=5, box_format="xywh", decode="expectation")
    assert np.isfinite(expected[0]["keypoints"]).all()
    assert not np.allclose(expected[0]["keypoints"], batched[0]["keypoints"], atol=1e-3)
    np.testing.assert_array_equal(expected[0]["scores"], batched[0]["scores"])


# ---- module ---------------------------------------------------------------------------------------------
def _module(**kwargs) -> PoseModule:
    from functools import partial

    net = RTMPose(input_size=(64, 96))
    return PoseModule(net=net, optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.05), **kwargs)


def test_training_steps_lower_the_loss_and_update_the_ema(train_cache):
    torch.manual_seed(0)
    module = _module(ema_momentum=0.1, ema_gamma=10.0)
    batch = torch.utils.data.default_collate([PoseCropDataset(train_cache)[i] for i in range(8)])
    opt = torch.optim.AdamW(parameter_groups(module.net, 0.05), lr=2e-3)
    module.net.train()
    ema_before = module.ema.average.head.cls_x.weight.clone()
    losses = []
    for _ in range(6):
        loss = module.loss(module.net(batch["image"].float()), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        module.on_train_batch_end(None, batch, 0)
        losses.append(loss.item())
    assert losses[-1] < losses[0] * 0.9
    assert not torch.equal(module.ema.average.head.cls_x.weight, ema_before)
    assert module.ema.steps.item() == 6


def test_metrics_of_perfect_keypoints(train_cache):
    indices = np.arange(len(train_cache))
    keypoints = train_cache.arrays["keypoints"][:, :, :2]
    metrics = pose_metrics(train_cache, indices, keypoints, np.ones((len(indices), 2)))
    assert metrics["px_err_pelvis_median"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["world_err_median"] < 0.02 and metrics["ray_miss_rate"] == 0.0
    assert metrics["map_locsim_tau1"] > 0.99 and metrics["map_locsim_tau5"] > 0.99
    shifted = pose_metrics(train_cache, indices, keypoints + [0.0, 3.0], np.ones((len(indices), 2)))
    assert shifted["map_locsim_tau1"] < metrics["map_locsim_tau1"]
    assert shifted["world_err_median"] > 0.1 and shifted["px_err_pelvis_ground_median"] == pytest.approx(3.0)


# ---- the training stage ---------------------------------------------------------------------------------
def _stage_cfg(root: Path, tmp: Path, epochs: int):
    from synloc_exp.orchestration.config import compose

    return compose(
        [
            "task=train_pose",
            "data=synloc",
            f"data.root={root}",
            "data.scale=1.0",
            "logger=none",
            f"paths.cache_dir={tmp / 'cache'}",
            f"paths.output_dir={tmp / 'out'}",
            "pose.input_size=[64,96]",
            "pose.data.batch_size=8",
            "pose.data.num_workers=0",
            "pose.data.test_split=val",
            "pose.module.scheduler.warmup_steps=2",
            f"pose.trainer.max_epochs={epochs}",
            "pose.trainer.check_val_every_n_epoch=1",
            "+pose.trainer.enable_progress_bar=false",
            "+pose.trainer.num_sanity_val_steps=0",
            "trainer.accelerator=cpu",
            "trainer.enable_model_summary=false",
        ]
    )


def test_train_pose_resumes_from_last_checkpoint(fake_root, tmp_path, caplog):
    from synloc_exp.inference.pose import load_pose_net
    from synloc_exp.orchestration.models import evaluate_model, train_model
    from synloc_exp.orchestration.tracking import NullTracker

    out = tmp_path / "out"
    first = train_model(_stage_cfg(fake_root, tmp_path, 1), "pose", out, NullTracker())
    last = out / "checkpoints" / "last.ckpt"
    assert first.is_file() and last.is_file()
    state = torch.load(last, map_location="cpu", weights_only=True)
    assert state["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"] == 1 and state["global_step"] == 3
    with caplog.at_level(logging.INFO, logger="synloc_exp.training.trainer"):
        train_model(_stage_cfg(fake_root, tmp_path, 2), "pose", out, NullTracker())
    assert any(f"resuming pose training from {last}" in m for m in caplog.messages)
    resumed = torch.load(last, map_location="cpu", weights_only=True)
    # Both epochs done, 3 steps each: last.ckpt is written at the end of every epoch.
    assert resumed["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"] == 2
    assert resumed["global_step"] == 6
    # Rerunning a finished training trains nothing and returns its checkpoint.
    assert train_model(_stage_cfg(fake_root, tmp_path, 2), "pose", out, NullTracker()).is_file()
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 6
    metrics = evaluate_model(_stage_cfg(fake_root, tmp_path, 2), "pose", last, "val")
    assert {"val/world_err_median", "val/px_err_pelvis_median", "val/loss"} <= set(metrics)
    net = load_pose_net(last)
    assert net.input_size == (64, 96)


def test_train_pose_model_depends_on_the_seed_alone(fake_root, tmp_path, assert_seeded_by_config):
    """What ran before in the process (an earlier stage drawing random numbers) does not change the model."""
    from omegaconf import OmegaConf

    from synloc_exp.orchestration.models import train_model
    from synloc_exp.orchestration.tracking import NullTracker

    def trained(name: str, seed: int) -> dict[str, torch.Tensor]:
        cfg = _stage_cfg(fake_root, tmp_path, 1)
        OmegaConf.update(cfg, "seed", seed)
        checkpoint = train_model(cfg, "pose", tmp_path / name, NullTracker())
        return torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]

    assert_seeded_by_config(trained)
