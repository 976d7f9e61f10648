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


def median(xs):
    xs = sorted(xs)
    n = len(xs)
    return (xs[(n - 1) // 2] + xs[n // 2]) / 2


def rounds(d, run, engine):
    """The files of each round of `engine` on `run`, in round order."""
    out, r = [], 1
    while os.path.exists(os.path.join(d, f"{run}.{engine}.r{r}.json")):
        out.append(f"{run}.{engine}.r{r}")
        r += 1
    if not out:
        sys.exit(f"no {run}.{engine}.r1.json in {d}")
    return out


def vgloc_ms(d, run, engine):
    """Median over rounds of each round's median ms per image (single stream); peak RSS."""
    ms, rss, name = [], [], engine
    for base in rounds(d, run, engine):
        report = load(d, base + ".json")
        row = [r for r in report["rows"] if r["streams"] == 1][0]
        ms.append(row["ms_per_batch_median"] / report["batch"])
        name = row["engine"]
        with open(os.path.join(d, base + ".rss")) as f:
            rss.append(int(f.read().split()[-1]) / 1024)
    return median(ms), max(rss), name


def torch_ms(d, run):
    reports = [load(d, base + ".json") for base in rounds(d, run, "torch")]
    return (median([t["ms_per_image_median"] for t in reports]),
            max(t["peak_rss_mb"] for t in reports), reports[0]["version"])


def main():
    d = sys.argv[1]
    print("| method | backbone at the method's size | GFLOPs (backbone + head) | params (backbone + head) "
          "| dim | DB MB / 1M images, f32 / PQ64 | ms/image tract | onnxruntime | PyTorch CPU "
          "| onnxruntime ÷ PyTorch | peak RSS MB tract / ort / PyTorch |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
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
        tract, tract_rss, _ = vgloc_ms(d, run, "tract")
        ort, ort_rss, _ = vgloc_ms(d, run, "onnxruntime")
        torch, torch_rss, _ = torch_ms(d, run)
        h, w = info["input_shape"][2:]
        print(
            f"| {label} | {run.rsplit('-', 1)[0]} {h}×{w} | {info['flops'] / 1e9:.1f} + {hf / 1e9:.2f} "
            f"| {info['params'] / 1e6:.1f} M + {hp / 1e6:.2f} M | {dim} "
            f"| {dim * 4:,} / {PQ_BYTES} | {tract:.0f} | {ort:.0f} | {torch:.0f} "
            f"| {ort / torch:.2f} | {tract_rss:.0f} / {ort_rss:.0f} / {torch_rss:.0f} |"
        )


if __name__ == "__main__":
    main()
