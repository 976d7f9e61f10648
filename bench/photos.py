"""Real photos at network speed (BENCHMARKS.md, "Phone-size photos"): one running
`vgloc serve`, one picture in four files, timed round by round in one run.

    .venv-bench/bin/python bench/photos.py --url http://127.0.0.1:PORT --photo Q.jpg \
        --size 240 320 [--rounds 7]

From PHOTO: the picture pre-sized to the network input (JPEG, quality 90), and the same
picture at 4032x3024 (12 MP, upscaled bicubic with seeded sensor-like noise, sigma 6, so
that it compresses like a phone photo) as a baseline JPEG, a progressive JPEG (both quality
90) and a PNG. Each round posts every file to `/localize?k=1` (`hard_resize`) and times
Pillow on the baseline JPEG: `open` + `convert("RGB")` + bilinear `resize` to the input,
plain and with `Image.draft` first (libjpeg's DCT-domain scaling, the same 1/8 decode as
vgloc's). Prints medians over the rounds of the server's `timings_ms` and the ratios to
the pre-sized file: the request total, and decode + resize (`decode` plus the `extract`
time above the pre-sized file's) against Pillow's.
"""

import argparse
import io
import json
import statistics
import time
import urllib.request

import numpy as np
from PIL import Image


def post(url, data, ctype):
    req = urllib.request.Request(url + "/localize?k=1", data=data, headers={"Content-Type": ctype})
    t = time.perf_counter()
    with urllib.request.urlopen(req) as r:
        timings = json.load(r)["timings_ms"]
    timings["client"] = (time.perf_counter() - t) * 1e3
    return timings


def pillow(data, size, draft):
    t = time.perf_counter()
    im = Image.open(io.BytesIO(data))
    if draft:
        im.draft("RGB", (size[1], size[0]))
    im.convert("RGB").resize((size[1], size[0]), Image.BILINEAR)
    return (time.perf_counter() - t) * 1e3


def encode(img, fmt, **kw):
    out = io.BytesIO()
    img.save(out, fmt, **kw)
    return out.getvalue()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--photo", required=True)
    ap.add_argument("--size", type=int, nargs=2, default=[240, 320], help="network input H W")
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args()
    src = Image.open(a.photo).convert("RGB")
    big = np.asarray(src.resize((4032, 3024), Image.BICUBIC), dtype=np.float32)
    big += np.random.default_rng(0).normal(0.0, 6.0, big.shape).astype(np.float32)
    big = Image.fromarray(np.clip(big, 0, 255).astype(np.uint8))
    files = {
        "pre-sized JPEG": (encode(src.resize((a.size[1], a.size[0]), Image.BICUBIC), "JPEG", quality=90), "image/jpeg"),
        "12 MP baseline JPEG": (encode(big, "JPEG", quality=90), "image/jpeg"),
        "12 MP progressive JPEG": (encode(big, "JPEG", quality=90, progressive=True), "image/jpeg"),
        "12 MP PNG": (encode(big, "PNG"), "image/png"),
    }
    for data, ctype in files.values():  # warm-up
        post(a.url, data, ctype)
    rows = {name: [] for name in files}
    pil = {"plain": [], "draft": []}
    for _ in range(a.rounds):
        base = files["12 MP baseline JPEG"][0]
        pil["plain"].append(pillow(base, a.size, False))
        pil["draft"].append(pillow(base, a.size, True))
        for name, (data, ctype) in files.items():
            rows[name].append(post(a.url, data, ctype))
    med = {n: {k: statistics.median(t[k] for t in ts) for k in ts[0]} for n, ts in rows.items()}
    pm = {k: statistics.median(v) for k, v in pil.items()}
    small = med["pre-sized JPEG"]
    print(f"one server, {a.rounds} rounds, network input {a.size[0]}x{a.size[1]} (hard_resize); medians in ms")
    print(f"{'file':24} {'MB':>6} {'decode':>8} {'extract':>8} {'total':>8} {'client':>8} {'total / pre-sized':>18} {'decode+resize':>14}")
    prep = {}
    for name, m in med.items():
        prep[name] = m["decode"] + m["extract"] - small["extract"]
        print(f"{name:24} {len(files[name][0]) / 1e6:6.2f} {m['decode']:8.1f} {m['extract']:8.1f} {m['total']:8.1f} "
              f"{m['client']:8.1f} {m['total'] / small['total']:17.2f}x {prep[name]:14.1f}")
    base = prep["12 MP baseline JPEG"]
    print(f"Pillow on the baseline JPEG: decode + resize {pm['plain']:.1f}, with draft {pm['draft']:.1f}")
    print(f"vgloc decode + resize of the baseline JPEG against Pillow (> 1: vgloc faster): "
          f"{pm['plain'] / base:.2f} (plain), {pm['draft'] / base:.2f} (draft)")
    print(json.dumps({"vgloc": med, "pillow": pm}))


if __name__ == "__main__":
    main()
