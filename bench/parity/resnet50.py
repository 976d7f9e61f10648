#!/usr/bin/env python3
"""ResNet-50 as torchvision builds it, against vgloc's resnet50-conv4 / resnet50-conv5 (issue
34 item 2). torchvision's own classes run here (its Bottleneck blocks and
ResNet._make_layer, or torchvision.models.resnet50); nothing of it is copied into vgloc.

The input of every case is x[c, h, w] = sin(0.37 c + 0.11 h + 0.07 w) (no preprocessing), so
the Rust side rebuilds it from the formula. Batch norms get random statistics (γ, β, running
mean and variance) so that vgloc's folding of them is checked, and run in eval mode; each
block's last γ is 0.1-0.3, so that the maps stay in a range where 1e-4 is a real bound.

  tiny FIXTURES   torchvision's ResNet-50 with every width divided by 32 (the same names,
                  the same block counts [3, 4, 6, 3]; about 100 KB): FIXTURES/resnet50_w32.pth
                  and FIXTURES/resnet50_w32.json, the outputs after layer3 (as MixVPR and
                  BoQ cut it) and after layer4 (CosPlace, EigenPlaces) at 48×80. Checked by
                  `cargo test --release --lib resnet_parity`.
  full OUT        torchvision.models.resnet50() with random weights: OUT/resnet50.pth and the
                  outputs at 224×320 as OUT/conv4.f32, OUT/conv5.f32 (raw little-endian
                  float32, C × H × W),
                  checked by `VGLOC_RESNET50_PARITY=OUT cargo test --release --lib
                  resnet_parity` (25.6 M parameters: not committed).

    PYTHONPATH=/path/to/torchvision python bench/parity/resnet50.py tiny tests/fixtures/zoo
    python bench/parity/resnet50.py full /tmp/resnet50-parity
"""
import json
import os
import sys

import numpy as np
import torch
from torch import nn
from torchvision.models import resnet as tv

SEED = 20261225


def narrow_resnet50(div):
    """torchvision's ResNet-50 layout with every width divided by `div`, built from its
    Bottleneck and ResNet._make_layer (which read these attributes of `self`)."""
    m = nn.Module()
    m.inplanes, m.dilation, m.groups, m.base_width = 64 // div, 1, 1, 64
    m._norm_layer = nn.BatchNorm2d
    m.conv1 = nn.Conv2d(3, m.inplanes, kernel_size=7, stride=2, padding=3, bias=False)
    m.bn1 = nn.BatchNorm2d(m.inplanes)
    m.relu = nn.ReLU(inplace=True)
    m.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
    for i, (blocks, stride) in enumerate(zip([3, 4, 6, 3], [1, 2, 2, 2])):
        layer = tv.ResNet._make_layer(m, tv.Bottleneck, (64 << i) // div, blocks, stride)
        setattr(m, f"layer{i + 1}", layer)
    return m


def randomize_batch_norms(model, gen):
    for mod in model.modules():
        if isinstance(mod, nn.BatchNorm2d):
            c = mod.num_features
            mod.weight.data = torch.rand(c, generator=gen) + 0.5
            mod.bias.data = torch.randn(c, generator=gen) * 0.1
            mod.running_mean = torch.randn(c, generator=gen) * 0.1
            mod.running_var = torch.rand(c, generator=gen) + 0.5
    # Each residual branch's last norm small (as torchvision's zero_init_residual, but not
    # zero), so that 16 blocks of random weights keep the maps near 1-100, where an absolute
    # 1e-4 means something.
    for mod in model.modules():
        if isinstance(mod, tv.Bottleneck):
            mod.bn3.weight.data = torch.rand(mod.bn3.num_features, generator=gen) * 0.2 + 0.1


def features(m, x):
    """The maps after layer3 and after layer4 (MixVPR's and CosPlace's forward)."""
    x = m.maxpool(m.relu(m.bn1(m.conv1(x))))
    x = m.layer3(m.layer2(m.layer1(x)))
    return x, m.layer4(x)


def the_input(h, w):
    c, y, x = np.meshgrid(np.arange(3), np.arange(h), np.arange(w), indexing="ij")
    return torch.from_numpy(np.sin(0.37 * c + 0.11 * y + 0.07 * x).astype(np.float32))[None]


def build(model):
    gen = torch.Generator().manual_seed(SEED)
    for p in model.parameters():
        p.data = torch.randn(p.shape, generator=gen) * (2.0 / max(1, p[0].numel())) ** 0.5
    randomize_batch_norms(model, gen)
    return model.eval()


def tiny(out):
    torch.manual_seed(SEED)
    m = build(narrow_resnet50(32))
    h, w = 48, 80
    with torch.no_grad():
        c4, c5 = features(m, the_input(h, w))
    torch.save(m.state_dict(), os.path.join(out, "resnet50_w32.pth"))
    doc = {
        "input": [h, w],
        "formula": "sin(0.37 c + 0.11 h + 0.07 w)",
        "conv4": {"shape": list(c4.shape[1:]), "values": c4.flatten().tolist()},
        "conv5": {"shape": list(c5.shape[1:]), "values": c5.flatten().tolist()},
    }
    with open(os.path.join(out, "resnet50_w32.json"), "w") as f:
        json.dump(doc, f)


def full(out):
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(SEED)
    m = build(tv.resnet50())
    h, w = 224, 320
    with torch.no_grad():
        c4, c5 = features(m, the_input(h, w))
    torch.save(m.state_dict(), os.path.join(out, "resnet50.pth"))
    for name, t in (("conv4", c4), ("conv5", c5)):
        t[0].numpy().astype("<f4").tofile(os.path.join(out, f"{name}.f32"))
    with open(os.path.join(out, "input.json"), "w") as f:
        json.dump({"input": [h, w], "conv4": list(c4.shape[1:]), "conv5": list(c5.shape[1:])}, f)


if __name__ == "__main__":
    {"tiny": tiny, "full": full}[sys.argv[1]](sys.argv[2])
