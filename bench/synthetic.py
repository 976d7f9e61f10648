"""Clustered synthetic descriptors for `vgloc bench index`, sized like a city database.

Places are Gaussian clusters of very different sizes (Zipf-like, as streets are photographed
unevenly); a descriptor is its cluster centre plus isotropic noise, L2-normalised like the
NetVLAD/GeM descriptors vgloc produces. Queries are fresh draws from the same clusters.

    .venv-bench/bin/python bench/synthetic.py --n 100000 --nq 1000 --dim 256 --out /tmp/syn
writes /tmp/syn/database.npy and /tmp/syn/queries.npy (float32).
"""

import argparse
import os

import numpy as np


def draw(rng, centers, weights, n, noise, out=None, block=250_000):
    """n descriptors, returned or written to the file `out` `block` rows at a time, so
    that 10 M × 256 needs ~1 GB beside the file. The same numbers as one draw of n rows:
    the generator fills the noise in row order either way."""
    c = rng.choice(len(centers), size=n, p=weights)
    into = np.empty((n, centers.shape[1]), dtype=np.float32) if out is None else None
    for s in range(0, n, block):
        e = min(n, s + block)
        x = centers[c[s:e]] + noise * rng.standard_normal((e - s, centers.shape[1]), dtype=np.float32)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        if into is None:
            out.write(x.astype("<f4").tobytes())
        else:
            into[s:e] = x
    return into


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--nq", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--clusters", type=int, default=2000)
    ap.add_argument("--noise", type=float, default=0.7, help="per-coordinate noise / centre scale")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    centers = rng.standard_normal((a.clusters, a.dim), dtype=np.float32)
    weights = 1.0 / np.arange(1, a.clusters + 1) ** 0.5
    weights /= weights.sum()
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "database.npy"), "wb") as f:
        # Plain writes, block by block: a memory map's dirty pages would count as resident.
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f4", "fortran_order": False, "shape": (a.n, a.dim)}
        )
        draw(rng, centers, weights, a.n, a.noise, out=f)
    np.save(os.path.join(a.out, "queries.npy"), draw(rng, centers, weights, a.nq, a.noise))


if __name__ == "__main__":
    main()
