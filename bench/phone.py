"""Phone-size photos: what decoding and resizing a 12 MP JPEG costs in vgloc's service
against Pillow, the peer a Python service would use (BENCHMARKS.md, headline table).

    .venv-bench/bin/python bench/phone.py --url http://127.0.0.1:PORT --photo CITY_QUERY.jpg \
        --size 240 320 [--rounds 7]

Makes a 4032x3024 baseline JPEG (quality 90) from PHOTO (upscaled, bicubic, with sensor-like
noise so that it compresses like a real phone photo, about 3 MB) and the same picture
pre-sized to the network input; then, interleaved round by round: Pillow decode +
convert + resize to the input (bilinear, as `hard_resize`), Pillow with `Image.draft`
(libjpeg's DCT scaling) first, and `POST /localize` of each file to the running server,
whose `timings_ms` split decode / extract. Prints medians over the rounds.
"""

import argparse
import io
import json
import statistics
import time
import urllib.request

import numpy as np
from PIL import Image


def post(url, data):
    req = urllib.request.Request(url + "/localize?k=1", data=data, headers={"Content-Type": "image/jpeg"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)["timings_ms"]


def pillow(data, size, draft):
    t = time.perf_counter()
    im = Image.open(io.BytesIO(data))
    if draft:
        im.draft("RGB", (size[1], size[0]))
    im = im.convert("RGB").resize((size[1], size[0]), Image.BILINEAR)
    return (time.perf_counter() - t) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--photo", required=True)
    ap.add_argument("--size", type=int, nargs=2, default=[240, 320])
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args()
    src = Image.open(a.photo).convert("RGB")
    big = np.asarray(src.resize((4032, 3024), Image.BICUBIC), dtype=np.float32)
    # Fine-grained noise (sigma 6 of 255, seeded): an upscaled frame alone is far smoother
    # than a camera's, and a JPEG's decoding cost grows with what its blocks hold.
    big += np.random.default_rng(0).normal(0.0, 6.0, big.shape).astype(np.float32)
    out = io.BytesIO()
    Image.fromarray(np.clip(big, 0, 255).astype(np.uint8)).save(out, "JPEG", quality=90)
    phone = out.getvalue()
    out = io.BytesIO()
    src.resize((a.size[1], a.size[0]), Image.BICUBIC).save(out, "JPEG", quality=90)
    small = out.getvalue()
    post(a.url, phone)  # warm-up: the server sizes its pipeline once per input size
    post(a.url, small)
    rows = {k: [] for k in ["pil", "pil_draft", "vg_phone_decode", "vg_phone_extract",
                            "vg_phone_total", "vg_small_decode", "vg_small_extract", "vg_small_total"]}
    for _ in range(a.rounds):
        rows["pil"].append(pillow(phone, a.size, False))
        rows["pil_draft"].append(pillow(phone, a.size, True))
        for name, data in [("phone", phone), ("small", small)]:
            t = post(a.url, data)
            rows[f"vg_{name}_decode"].append(t["decode"])
            rows[f"vg_{name}_extract"].append(t["extract"])
            rows[f"vg_{name}_total"].append(t["total"])
    m = {k: statistics.median(v) for k, v in rows.items()}
    # What the size costs vgloc: decoding plus the extract time above the pre-sized file's.
    vg_prep = m["vg_phone_decode"] + m["vg_phone_extract"] - m["vg_small_extract"]
    print(f"12 MP JPEG ({len(phone) / 1e6:.1f} MB) to {a.size[0]}x{a.size[1]}, medians of {a.rounds} rounds:")
    print(f"  Pillow decode + resize            {m['pil']:8.1f} ms")
    print(f"  Pillow with draft (DCT scaling)   {m['pil_draft']:8.1f} ms")
    print(f"  vgloc decode + resize             {vg_prep:8.1f} ms  (decode {m['vg_phone_decode']:.1f}, "
          f"extract {m['vg_phone_extract']:.1f} vs {m['vg_small_extract']:.1f} pre-sized)")
    print(f"  vgloc request total               {m['vg_phone_total']:8.1f} ms  (pre-sized: {m['vg_small_total']:.1f})")
    print(f"  ratio Pillow / vgloc: {m['pil'] / vg_prep:.2f} (plain), {m['pil_draft'] / vg_prep:.2f} (draft)")
    print(json.dumps(m))


if __name__ == "__main__":
    main()
