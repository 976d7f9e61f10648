"""FAISS side of `vgloc bench index --compare-faiss`.

Builds every spec of jobs.json with faiss.index_factory on the same .npy descriptors,
times searches with the same batch size, timing loop and thread count as the Rust side,
and writes results.json plus one int64 .npy of result ids per run into --out. Recall is
computed by the caller against its own exact top-k, so both engines are scored the same way.

Run inside the bench venv:  python -m venv .venv-bench && .venv-bench/bin/pip install faiss-cpu numpy
"""

import argparse
import json
import os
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
    args = ap.parse_args()
    faiss.omp_set_num_threads(args.threads)
    xb = np.ascontiguousarray(np.load(args.database), dtype=np.float32)
    xq = np.ascontiguousarray(np.load(args.queries), dtype=np.float32)[: args.max_queries]
    metric = faiss.METRIC_INNER_PRODUCT if args.metric == "ip" else faiss.METRIC_L2
    jobs = json.load(open(os.path.join(args.out, "jobs.json")))
    out = {"faiss_version": faiss.__version__, "jobs": []}
    for j, job in enumerate(jobs):
        spec = job["spec"]
        # FAISS's MultiIndexQuantizer is L2-only; on unit descriptors L2 ranks like IP.
        m = faiss.METRIC_L2 if spec.startswith("IMI") else metric
        try:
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
            res["runs"].append({"nprobe": knob["nprobe"], "ef_search": knob["ef_search"], "seconds": secs, "ids": name})
            print(f"faiss  {spec:<18} {knob}  build {build_s:.2f} s  {len(xq) / secs:.0f} QPS", flush=True)
        out["jobs"].append(res)
        del index
    json.dump(out, open(os.path.join(args.out, "results.json"), "w"))


if __name__ == "__main__":
    main()
