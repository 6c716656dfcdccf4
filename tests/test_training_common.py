"""What both training stages share: the EMA, the schedule and the parameter groups."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.training.detector.module import DetectorModule
from synloc_exp.training.ema import ExpMomentumEMA
from synloc_exp.training.optim import parameter_groups, warmup_cosine
from synloc_exp.training.pose.module import PoseModule


class Tied(nn.Module):
    """Two linear layers sharing one weight, a BatchNorm (float statistics and an integer counter)."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Linear(3, 3, bias=False)
        self.b = nn.Linear(3, 3, bias=False)
        self.b.weight = self.a.weight
        self.norm = nn.BatchNorm1d(3)


def test_ema_averages_a_tied_weight_once_per_step():
    net = Tied()
    ema = ExpMomentumEMA(net, momentum=0.1, gamma=1e-6)  # gamma -> 0: the rate is the momentum from step 0
    before = ema.average.a.weight.clone()
    with torch.no_grad():
        net.a.weight.add_(1.0)
    rate = ema.rate()
    assert rate == pytest.approx(0.1)
    ema.update(net)
    expected = before + rate * (net.a.weight - before)
    torch.testing.assert_close(ema.average.a.weight, expected, rtol=0, atol=1e-7)
    assert ema.average.b.weight is ema.average.a.weight
    assert ema.steps.item() == 1


def test_ema_schedule_statistics_and_counters():
    net = Tied()
    ema = ExpMomentumEMA(net, momentum=2e-4, gamma=2000.0)
    assert ema.rate() == pytest.approx((1 - 2e-4) * math.exp(-1 / 2000.0) + 2e-4)
    net.train()
    net.norm(torch.randn(8, 3) * 5 + 2)
    ema.update(net)
    # The first step nearly copies the weights (rate ~ 1): BatchNorm statistics included.
    torch.testing.assert_close(ema.average.norm.running_mean, net.norm.running_mean, rtol=1e-3, atol=1e-3)
    assert ema.average.norm.num_batches_tracked.item() == net.norm.num_batches_tracked.item() == 1
    assert not any(p.requires_grad for p in ema.average.parameters())
    restored = ExpMomentumEMA(Tied(), momentum=2e-4, gamma=2000.0)
    restored.load_state_dict(ema.state_dict())
    assert restored.steps.item() == 1 and restored.rate() == ema.rate()


def test_ema_rejects_a_bad_momentum():
    with pytest.raises(ValueError, match="momentum"):
        ExpMomentumEMA(Tied(), momentum=1.5)


def test_both_modules_use_the_one_ema():
    detector = DetectorModule(RTMDet(0.167, 0.125), torch.optim.AdamW)
    pose = PoseModule(_pose_net(), torch.optim.AdamW)
    assert isinstance(detector.ema, ExpMomentumEMA) and isinstance(pose.ema, ExpMomentumEMA)
    assert detector.inference_net is detector.ema.average and pose.inference_net is pose.ema.average
    no_ema = DetectorModule(RTMDet(0.167, 0.125), torch.optim.AdamW, ema_momentum=None)
    assert no_ema.ema is None and no_ema.inference_net is no_ema.net


def _pose_net():
    return RTMPose.from_preset("t", input_size=(64, 96), num_keypoints=2)


def _lrs(schedule_kwargs, steps, lr=1e-3):
    opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=lr)
    sched = warmup_cosine(opt, total_steps=steps, **schedule_kwargs)
    out = []
    for _ in range(steps):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def test_schedule_ramps():
    # The default ramp never multiplies by 0; a start factor gives mmengine's LinearLR.
    assert _lrs({"warmup_steps": 4}, 20)[:5] == pytest.approx([2e-4, 4e-4, 6e-4, 8e-4, 1e-3])
    assert _lrs({"warmup_steps": 4, "warmup_start_factor": 0.0}, 20)[:5] == pytest.approx(
        [0, 2.5e-4, 5e-4, 7.5e-4, 1e-3]
    )
    # Floors: a ratio of the base lr, or an absolute lr.
    assert _lrs({"min_lr_ratio": 0.05}, 200)[-1] == pytest.approx(5e-5, rel=1e-2)
    assert _lrs({"min_lr": 1e-5}, 200)[-1] == pytest.approx(1e-5, rel=1e-2)
    # mmpose's second-half cosine: flat until half the run.
    flat = _lrs({"cosine_start": 0.5}, 100)
    assert flat[:51] == [1e-3] * 51 and flat[60] < 1e-3
    with pytest.raises(ValueError, match="not both"):
        _lrs({"min_lr": 1e-5, "min_lr_ratio": 0.1}, 10)


def test_parameter_groups_keep_norms_and_biases_out_of_decay():
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    decay, no_decay = parameter_groups(net, 0.05)
    assert decay["weight_decay"] == 0.05 and [p.ndim for p in decay["params"]] == [4]
    assert no_decay["weight_decay"] == 0.0 and len(no_decay["params"]) == 3
    # Without a value the decaying group keeps the optimizer's own weight decay.
    groups = parameter_groups(net)
    assert "weight_decay" not in groups[0]
    assert torch.optim.AdamW(groups, lr=1e-3, weight_decay=0.3).param_groups[0]["weight_decay"] == 0.3


def test_parameter_groups_exclude_norms_and_biases_from_decay():
    net = RTMPose(input_size=(64, 96))
    decay, no_decay = parameter_groups(net, 0.05)
    assert no_decay["weight_decay"] == 0 and decay["weight_decay"] == 0.05
    assert all(p.ndim > 1 for p in decay["params"]) and all(p.ndim <= 1 for p in no_decay["params"])
    assert any(p is net.backbone.stem[0].bn.weight for p in no_decay["params"])


def test_warmup_cosine_schedule():
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1e-4)
    sched = warmup_cosine(opt, total_steps=100, warmup_steps=10, warmup_start_factor=1e-3, min_lr=5e-6)
    lrs = []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-7) and lrs[10] == pytest.approx(1e-4, rel=1e-3)
    assert lrs[-1] == pytest.approx(5e-6, rel=0.05) and all(a >= b for a, b in zip(lrs[10:], lrs[11:], strict=False))
