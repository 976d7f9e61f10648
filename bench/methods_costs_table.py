#!/usr/bin/env python3
"""The Markdown table of bench/methods-costs.sh from the files it wrote in DIR."""

import json
import os
import sys

# method, backbone run, how vgloc's head was sized, head for a GeM-FC given by formula
METHODS = [
    ("MegaLoc", "megaloc", "dinov2-vitb14-322x322"),
    ("SALAD", "salad", "dinov2-vitb14-322x322"),
    ("BoQ (DINOv2)", "boq-dinov2", "dinov2-vitb14-322x322"),
    ("BoQ (ResNet-50)", "boq-resnet50", "resnet50-conv4-384x384"),
    ("MixVPR", "mixvpr", "resnet50-conv4-320x320"),
    ("CosPlace / EigenPlaces (2048-d)", "cosplace", "resnet50-conv5-480x640"),
]
PQ_BYTES = 64  # PQ64: 64 one-byte codes per image


def load(d, name):
    with open(os.path.join(d, name)) as f:
        return json.load(f)


def median_ms(report):
    rows = [r for r in report["rows"] if r["streams"] == 1]
    return rows[0]["ms_per_image_median"], rows[0]["engine"]


def rss_mb(d, name):
    with open(os.path.join(d, name)) as f:
        return int(f.read().split()[-1]) / 1024


def main():
    d = sys.argv[1]
    print("| method | backbone at the method's size | GFLOPs (backbone + head) | params (backbone + head) "
          "| dim | DB MB / 1M images, f32 / PQ64 | ms/image tract | onnxruntime | PyTorch CPU "
          "| peak RSS MB tract / ort / PyTorch |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, method, run in METHODS:
        info = load(d, f"{run}.info.json")
        ev = load(d, f"{method}.eval.json")
        dim = ev["descriptor_dim"]
        head = ev["cost"].get("head") or {}
        hp, hf = head.get("params", 0), head.get("flops", 0)
        if method == "cosplace":
            # GeM-FC 2048 → 2048 (vgloc's `gem` has no FC outside a trained head): p, W, b.
            c = info["output_shape"][1]
            hp, hf, dim = 1 + c * 2048 + 2048, 2 * c * 2048, 2048
        tract, _ = median_ms(load(d, f"{run}.tract.json"))
        ort, engine = median_ms(load(d, f"{run}.onnxruntime.json"))
        torch = load(d, f"{run}.torch.json")
        h, w = info["input_shape"][2:]
        print(
            f"| {label} | {run.rsplit('-', 1)[0]} {h}×{w} | {info['flops'] / 1e9:.1f} + {hf / 1e9:.2f} "
            f"| {info['params'] / 1e6:.1f} M + {hp / 1e6:.2f} M | {dim} "
            f"| {dim * 4:,} / {PQ_BYTES} | {tract:.0f} | {ort:.0f} ({engine}) "
            f"| {torch['ms_per_image_median']:.0f} | {rss_mb(d, f'{run}.tract.rss'):.0f} / "
            f"{rss_mb(d, f'{run}.onnxruntime.rss'):.0f} / {torch['peak_rss_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
