#!/usr/bin/env python3
"""Export a PyTorch visual geo-localization model to ONNX + the vgloc sidecar JSON.

Optional tooling: needs torch (and torchvision for the built-in presets); vgloc itself and its
tests never run it. The result is NAME.onnx (input `input`, N×3×H×W float, output `output`)
and NAME.json next to it:

    {"name": ..., "preprocess": {"height", "width", "mean", "std", "channel_order"},
     "output": "feature_map" | "descriptor", "channels": C, "stride": S | null,
     "provenance": ..., "weights_sha256": ...}

Examples:

  # A DVGB (deep-visual-geo-localization-benchmark) checkpoint, ResNet-18 conv4 + NetVLAD:
  python models/export_torch.py dvgb --checkpoint logs/.../best_model.pth \
      --backbone resnet18conv4 --aggregation netvlad --out models/dvgb-r18-netvlad.onnx
  # ... or only its backbone (vgloc then aggregates the feature map itself):
  python models/export_torch.py dvgb --checkpoint best_model.pth --backbone resnet18conv4 \
      --aggregation netvlad --backbone-only --out models/dvgb-r18.onnx
  # CosPlace from torch.hub (a global descriptor):
  python models/export_torch.py cosplace --backbone ResNet50 --dim 2048 --out models/cosplace-r50.onnx
  # torchvision ImageNet backbones:
  python models/export_torch.py torchvision --arch resnet50 --cut conv4 --out models/r50-conv4.onnx
  # Anything else: a Python factory `module_file.py:function` returning an nn.Module:
  python models/export_torch.py module --factory my_net.py:build --checkpoint ckpt.pth --out models/mine.onnx
"""
import argparse
import hashlib
import importlib.util
import json
import os
import sys

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])


class L2Norm(nn.Module):
    def forward(self, x):
        return F.normalize(x, p=2, dim=1)


class GeM(nn.Module):
    """DVGB's GeM (parameter `p`)."""

    def __init__(self, p=3.0, eps=1e-6):
        super().__init__()
        self.p, self.eps = nn.Parameter(torch.ones(1) * p), eps

    def forward(self, x):
        return F.avg_pool2d(x.clamp(min=self.eps).pow(self.p), (x.size(-2), x.size(-1))).pow(1.0 / self.p)


class NetVLAD(nn.Module):
    """DVGB's NetVLAD (parameters `conv.weight`, `centroids`), vectorised."""

    def __init__(self, clusters=64, dim=256):
        super().__init__()
        self.conv = nn.Conv2d(dim, clusters, kernel_size=(1, 1), bias=False)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    def forward(self, x):
        n, d = x.shape[:2]
        x = F.normalize(x, p=2, dim=1)
        assign = F.softmax(self.conv(x).flatten(2), dim=1)  # N×K×HW
        flat = x.flatten(2)  # N×D×HW
        vlad = torch.einsum("nkl,ndl->nkd", assign, flat) - assign.sum(-1).unsqueeze(-1) * self.centroids
        vlad = F.normalize(vlad, p=2, dim=2).reshape(n, -1)
        return F.normalize(vlad, p=2, dim=1)


class Flatten(nn.Module):
    def forward(self, x):
        return x[:, :, 0, 0]


def torchvision_backbone(arch, cut, pretrained):
    import torchvision

    weights = "DEFAULT" if pretrained else None
    if arch == "vgg16":
        # DVGB: features[:-2], without the last ReLU and max pool.
        return nn.Sequential(*list(torchvision.models.vgg16(weights=weights).features.children())[:-2]), 16
    net = getattr(torchvision.models, arch)(weights=weights)
    keep = {"conv4": -3, "conv5": -2}[cut]
    return nn.Sequential(*list(net.children())[:keep]), 16 if cut == "conv4" else 32


def load_state_dict(path):
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    for key in ("model_state_dict", "state_dict", "model"):
        if isinstance(ckpt, dict) and key in ckpt and isinstance(ckpt[key], dict):
            ckpt = ckpt[key]
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in ckpt.items()}


def build(a):
    """Returns (model, output kind, stride, mean/std, provenance)."""
    if a.kind == "torchvision":
        net, stride = torchvision_backbone(a.arch, a.cut, a.checkpoint is None)
        if a.checkpoint:
            net.load_state_dict(load_state_dict(a.checkpoint), strict=False)
        return net, "feature_map", stride, IMAGENET, f"torchvision {a.arch} {a.cut}"
    if a.kind == "dvgb":
        arch, cut = (a.backbone, None) if a.backbone == "vgg16" else (a.backbone[:-5], a.backbone[-5:])
        backbone, stride = torchvision_backbone(arch, cut, False)
        dim = backbone(torch.ones(1, 3, 64, 64)).shape[1]
        if a.aggregation == "netvlad":
            agg = NetVLAD(a.netvlad_clusters, dim)
        else:  # GeM with DVGB's default --l2 before_pool
            agg = nn.Sequential(L2Norm(), GeM(), Flatten())
        net = nn.Sequential()
        net.add_module("backbone", backbone)
        net.add_module("aggregation", agg)
        missing, unexpected = net.load_state_dict(load_state_dict(a.checkpoint), strict=False)
        if missing or unexpected:
            sys.exit(f"checkpoint does not match {a.backbone}+{a.aggregation}: missing {missing[:5]}, unexpected {unexpected[:5]}")
        if a.backbone_only:
            return backbone, "feature_map", stride, IMAGENET, f"DVGB {a.backbone} backbone"
        return net, "descriptor", None, IMAGENET, f"DVGB {a.backbone}+{a.aggregation}"
    if a.kind == "cosplace":
        net = torch.hub.load("gmberton/cosplace", "get_trained_model", backbone=a.backbone, fc_output_dim=a.dim)
        return net, "descriptor", None, IMAGENET, f"CosPlace {a.backbone} {a.dim} (torch.hub gmberton/cosplace)"
    path, func = a.factory.rsplit(":", 1)
    spec = importlib.util.spec_from_file_location("factory", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    net = getattr(mod, func)()
    if a.checkpoint:
        net.load_state_dict(load_state_dict(a.checkpoint))
    return net, None, None, (a.mean, a.std), f"{a.factory}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=["dvgb", "cosplace", "torchvision", "module"])
    ap.add_argument("--out", required=True, help="NAME.onnx (the sidecar NAME.json is written next to it)")
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--checkpoint", help="state dict or training checkpoint (.pth)")
    ap.add_argument("--backbone", default="resnet18conv4", help="dvgb: resnet18conv4 ... vgg16; cosplace: ResNet50 ...")
    ap.add_argument("--aggregation", default="netvlad", choices=["netvlad", "gem"])
    ap.add_argument("--netvlad-clusters", type=int, default=64)
    ap.add_argument("--backbone-only", action="store_true", help="dvgb: export the feature map only")
    ap.add_argument("--dim", type=int, default=512, help="cosplace descriptor dimension")
    ap.add_argument("--arch", default="resnet18", help="torchvision: resnet18/50/101 or vgg16")
    ap.add_argument("--cut", default="conv4", choices=["conv4", "conv5"])
    ap.add_argument("--factory", help="module: file.py:function returning an nn.Module")
    ap.add_argument("--mean", type=float, nargs=3, default=IMAGENET[0])
    ap.add_argument("--std", type=float, nargs=3, default=IMAGENET[1])
    ap.add_argument("--bgr", action="store_true", help="the model expects BGR input")
    a = ap.parse_args()

    net, kind, stride, (mean, std), provenance = build(a)
    net.eval()
    dummy = torch.zeros(1, 3, a.height, a.width)
    with torch.no_grad():
        out = net(dummy)
    kind = kind or ("feature_map" if out.dim() == 4 else "descriptor")
    if kind == "feature_map" and stride is None:
        stride = a.height // out.shape[2]
    torch.onnx.export(net, dummy, a.out, input_names=["input"], output_names=["output"], opset_version=13,
                      dynamic_axes={"input": {0: "N"}, "output": {0: "N"}}, do_constant_folding=True)
    sha = None
    if a.checkpoint:
        with open(a.checkpoint, "rb") as f:
            sha = hashlib.sha256(f.read()).hexdigest()
    card = {
        "name": os.path.splitext(os.path.basename(a.out))[0],
        "preprocess": {"height": a.height, "width": a.width, "mean": list(mean), "std": list(std),
                       "channel_order": "bgr" if a.bgr else "rgb"},
        "output": kind,
        "channels": int(out.shape[1]),
        "stride": stride,
        "provenance": provenance + (f", checkpoint {os.path.basename(a.checkpoint)}" if a.checkpoint else ""),
        "weights_sha256": sha,
    }
    with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
        json.dump(card, f, indent=2)
        f.write("\n")
    print(f"wrote {a.out}: output {list(out.shape)} ({kind})")


if __name__ == "__main__":
    main()
