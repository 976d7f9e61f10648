#!/usr/bin/env python3
"""Progressive JPEG scan bombs against a running `vgloc serve` (issue 35; numbers in
RELIABILITY.md, "Hostile JPEGs"). Run by bench/scan-bombs.sh, which starts the servers.

  scan_bombs.py refuse URL PHOTO          the 422 of a 20,000-scan bomb, three at once
                                          beside a normal photo, and a 12 MP progressive photo
  scan_bombs.py timeout URL PID PHOTO     with the scan limit raised: three bombs time out,
                                          the server's CPU after the 504s (from /proc/PID)

A bomb is a flat grey 2048 x 2048 progressive JPEG (Pillow / libjpeg's progression) with its
last scan repeated: every scan walks all 65,536 blocks again, a few dozen bytes each.
"""
import io
import json
import os
import statistics
import sys
import threading
import time
import urllib.error
import urllib.request

from PIL import Image


def progressive(img, quality=90):
    out = io.BytesIO()
    img.save(out, "JPEG", quality=quality, progressive=True)
    return out.getvalue()


def scans(b):
    """Byte ranges (tables before the SOS .. end of entropy-coded data) of each scan."""
    out, i, tables = [], 2, None
    while i + 4 <= len(b):
        m = b[i + 1]
        if m == 0xD9:
            break
        n = int.from_bytes(b[i + 2:i + 4], "big")
        start, i = i, i + 2 + n
        if m == 0xC4:
            tables = start if tables is None else tables
        elif m == 0xDA:
            while not (b[i] == 0xFF and b[i + 1] != 0 and not 0xD0 <= b[i + 1] <= 0xD7):
                i += 1
            out.append((start if tables is None else tables, i))
            tables = None
        else:
            tables = None
    return out


def bomb(total, side=2048):
    b = progressive(Image.new("L", (side, side), 128))
    s = scans(b)
    a, e = s[-1]
    return b[:e] + b[a:e] * (total - len(s)) + b[e:]


def post(url, body):
    req = urllib.request.Request(url + "/localize", data=body,
                                 headers={"Content-Type": "image/jpeg"})
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            status, text = r.status, r.read()
    except urllib.error.HTTPError as e:
        status, text = e.code, e.read()
    return status, (time.perf_counter() - t) * 1e3, text


def median_ms(url, body, n=15):
    times = []
    for _ in range(n):
        status, ms, text = post(url, body)
        assert status == 200, text
        times.append(ms)
    return statistics.median(times)


def in_parallel(url, bodies, during=None):
    """Posts `bodies` at once; `during()` runs once they are in flight."""
    out = [None] * len(bodies)

    def run(i):
        out[i] = post(url, bodies[i])

    ts = [threading.Thread(target=run, args=(i,)) for i in range(len(bodies))]
    for t in ts:
        t.start()
    time.sleep(0.3)
    extra = during() if during else None
    for t in ts:
        t.join()
    return out, extra


def in_parallel_now(url, bodies, photo):
    """Posts `bodies` and `photo` at the same moment; the photo's latency."""
    out, got = [None] * len(bodies), {}
    go = threading.Barrier(len(bodies) + 1)

    def run(i):
        go.wait()
        out[i] = post(url, bodies[i])

    ts = [threading.Thread(target=run, args=(i,)) for i in range(len(bodies))]
    for t in ts:
        t.start()
    go.wait()
    status, got["ms"], text = post(url, photo)
    assert status == 200, text
    for t in ts:
        t.join()
    return out, got["ms"]


def cpu_s(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def refuse(url, photo_path):
    photo = open(photo_path, "rb").read()
    b = bomb(20_000)
    print(f"bomb: {len(b)} bytes, {len(scans(b))} scans")
    status, ms, text = post(url, b)
    print(f"one 20,000-scan bomb: {status} {json.loads(text)['error']['code']} in {ms:.1f} ms")
    idle = median_ms(url, photo)
    print(f"normal photo idle: median {idle:.1f} ms")

    def photos():
        return [post(url, photo)[1] for _ in range(5)]

    # Three bombs at a time, over and over, while the photo is timed.
    stop, worst = threading.Event(), []

    def hammer():
        while not stop.is_set():
            s, ms, _ = post(url, b)
            worst.append((s, ms))

    hs = [threading.Thread(target=hammer) for _ in range(3)]
    for h in hs:
        h.start()
    time.sleep(0.3)
    loaded = statistics.median(median_ms(url, photo, 5) for _ in range(3))
    stop.set()
    for h in hs:
        h.join()
    codes = sorted({s for s, _ in worst})
    print(f"normal photo beside 3 bomb senders ({len(worst)} bombs, statuses {codes}, "
          f"slowest bomb {max(ms for _, ms in worst):.1f} ms): median {loaded:.1f} ms "
          f"= {loaded / idle:.2f}x idle")
    # Exactly three at once with the photo, fifteen times: the photo's median latency.
    three = []
    for _ in range(15):
        res, ms = in_parallel_now(url, [b, b, b], photo)
        assert all(s == 422 for s, _, _ in res), [s for s, _, _ in res]
        three.append(ms)
    t3 = statistics.median(three)
    print(f"normal photo sent with 3 bombs at once (x15): median {t3:.1f} ms = "
          f"{t3 / idle:.2f}x idle")
    # At the limit: 100 scans of a 40 MP grey image, the most a file may cost.
    worst = bomb(100, side=6320)
    status, ms, _ = post(url, worst)
    print(f"a 40 MP bomb at the limit (100 scans, {len(worst)} bytes): {status} in {ms:.0f} ms")
    res, loaded = in_parallel(url, [worst] * 3, lambda: median_ms(url, photo, 5))
    print("three of them at once: " + ", ".join(f"{s} in {ms / 1e3:.2f} s" for s, ms, _ in res)
          + f"; a normal photo meanwhile: median {loaded:.1f} ms = {loaded / idle:.2f}x idle")
    img = Image.open(photo_path).convert("RGB").resize((4032, 3024), Image.BICUBIC)
    big = progressive(img)
    base = io.BytesIO()
    img.save(base, "JPEG", quality=90)
    print(f"12 MP progressive photo ({len(big)} bytes, {len(scans(big))} scans): "
          f"median {median_ms(url, big, 7):.1f} ms; baseline ({len(scans(base.getvalue()))} "
          f"scan): {median_ms(url, base.getvalue(), 7):.1f} ms")
    s1 = json.loads(post(url, big)[2])["candidates"][0]["id"]
    s2 = json.loads(post(url, base.getvalue())[2])["candidates"][0]["id"]
    print(f"  rank-1 id progressive {s1}, baseline {s2}")


def timeout(url, pid, photo_path):
    photo = open(photo_path, "rb").read()
    b = bomb(20_000)
    idle = median_ms(url, photo)
    c0 = cpu_s(pid)
    out, loaded = in_parallel(url, [b, b, b], lambda: median_ms(url, photo, 5))
    t504 = time.perf_counter()
    print("three bombs with the limit raised: " +
          ", ".join(f"{s} in {ms / 1e3:.2f} s" for s, ms, _ in out))
    print(f"normal photo meanwhile: median {loaded:.1f} ms (idle {idle:.1f} ms, "
          f"{loaded / idle:.2f}x)")
    c1 = cpu_s(pid)
    time.sleep(max(0.0, t504 + 1.0 - time.perf_counter()))
    c2 = cpu_s(pid)
    time.sleep(1.0)
    c3 = cpu_s(pid)
    print(f"server CPU: {c1 - c0:.2f} s during the requests, {c2 - c1:.2f} s in the second "
          f"after the 504s, {c3 - c2:.3f} s in the second after that")


if __name__ == "__main__":
    if sys.argv[1] == "refuse":
        refuse(sys.argv[2], sys.argv[3])
    else:
        timeout(sys.argv[2], int(sys.argv[3]), sys.argv[4])
