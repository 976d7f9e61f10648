"""PyTorch CPU's side of bench/train-speed.sh: what `vgloc bench train` times, in PyTorch.

The same tail (the ONNX model's nodes from the cut on, as torch ops with the model's
weights), a NetVLAD head of the same size (DVGB's layer, vectorised), DVGB's triplet loss
(TripletMarginLoss, margin 0.1, sum / triplets) and Adam (head 1e-3, tail 1e-5), on random
maps of the cut's shape, at the same threads. Prints one JSON line like vgloc's.
Usage: python bench/train_speed.py --model M.onnx --from NODE --cut C H W [--threads 2]
"""
import argparse
import json
import time

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import numpy_helper


def attrs(node):
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


class Tail(torch.nn.Module):
    """The graph's nodes from `start` on, run in order (Conv, Clip, Relu, Add, BN, MaxPool)."""

    def __init__(self, model, start):
        super().__init__()
        g = model.graph
        init = {t.name: numpy_helper.to_array(t) for t in g.initializer}
        names = [n.name for n in g.node]
        self.nodes = list(g.node[names.index(start):])
        self.cut = self.nodes[0].input[0]
        self.out = g.output[0].name
        self.weights = torch.nn.ParameterDict()
        self.consts = {}
        for n in self.nodes:
            for i, name in enumerate(n.input[1:], 1):
                if name in init:
                    t = torch.tensor(np.array(init[name], dtype=np.float32))
                    trainable = n.op_type == "Conv" or (n.op_type == "BatchNormalization" and i <= 2)
                    if trainable:
                        self.weights[self.key(name)] = torch.nn.Parameter(t)
                    else:
                        self.consts[name] = t

    @staticmethod
    def key(name):
        return name.replace(".", "_")

    def value(self, name, values):
        if name in values:
            return values[name]
        if self.key(name) in self.weights:
            return self.weights[self.key(name)]
        return self.consts[name]

    def forward(self, x):
        values = {self.cut: x}
        for n in self.nodes:
            a = attrs(n)
            ins = [self.value(i, values) if i else None for i in n.input]
            if n.op_type == "Conv":
                w = ins[1]
                b = ins[2] if len(ins) > 2 else None
                p = a.get("pads", [0, 0, 0, 0])
                auto = a.get("auto_pad", b"NOTSET")
                if auto in (b"SAME_UPPER", b"SAME_LOWER"):
                    k, s = w.shape[2:], a.get("strides", [1, 1])
                    size = ins[0].shape[2:]
                    total = [max((-(-n // st) - 1) * st + kk - n, 0) for n, kk, st in zip(size, k, s)]
                    lo = [t // 2 if auto == b"SAME_UPPER" else t - t // 2 for t in total]
                    p = [lo[0], lo[1], total[0] - lo[0], total[1] - lo[1]]
                y = F.pad(ins[0], (p[1], p[3], p[0], p[2])) if any(p) else ins[0]
                y = F.conv2d(y, w, b, stride=a.get("strides", [1, 1]), groups=a.get("group", 1))
            elif n.op_type == "Clip":
                lo = float(ins[1]) if len(ins) > 1 and ins[1] is not None else a.get("min", -np.inf)
                hi = float(ins[2]) if len(ins) > 2 and ins[2] is not None else a.get("max", np.inf)
                y = torch.clamp(ins[0], lo, hi)
            elif n.op_type == "Relu":
                y = F.relu(ins[0])
            elif n.op_type == "Add":
                y = ins[0] + ins[1]
            elif n.op_type == "BatchNormalization":
                y = F.batch_norm(ins[0], ins[3], ins[4], ins[1], ins[2], False, 0.0, a.get("epsilon", 1e-5))
            elif n.op_type == "MaxPool":
                y = F.max_pool2d(ins[0], a["kernel_shape"], a.get("strides"))
            else:
                raise SystemExit(f"node {n.name}: {n.op_type} is not a tail operator")
            values[n.output[0]] = y
        return values[self.out]


class NetVLAD(torch.nn.Module):
    """DVGB's NetVLAD (soft-assignment 1×1 conv without bias, centroids), vectorised."""

    def __init__(self, clusters, dim):
        super().__init__()
        self.conv = torch.nn.Conv2d(dim, clusters, 1, bias=False)
        self.centroids = torch.nn.Parameter(torch.rand(clusters, dim))

    def forward(self, x):
        n, c = x.shape[:2]
        x = F.normalize(x, p=2, dim=1)
        soft = F.softmax(self.conv(x).view(n, -1, x.shape[2] * x.shape[3]), dim=1)
        flat = x.view(n, c, -1)
        vlad = torch.einsum("nkl,ncl->nkc", soft, flat) - soft.sum(-1).unsqueeze(-1) * self.centroids
        vlad = F.normalize(vlad, p=2, dim=2).view(n, -1)
        return F.normalize(vlad, p=2, dim=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--from", dest="start", required=True)
    ap.add_argument("--cut", type=int, nargs=3, required=True)
    ap.add_argument("--clusters", type=int, default=64)
    ap.add_argument("--train-batch-size", type=int, default=4)
    ap.add_argument("--negs-num-per-query", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--describe", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    tail = Tail(onnx.load(a.model), a.start)
    c, h, w = a.cut
    per_query = 2 + a.negs_num_per_query
    n = a.train_batch_size * per_query
    maps = torch.randn(n, c, h, w)
    with torch.no_grad():
        channels = tail(maps[:1]).shape[1]
    head = NetVLAD(a.clusters, channels)
    opt = torch.optim.Adam([
        {"params": head.parameters(), "lr": 1e-3},
        {"params": tail.parameters(), "lr": 1e-5},
    ])
    loss_fn = torch.nn.TripletMarginLoss(margin=0.1, p=2, reduction="sum")
    q = torch.tensor([t * per_query for t in range(a.train_batch_size) for _ in range(a.negs_num_per_query)])
    p = q + 1
    neg = torch.tensor([t * per_query + 2 + k for t in range(a.train_batch_size) for k in range(a.negs_num_per_query)])
    times = []
    for i in range(a.steps + 2):
        start = time.perf_counter()
        opt.zero_grad()
        d = head(tail(maps))
        loss = loss_fn(d[q], d[p], d[neg]) / len(q)
        loss.backward()
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - start)
    many = torch.randn(a.describe, c, h, w)
    with torch.no_grad():
        head(tail(many[:32]))
        start = time.perf_counter()
        for chunk in many.split(32):
            head(tail(chunk))
        describe = (time.perf_counter() - start) / a.describe
    print(json.dumps({
        "cut": [c, h, w],
        "params": [sum(x.numel() for x in tail.parameters()), sum(x.numel() for x in head.parameters())],
        "maps_per_step": n,
        "step_s": sorted(times)[len(times) // 2],
        "describe_s_per_map": describe,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }))


if __name__ == "__main__":
    main()
