#!/usr/bin/env python3
"""End-to-end parity fixtures for `vgloc models import` (issue 34 item 4): each method's
whole model (backbone + head) built by its ORIGINAL code from a checkout given on the
command line (nothing of it is copied into vgloc), at small test sizes, with seeded random
weights, saved in the method's own file format under its own names, and run on fixed
inputs. `tests/models/method_parity.rs` imports each file with vgloc and compares the
descriptors (tract and onnxruntime) within 1e-4.

    PYTHONPATH=/path/to/torchvision python bench/parity/methods.py \
        --dinov2 DIR --boq DIR --salad DIR --megaloc DIR --mixvpr DIR --cosplace DIR \
        --out tests/fixtures/methods

What runs where:
  boq-dinov2    Bag-of-Queries hubconf.VPRModel(backbones.DinoV2(), boq.BoQ(...)); DinoV2's
                `torch.hub.load('facebookresearch/dinov2', ...)` answered with a small
                dinov2 `DinoVisionTransformer` built as dinov2/hub/backbones.py builds the
                hub models (init_values 1.0, block_chunks 0), a plain state dict (.pth).
  boq-resnet50  the same with backbones.ResNet, whose torchvision constructor is answered
                with bench/parity/resnet50.py's narrow ResNet-50 (widths / 32).
  salad         salad's VPRModel as hubconf.dinov2_salad builds it (the hub's
                backbone_args: 4 trainable blocks, norm, class token), the same small
                DINOv2; saved as a Lightning checkpoint {"state_dict": ...} (.ckpt).
  megaloc       MegaLoc's megaloc_model.MegaLoc with its own DINOv2 class at small sizes,
                saved with safetensors (.safetensors).
  mixvpr        MixVPR's models/backbones/resnet.py ResNet (layer4 cropped) and
                models/aggregators/mixvpr.py MixVPR under main.VPRModel's names, the narrow
                ResNet-50 for torchvision's; a Lightning checkpoint (.ckpt), one size (its
                row projection is made for one map size).
  cosplace      CosPlace's cosplace_model/cosplace_network.py GeoLocalizationNet on the
                narrow ResNet-50 (its table of last-conv channels told 64), a .pth.

The input of every run is x[c, h, w] = sin(0.37 c + 0.11 h + 0.07 w) (already normalised:
no mean/std), at a square and a non-square size, both multiples of 14 (MegaLoc's rounding
of other sizes is a resize before the network, tested apart in tests/models/input_fit.rs).
Small sizes: DINOv2 32 wide, 2 blocks, 2 heads (16 channels each: the import is told
`--heads 2`, the published models' 64-channel heads being the default), a 7×7 position
grid (img_size 98) that every input resizes.

With --published (only --dinov2, --boq, --salad needed; --megaloc adds MegaLoc, 1 GB more)
BoQ-DINOv2 and SALAD are built at their published sizes (the hub's ViT-B/14: 12 heads,
37×37 grid; the hubs' head sizes; MegaLoc() as it is) and run at 322×322 and 224×308, into
a folder of the same layout that
`VGLOC_METHOD_PARITY_PUBLISHED=DIR cargo test --release --test models method_parity` checks
(about 0.7 GB: not committed).
"""

import argparse
import functools
import importlib
import json
import math
import os
import subprocess
import sys
import types

import numpy as np
import torch
from torch import nn

torch.set_num_threads(1)
HERE = os.path.dirname(os.path.abspath(__file__))
SIZES = [(56, 56), (42, 70)]
SEED = 20261225


def load_file(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


heads = load_file("parity_heads", os.path.join(HERE, "heads.py"))
resnet50 = load_file("parity_resnet50", os.path.join(HERE, "resnet50.py"))


def commit_of(directory, name, args):
    repo = "dinov2" if name == "dinov2" else name.split("_")[0]
    given = getattr(args, f"{repo}_commit", None)
    if given:
        return given
    try:
        return subprocess.check_output(
            ["git", "-C", directory, "rev-parse", "HEAD"], stderr=subprocess.DEVNULL, text=True
        ).strip()
    except Exception:
        return None


def the_input(h, w):
    return resnet50.the_input(h, w)


def small_dino(dinov2_dir, published=False):
    """A small DINOv2 as dinov2/hub/backbones.py builds the hub's (init_values=1.0,
    block_chunks=0, MemEffAttention blocks), 32 wide, 2 blocks, 2 heads, img_size 98; or
    with `published` the hub's own ViT-B/14 (dinov2_vitb14, pretrained=False)."""
    if dinov2_dir not in sys.path:
        sys.path.insert(0, dinov2_dir)
    if published:
        from dinov2.hub.backbones import dinov2_vitb14
        return dinov2_vitb14(pretrained=False)
    from dinov2.layers import MemEffAttention
    from dinov2.models.vision_transformer import Block, DinoVisionTransformer

    return DinoVisionTransformer(
        img_size=98, patch_size=14, embed_dim=32, depth=2, num_heads=2, mlp_ratio=4,
        block_fn=functools.partial(Block, attn_class=MemEffAttention), init_values=1.0,
        block_chunks=0, num_register_tokens=0, interpolate_antialias=False,
        interpolate_offset=0.1,
    )


def hub_answering(model_fn):
    """torch.hub.load answered with model_fn() (no network here): the originals load
    DINOv2 from the hub in their constructors."""
    def load(repo, name, *a, **k):
        assert repo == "facebookresearch/dinov2", repo
        return model_fn()
    return load


def randomize(model, seed, backbone=None, special=None):
    """heads.fill_params over everything (`special`: its constants by name), LayerScale
    gammas 0.3-0.8 (not ~0.1, so the blocks matter), and resnet50.py's init for a ResNet
    `backbone` module."""
    heads.fill_params(model, seed, special)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(".gamma"):
                p.copy_(0.3 + 0.5 * torch.rand(p.shape, generator=g))
    if backbone is not None:
        resnet50.build(backbone)
    return model.eval()


def sizes_of(args):
    return [(322, 322), (224, 308)] if args.published else SIZES


def run(model, call, sizes=SIZES):
    out = []
    with torch.no_grad():
        for h, w in sizes:
            out.append({"size": [h, w], "descriptor": call(model, the_input(h, w))[0].tolist()})
    return out


def boq(args, backbone_kind):
    sys.path.insert(0, os.path.join(args.boq, "src"))
    sys.path.insert(0, args.boq)
    hub = load_file("boq_hubconf", os.path.join(args.boq, "hubconf.py"))
    backbones = sys.modules["backbones"]
    real = torch.hub.load
    try:
        if backbone_kind == "dinov2":
            torch.hub.load = hub_answering(lambda: small_dino(args.dinov2, args.published))
            bb = backbones.DinoV2(backbone_name="dinov2_vitb14", unfreeze_n_blocks=2)
            cnn = None
        else:
            narrow = lambda weights=None: resnet50.narrow_resnet50(32)
            backbones.ResNet.AVAILABLE_MODELS = dict(backbones.ResNet.AVAILABLE_MODELS, resnet50=narrow)
            bb = backbones.ResNet(backbone_name="resnet50", pretrained=False, crop_last_block=True)
            cnn = bb.net
    finally:
        torch.hub.load = real
    cfg = {"proj_channels": 64, "num_queries": 4, "num_layers": 1, "row_dim": 4}
    if args.published:  # hubconf.get_trained_boq's
        cfg = {"proj_channels": 384, "num_queries": 64, "num_layers": 2, "row_dim": 32}
    agg = sys.modules["boq"].BoQ(in_channels=bb.out_channels, **cfg)
    model = randomize(hub.VPRModel(backbone=bb, aggregator=agg), 11 if cnn is None else 12, cnn)
    sizes = sizes_of(args) if cnn is None else [(64, 96), (48, 48)]
    name = f"boq_{backbone_kind}"
    path = os.path.join(args.out, f"{name}.pth")
    torch.save(model.state_dict(), path)
    cases = []
    with torch.no_grad():
        for h, w in sizes:
            cases.append({"size": [h, w], "descriptor": model(the_input(h, w))[0][0].tolist()})
    return name, path, args.boq, cases, cfg


def salad(args):
    sys.path.insert(0, args.salad)
    stubs = []
    for n in ("faiss",):  # imported by utils.validation only, which the forward does not use
        try:
            importlib.import_module(n)
        except ImportError:
            sys.modules[n] = types.ModuleType(n)
            stubs.append(n)
    hub = load_file("salad_hubconf", os.path.join(args.salad, "hubconf.py"))
    real = torch.hub.load
    try:
        torch.hub.load = hub_answering(lambda: small_dino(args.dinov2, args.published))
        agg = {"num_channels": 32, "num_clusters": 8, "cluster_dim": 8, "token_dim": 8}
        if args.published:  # hubconf.dinov2_salad's
            agg = {"num_channels": 768, "num_clusters": 64, "cluster_dim": 128, "token_dim": 256}
        # hubconf.dinov2_salad's VPRModel, without its download (which it runs even
        # with pretrained=False).
        model = hub.VPRModel(backbone_arch="dinov2_vitb14",
                             backbone_config={"num_trainable_blocks": 4, "return_token": True,
                                              "norm_layer": True},
                             agg_arch="SALAD", agg_config=agg)
    finally:
        torch.hub.load = real
    # DINOv2.num_channels comes from its table of the published widths (768 for ViT-B).
    model.backbone.num_channels = agg["num_channels"]
    model = randomize(model, 13)
    with torch.no_grad():
        model.aggregator.dust_bin.fill_(0.7)
    path = os.path.join(args.out, "salad.ckpt")
    torch.save({"state_dict": model.state_dict(), "epoch": 0}, path)
    return "salad", path, args.salad, run(model, lambda m, x: m(x), sizes_of(args)), agg


def megaloc(args):
    mod = load_file("megaloc_model", os.path.join(args.megaloc, "megaloc_model.py"))
    real = mod.DINOv2
    if not args.published:
        mod.DINOv2 = functools.partial(real, image_size=98, embed_dim=32, depth=2, num_heads=2)
    try:
        cfg = {"feat_dim": 24, "num_clusters": 8, "cluster_dim": 8, "token_dim": 8, "mlp_dim": 32}
        model = mod.MegaLoc(**({} if args.published else cfg))
    finally:
        mod.DINOv2 = real
    model = randomize(model, 14)
    with torch.no_grad():
        model.aggregator.agg.dust_bin.fill_(0.7)
    from safetensors.torch import save_file
    path = os.path.join(args.out, "megaloc.safetensors")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, path)
    return "megaloc", path, args.megaloc, run(model, lambda m, x: m(x), sizes_of(args)), cfg


def narrow_torchvision_resnet50(weights=None):
    """bench/parity/resnet50.py's narrow ResNet-50 with torchvision's avgpool and fc
    children, which the originals drop by position."""
    assert weights is None, weights
    m = resnet50.narrow_resnet50(32)
    m.avgpool, m.fc = nn.AdaptiveAvgPool2d(1), nn.Linear(64, 10)
    return m


class VPRModel(nn.Module):
    """MixVPR's main.VPRModel as far as its state dict and forward go (backbone, then
    aggregator): main.py itself imports the GSV-Cities data module and Lightning's trainer."""

    def __init__(self, backbone, aggregator):
        super().__init__()
        self.backbone, self.aggregator = backbone, aggregator

    def forward(self, x):
        return self.aggregator(self.backbone(x))


def mixvpr(args):
    import torchvision
    res = load_file("mixvpr_resnet", os.path.join(args.mixvpr, "models/backbones/resnet.py"))
    agg = load_file("mixvpr_agg", os.path.join(args.mixvpr, "models/aggregators/mixvpr.py"))
    real = torchvision.models.resnet50
    torchvision.models.resnet50 = narrow_torchvision_resnet50
    try:
        bb = res.ResNet(model_name="resnet50", pretrained=False, layers_to_freeze=2,
                        layers_to_crop=[4])
    finally:
        torchvision.models.resnet50 = real
    cfg = {"in_channels": 32, "in_h": 4, "in_w": 6, "out_channels": 8, "mix_depth": 2,
           "mlp_ratio": 1, "out_rows": 2}
    model = randomize(VPRModel(bb, agg.MixVPR(**cfg)), 15, bb.model)
    path = os.path.join(args.out, "mixvpr.ckpt")
    torch.save({"state_dict": model.state_dict(), "epoch": 0}, path)
    cases = []
    with torch.no_grad():
        cases.append({"size": [64, 96], "descriptor": model(the_input(64, 96))[0].tolist()})
    return "mixvpr", path, args.mixvpr, cases, cfg


def cosplace(args):
    import torchvision
    sys.path.insert(0, args.cosplace)
    net = importlib.import_module("cosplace_model.cosplace_network")
    real = torchvision.models.resnet50
    torchvision.models.resnet50 = narrow_torchvision_resnet50
    net.CHANNELS_NUM_IN_LAST_CONV["ResNet50"] = 64  # the narrow ResNet's layer4
    try:
        # CosPlace asks for weights=ResNet50_Weights.DEFAULT; the narrow model has none.
        net.get_pretrained_torchvision_model = lambda name: narrow_torchvision_resnet50()
        model = net.GeoLocalizationNet("ResNet50", 8)
    finally:
        torchvision.models.resnet50 = real
    model = randomize(model, 16, model.backbone, {"aggregation.1.p": 2.5})
    path = os.path.join(args.out, "cosplace.pth")
    torch.save(model.state_dict(), path)
    cfg = {"backbone": "ResNet50", "fc_output_dim": 8}
    return "cosplace", path, args.cosplace, run(model, lambda m, x: m(x), [(64, 96), (48, 48)]), cfg


def main():
    ap = argparse.ArgumentParser()
    for r in ("dinov2", "boq", "salad", "megaloc", "mixvpr", "cosplace"):
        ap.add_argument(f"--{r}")
        ap.add_argument(f"--{r}-commit", help="the checkout's commit (a git archive has no .git)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--published", action="store_true",
                    help="only BoQ-DINOv2 and SALAD at their published sizes (ViT-B/14, 322x322 "
                    "and 224x308; about 0.7 GB, not committed)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(SEED)
    if args.published:
        made = [boq(args, "dinov2"), salad(args)] + ([megaloc(args)] if args.megaloc else [])
    else:
        made = [boq(args, "dinov2"), boq(args, "resnet50"), salad(args), megaloc(args),
                mixvpr(args), cosplace(args)]
    for name, path, source, cases, config in made:
        doc = {
            "method": name.replace("_", "-"),
            "checkpoint": os.path.basename(path),
            "source": os.path.basename(os.path.normpath(source)),
            "commit": commit_of(source, name, args),
            "dinov2_commit": commit_of(args.dinov2, "dinov2", args),
            "torch": torch.__version__,
            # DINOv2's heads for the import: the tensors do not give them (None: published).
            "heads": 2 if name in ("boq_dinov2", "salad", "megaloc") and not args.published
            else None,
            "formula": "sin(0.37 c + 0.11 h + 0.07 w)",
            "config": config,
            "cases": cases,
        }
        with open(os.path.join(args.out, f"{name}.json"), "w") as f:
            json.dump(doc, f)
        size = os.path.getsize(path) + os.path.getsize(os.path.join(args.out, f"{name}.json"))
        print(f"{name}: {path} ({size // 1024} KB with its fixture), "
              f"{len(cases[0]['descriptor'])}-d, sizes {[c['size'] for c in cases]}")


if __name__ == "__main__":
    main()
