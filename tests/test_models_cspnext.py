"""CSPNeXt: shapes per preset, mmdet key layout, freezing."""

from __future__ import annotations

import pytest
import torch

from synloc_exp.models.cspnext import PRESETS, CSPNeXt


@pytest.mark.parametrize("size", sorted(PRESETS))
def test_output_shapes_per_preset(size):
    net = CSPNeXt.from_preset(size).eval()
    widen = PRESETS[size][1]
    with torch.no_grad():
        outs = net(torch.zeros(2, 3, 64, 96))
    assert net.out_channels == [int(c * widen) for c in (256, 512, 1024)]
    assert [tuple(o.shape) for o in outs] == [
        (2, c, 64 // s, 96 // s) for c, s in zip(net.out_channels, (8, 16, 32), strict=True)
    ]


def test_x_preset_matches_rtmpose_x_layout():
    net = CSPNeXt.from_preset("x", out_indices=(4,))
    assert net.out_channels == [1280]
    assert [net.stem[i].conv.out_channels for i in range(3)] == [40, 40, 80]
    assert [len(getattr(net, f"stage{i}")[-1].blocks) for i in range(1, 5)] == [4, 8, 8, 4]
    keys = set(net.state_dict())
    # Names as in an mmpose RTMPose-X checkpoint, after stripping "backbone.".
    for key in [
        "stem.0.conv.weight",
        "stem.2.bn.running_var",
        "stage1.0.conv.weight",
        "stage1.1.main_conv.conv.weight",
        "stage1.1.short_conv.bn.weight",
        "stage1.1.final_conv.conv.weight",
        "stage1.1.blocks.0.conv1.conv.weight",
        "stage1.1.blocks.0.conv2.depthwise_conv.conv.weight",
        "stage1.1.blocks.0.conv2.pointwise_conv.bn.bias",
        "stage1.1.attention.fc.weight",
        "stage1.1.attention.fc.bias",
        "stage4.1.conv1.conv.weight",
        "stage4.1.conv2.conv.weight",
        "stage4.2.blocks.3.conv2.pointwise_conv.conv.weight",
    ]:
        assert key in keys, key
    assert tuple(net.state_dict()["stage4.1.conv2.conv.weight"].shape) == (1280, 2560, 1, 1)


def test_stages_after_the_last_output_are_not_built():
    net = CSPNeXt.from_preset("t", out_indices=(2, 3))
    assert net.layers == ["stem", "stage1", "stage2", "stage3"] and net.out_channels == [96, 192]
    with torch.no_grad():
        outs = net.eval()(torch.zeros(1, 3, 64, 64))
    assert [o.shape[1] for o in outs] == [96, 192]


def test_last_stage_has_no_identity_and_others_do():
    net = CSPNeXt.from_preset("t")
    assert net.stage1[-1].blocks[0].add_identity
    assert not net.stage4[-1].blocks[0].add_identity


def test_frozen_stages_and_norm_eval():
    net = CSPNeXt.from_preset("t", frozen_stages=1, norm_eval=True).train()
    assert not any(p.requires_grad for p in net.stem.parameters())
    assert not any(p.requires_grad for p in net.stage1.parameters())
    assert all(p.requires_grad for p in net.stage2.parameters())
    assert not net.stage3[0].bn.training


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="arch"):
        CSPNeXt(arch="P7")
    with pytest.raises(ValueError, match="out_indices"):
        CSPNeXt(out_indices=(5,))


def test_folded_batchnorm_computes_the_conv_bn_silu_it_replaces():
    """A ConvModule with set BatchNorm statistics: after ``fuse_conv_bn`` one biased conv gives, to float32
    rounding (~1e-6 relative), what the conv, the normalization and the SiLU computed, written out here."""
    import torch

    from synloc_exp.models.cspnext import ConvModule, fuse_conv_bn

    torch.manual_seed(0)
    module = ConvModule(3, 4, 3)
    bn = module.bn
    bn.running_mean.copy_(torch.tensor([0.5, -1.0, 2.0, 0.0]))
    bn.running_var.copy_(torch.tensor([4.0, 0.25, 1.0, 9.0]))
    bn.weight.data.copy_(torch.tensor([1.0, 2.0, -0.5, 0.3]))
    bn.bias.data.copy_(torch.tensor([0.1, 0.0, -0.2, 1.0]))
    x = torch.randn(2, 3, 8, 8)
    raw = torch.nn.functional.conv2d(x, module.conv.weight, padding=1)
    normed = (raw - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
    expected = torch.nn.functional.silu(normed * bn.weight[:, None, None] + bn.bias[:, None, None])
    net = fuse_conv_bn(torch.nn.Sequential(module))
    assert isinstance(module.bn, torch.nn.Identity) and module.conv.bias is not None
    with torch.no_grad():
        assert torch.allclose(net(x), expected, rtol=1e-5, atol=1e-5)
