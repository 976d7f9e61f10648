"""FAISS side of `vgloc bench index --compare-faiss`.

Builds every spec of jobs.json with faiss.index_factory on the same .npy descriptors,
times searches with the same batch size, timing loop and thread count as the Rust side,
and writes results.json plus one int64 .npy of result ids per run into --out. Recall is
computed by the caller against its own exact top-k, so both engines are scored the same way.

With --stream-rows R the database is never loaded: each index is trained on the rows FAISS
would sample from it anyway (256 per centroid) and filled R rows at a time, reading the file
with plain reads (no memory map, whose pages would count as resident), and the reading time
is left out of build_s, as np.load's is otherwise.

Run inside the bench venv:  python -m venv .venv-bench && .venv-bench/bin/pip install faiss-cpu numpy
"""

import argparse
import json
import os
import re
import time

import faiss
import numpy as np


def memory_bytes(index):
    """Serialized size (vectors or codes, 8-byte ids, quantizers, graph) plus the IVFPQ
    precomputed table, which FAISS rebuilds at load time instead of storing."""
    total = int(faiss.serialize_index(index).size)
    try:
        ivf = faiss.extract_index_ivf(index)
        pq = faiss.downcast_index(ivf)
        if isinstance(pq, faiss.IndexIVFPQ) and pq.use_precomputed_table:
            total += int(pq.precomputed_table.size()) * 4
    except (RuntimeError, AttributeError, TypeError):
        pass
    return total


def reset_peak_rss():
    """Linux: restart VmHWM from the current resident set."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_bytes():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class Rows:
    """A float32 .npy read a few rows at a time (os.pread), never whole."""

    def __init__(self, path):
        m = np.load(path, mmap_mode="r")
        assert m.dtype == np.float32 and m.ndim == 2, f"{path}: not a 2-D float32 array"
        self.n, self.d, self.offset = m.shape[0], m.shape[1], m.offset
        del m
        self.fd = os.open(path, os.O_RDONLY)

    def read(self, start, count):
        nbytes = count * self.d * 4
        b = os.pread(self.fd, nbytes, self.offset + start * self.d * 4)
        assert len(b) == nbytes, "short read"
        return np.frombuffer(b, dtype=np.float32).reshape(count, self.d)

    def pick(self, rows):
        return np.vstack([self.read(int(r), 1) for r in rows])


def train_rows(spec, n, seed=1234):
    """The rows FAISS's own training would sample from the whole array: 256 per centroid
    of the coarse quantizer (IVF nlist, IMI 2^bits) or of a PQ (256), None for no training."""
    m = re.match(r"IVF(\d+)", spec) or re.match(r"IMI2x(\d+)", spec)
    if m:
        k = int(m.group(1)) if spec.startswith("IVF") else 1 << int(m.group(1))
    elif spec.startswith("PQ"):
        k = 256
    else:
        return None
    size = min(n, 256 * k)
    return np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))


def build_streamed(rows, spec, m, block):
    """index_factory + train on the sampled rows + add block by block; the seconds spent
    reading the file are not counted."""
    reading, t0 = 0.0, time.perf_counter()
    index = faiss.index_factory(rows.d, spec, m)
    pick = train_rows(spec, rows.n)
    if pick is not None:
        t = time.perf_counter()
        x = rows.pick(pick)
        reading += time.perf_counter() - t
        index.train(x)
        del x
    for start in range(0, rows.n, block):
        t = time.perf_counter()
        x = rows.read(start, min(block, rows.n - start))
        reading += time.perf_counter() - t
        index.add(x)
    return index, time.perf_counter() - t0 - reading


def set_knobs(index, spec, knob):
    if "IVF" in spec or "IMI" in spec:
        faiss.extract_index_ivf(index).nprobe = knob["nprobe"]
    if spec.startswith("HNSW"):
        index.hnsw.efSearch = knob["ef_search"]


def time_search(index, xq, k, batch, min_time, best_of=1):
    """One batch of warm-up, then `best_of` timings, each of whole passes until min_time;
    the ids of the first pass and the best timing's seconds per pass."""
    index.search(xq[:batch], k)
    ids, best = [], float("inf")
    for r in range(best_of):
        passes, t0 = 0, time.perf_counter()
        while True:
            for i in range(0, len(xq), batch):
                _, I = index.search(xq[i : i + batch], k)
                if r == 0 and passes == 0:
                    ids.append(I)
            passes += 1
            el = time.perf_counter() - t0
            if el >= min_time or passes >= 50:
                break
        best = min(best, el / passes)
    return np.vstack(ids).astype(np.int64), best


def main():
    ap = argparse.ArgumentParser()
    for a in ["--database", "--queries", "--out", "--metric"]:
        ap.add_argument(a, required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--min-time", type=float, default=1.0)
    ap.add_argument("--best-of", type=int, default=1)
    ap.add_argument("--max-queries", type=int, default=None)
    ap.add_argument("--stream-rows", type=int, default=None)
    args = ap.parse_args()
    faiss.omp_set_num_threads(args.threads)
    if args.stream_rows:
        rows, xb = Rows(args.database), None
    else:
        xb = np.ascontiguousarray(np.load(args.database), dtype=np.float32)
    xq = np.ascontiguousarray(np.load(args.queries), dtype=np.float32)[: args.max_queries]
    metric = faiss.METRIC_INNER_PRODUCT if args.metric == "ip" else faiss.METRIC_L2
    jobs = json.load(open(os.path.join(args.out, "jobs.json")))
    out = {"faiss_version": faiss.__version__, "jobs": []}
    for j, job in enumerate(jobs):
        spec = job["spec"]
        # FAISS's MultiIndexQuantizer is L2-only; on unit descriptors L2 ranks like IP.
        m = faiss.METRIC_L2 if spec.startswith("IMI") else metric
        reset_peak_rss()
        try:
            if xb is None:
                index, build_s = build_streamed(rows, spec, m, args.stream_rows)
            else:
                t0 = time.perf_counter()
                index = faiss.index_factory(xb.shape[1], spec, m)
                index.train(xb)
                index.add(xb)
                build_s = time.perf_counter() - t0
        except RuntimeError as e:
            print(f"faiss  {spec}: {e}", flush=True)
            out["jobs"].append({"spec": spec, "error": str(e).splitlines()[-1], "runs": []})
            continue
        res = {"spec": spec, "build_s": build_s, "memory_bytes": memory_bytes(index), "runs": [],
               "metric": "l2" if m == faiss.METRIC_L2 else "ip"}
        for r, knob in enumerate(job["knobs"]):
            set_knobs(index, spec, knob)
            ids, secs = time_search(index, xq, args.k, args.batch, args.min_time, args.best_of)
            name = f"ids_{j}_{r}.npy"
            np.save(os.path.join(args.out, name), ids)
            res["runs"].append({"nprobe": knob["nprobe"], "ef_search": knob["ef_search"], "seconds": secs, "ids": name,
                                "peak_rss_bytes": peak_rss_bytes()})
            print(f"faiss  {spec:<18} {knob}  build {build_s:.2f} s  {len(xq) / secs:.0f} QPS", flush=True)
        out["jobs"].append(res)
        del index
    json.dump(out, open(os.path.join(args.out, "results.json"), "w"))


if __name__ == "__main__":
    main()
