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


def draw(rng, centers, weights, n, noise):
    c = rng.choice(len(centers), size=n, p=weights)
    x = centers[c] + noise * rng.standard_normal((n, centers.shape[1]), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.astype(np.float32)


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
    np.save(os.path.join(a.out, "database.npy"), draw(rng, centers, weights, a.n, a.noise))
    np.save(os.path.join(a.out, "queries.npy"), draw(rng, centers, weights, a.nq, a.noise))


if __name__ == "__main__":
    main()
