#!/usr/bin/env python3
"""PyTorch CPU time of the backbones today's methods run, the anchor `bench/methods-costs.sh`
puts beside `vgloc bench extract` (tract, onnxruntime) in one run on one machine.

The models are the originals with random weights (the speed does not depend on them):
DINOv2 ViT/14 built by the dinov2 checkout's own `vision_transformer.py` exactly as its hub
does (`dinov2/hub/backbones.py`: img_size 518, LayerScale 1.0, no block chunks), timed on
`forward_features` (the normed patch tokens MegaLoc, SALAD take; BoQ's skip of the final
norm changes nothing measurable); torchvision's ResNet-50 cut after layer3 (MixVPR, BoQ)
or after layer4 (CosPlace, EigenPlaces), in eval mode under `torch.inference_mode()`.

    python bench/torch_backbones.py --arch dinov2-vitb14 --size 322 322 --dinov2 DIR
    python bench/torch_backbones.py --arch resnet50-conv4 --size 320 320

Prints one JSON line: ms per image (mean, median, min over the timed runs), runs, threads,
parameters, torch's version and the process's peak RSS in MB.
"""

import argparse
import json
import resource
import sys
import time

import torch


def dinov2(size_name, registers, checkout):
    sys.path.insert(0, checkout)
    from dinov2.models import vision_transformer as vits  # the checkout's, not a copy

    build = {"s": vits.vit_small, "b": vits.vit_base, "l": vits.vit_large, "g": vits.vit_giant2}
    kwargs = dict(
        img_size=518,
        patch_size=14,
        init_values=1.0,
        ffn_layer="swiglufused" if size_name == "g" else "mlp",
        block_chunks=0,
        num_register_tokens=4 if registers else 0,
        interpolate_antialias=registers,
        interpolate_offset=0.0 if registers else 0.1,
    )
    model = build[size_name](**kwargs)
    return model, lambda x: model.forward_features(x)["x_norm_patchtokens"]


def resnet50(conv5):
    import torchvision

    net = torchvision.models.resnet50(weights=None)
    keep = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3"]
    if conv5:
        keep.append("layer4")
    model = torch.nn.Sequential(*[getattr(net, k) for k in keep])
    return model, model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arch", required=True,
                    help="dinov2-vit{s,b,l,g}14[-reg], resnet50-conv4 or resnet50-conv5")
    ap.add_argument("--size", type=int, nargs=2, required=True, metavar=("H", "W"))
    ap.add_argument("--dinov2", help="checkout of facebookresearch/dinov2 (DINOv2 archs)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds timed at least")
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    arch = args.arch
    if arch.startswith("dinov2-vit"):
        if not args.dinov2:
            sys.exit("--dinov2 DIR (a checkout of facebookresearch/dinov2) is needed for " + arch)
        rest = arch[len("dinov2-vit"):]
        model, run = dinov2(rest[0], rest.endswith("-reg"), args.dinov2)
    elif arch in ("resnet50-conv4", "resnet50-conv5"):
        model, run = resnet50(arch.endswith("conv5"))
    else:
        sys.exit(f"unknown --arch {arch}")
    model.eval()
    x = torch.randn(args.batch, 3, *args.size)
    secs = []
    with torch.inference_mode():
        run(x)  # warm-up, untimed
        t_end = time.perf_counter() + args.min_time
        while time.perf_counter() < t_end or len(secs) < 3:
            t0 = time.perf_counter()
            run(x)
            secs.append(time.perf_counter() - t0)
    ms = sorted(s * 1e3 / args.batch for s in secs)
    n = len(ms)
    print(json.dumps({
        "engine": "pytorch",
        "version": torch.__version__,
        "arch": arch,
        "size": args.size,
        "threads": args.threads,
        "batch": args.batch,
        "runs": n,
        "ms_per_image": sum(ms) / n,
        "ms_per_image_median": (ms[(n - 1) // 2] + ms[n // 2]) / 2,
        "ms_per_image_min": ms[0],
        "params": sum(p.numel() for p in model.parameters()),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }))


if __name__ == "__main__":
    main()
