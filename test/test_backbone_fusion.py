"""The frozen-BatchNorm fusion of the MobileNetV2 backbone (a speed change): the same outputs
as torchvision's unfused modules, the same state-dict keys (shipped files still load), and
gradients still reach a trainable convolution."""
import torch
from torch import nn
from torchvision.models import mobilenet_v2
from torchvision.ops.misc import FrozenBatchNorm2d

from objcd_ros.model.backbones import FusedFrozenBN, MobileNetV2FPN, fuse_frozen_bn


def _net(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    net = mobilenet_v2(norm_layer=FrozenBatchNorm2d)
    for m in net.modules():  # non-trivial statistics, as in the ImageNet file
        if isinstance(m, FrozenBatchNorm2d):
            for name in ("weight", "bias", "running_mean"):
                getattr(m, name).copy_(torch.randn_like(getattr(m, name)) * 0.5 + (1.0 if name == "weight" else 0.0))
            m.running_var.copy_(torch.rand_like(m.running_var) + 0.1)
    return net


def test_fused_backbone_matches_the_unfused_one_and_keeps_its_keys():
    plain = nn.Sequential(*list(_net().features.children())[:18])
    fpn = MobileNetV2FPN(_net().features)  # fuses its body
    assert sum(isinstance(m, FusedFrozenBN) for m in fpn.body.modules()) == 51
    assert [k for k in fpn.body.state_dict()] == [k for k in plain.state_dict()]
    fpn.body.load_state_dict(plain.state_dict())
    x = torch.rand(1, 3, 96, 160)
    with torch.no_grad():
        want, got = plain(x), fpn.body(x)
    assert torch.allclose(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    assert fuse_frozen_bn(fpn.body) == 0  # idempotent


def test_gradient_reaches_a_trainable_fused_convolution():
    block = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=True), FrozenBatchNorm2d(4), nn.ReLU())
    block[1].running_var.fill_(4.0)
    ref = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=True), FrozenBatchNorm2d(4), nn.ReLU())
    ref.load_state_dict(block.state_dict())
    assert fuse_frozen_bn(block) == 1 and type(block) is FusedFrozenBN
    x = torch.rand(2, 3, 8, 8)
    block(x).sum().backward()
    ref(x).sum().backward()
    assert torch.allclose(block[0].weight.grad, ref[0].weight.grad, atol=1e-5)
    assert torch.allclose(block[0].bias.grad, ref[0].bias.grad, atol=1e-5)
