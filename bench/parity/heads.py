#!/usr/bin/env python3
"""Parity fixtures for vgloc's aggregation heads and training loss.

Runs the ORIGINAL PyTorch code of each head (imported from a checkout of its
repository given on the command line; nothing of it is copied here), fills every
parameter with seeded random values, runs it on seeded inputs and writes one small
JSON per head under --out. vgloc's Rust tests load those files, rebuild the head
from "params", run it on "input" and compare with "output".

Usage (see bench/parity/README.md for making the checkouts):

    python bench/parity/heads.py --salad DIR --mixvpr DIR --boq DIR \
        --cosplace DIR --megaloc DIR --out tests/fixtures/parity

Every repository is optional; only the fixtures of the given ones are written.
A checkout made with `git archive` has no .git: pass its commit with
--<repo>-commit SHA (otherwise `git -C DIR rev-parse HEAD` is tried).

Tensors are stored as {"shape": [...], "f32le": base64(little-endian float32)}.
After writing, each fixture is reloaded, decoded, the module rebuilt with
load_state_dict(strict=True), rerun, and the output compared with the stored one.
"""

import argparse
import base64
import contextlib
import importlib.util
import json
import math
import os
import subprocess
import sys
import types

import numpy as np
import torch
import torch.nn as nn

torch.set_num_threads(1)

B, H, W = 2, 5, 7  # batch and a non-square feature map, everywhere the head allows it


# --------------------------------------------------------------------------
# encoding helpers


def enc(t):
    a = t.detach().to(torch.float32).contiguous().cpu().numpy().astype("<f4")
    return {"shape": list(t.shape), "f32le": base64.b64encode(a.tobytes()).decode("ascii")}


def dec(d):
    a = np.frombuffer(base64.b64decode(d["f32le"]), dtype="<f4").copy()
    return torch.from_numpy(a.reshape(d["shape"]))


def load_file(name, path):
    """Import one file as a module without importing its package (__init__.py of
    the originals pull in backbones, lightning, faiss ...)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@contextlib.contextmanager
def stub_if_missing(*names):
    """Put empty modules in sys.modules for imports that are missing here and that
    the code under test does not use (each caller says why), then take them out."""
    added = []
    for n in names:
        try:
            importlib.import_module(n)
        except ImportError:
            sys.modules[n] = types.ModuleType(n)
            added.append(n)
    try:
        yield added
    finally:
        for n in added:
            sys.modules.pop(n, None)


def commit_of(directory, given):
    if given:
        return given
    try:
        return subprocess.check_output(
            ["git", "-C", directory, "rev-parse", "HEAD"], stderr=subprocess.DEVNULL, text=True
        ).strip()
    except Exception:
        sys.exit(f"no commit for {directory}: pass --<repo>-commit SHA")


# --------------------------------------------------------------------------
# seeded parameter filling: every entry gets a distinctive value so that a
# mis-mapped (swapped, transposed, dropped) parameter changes the output.


def fill_params(module, seed, special=None):
    """special: {state_dict name: constant} for scalars such as SALAD's dust_bin
    or GeM's p. LayerNorm weights ~ 1 +- 0.2, biases ~ N(0, 0.1) (nonzero),
    other tensors ~ N(0, s) with s = clamp(1.5/sqrt(fan_in), 0.05, 0.5)."""
    special = special or {}
    g = torch.Generator().manual_seed(seed)
    ln_weights = set()
    for mname, m in module.named_modules():
        if isinstance(m, nn.LayerNorm):
            ln_weights.add((mname + "." if mname else "") + "weight")
    with torch.no_grad():
        for name, p in module.state_dict(keep_vars=True).items():
            if name in special:
                p.fill_(special[name])
            elif name in ln_weights:
                p.copy_(1.0 + 0.2 * (2 * torch.rand(p.shape, generator=g) - 1))
            elif p.dim() <= 1:
                v = 0.1 * torch.randn(p.shape, generator=g)
                p.copy_(v + 0.02 * torch.sign(v))  # biases: nonzero
            else:
                fan_in = p[0].numel() if p.dim() > 1 else 1
                if name.endswith("queries"):  # BoQ queries: [1, nq, dim]
                    fan_in = 1
                s = min(0.5, max(0.05, 1.5 / math.sqrt(fan_in)))
                p.copy_(s * torch.randn(p.shape, generator=g))
    module.eval()
    return module


def run_head(module, inp, call):
    with torch.no_grad():
        return call(module, inp)


def head_fixture(method, source, commit, config, module, inp, out, notes):
    sd = module.state_dict()
    return {
        "method": method,
        "source": source,
        "commit": commit,
        "torch": torch.__version__,
        "config": config,
        "param_count": int(sum(p.numel() for p in module.parameters())),
        "params": {k: enc(v) for k, v in sd.items()},
        "input": enc(inp),
        "output": enc(out),
        "notes": notes,
    }


# --------------------------------------------------------------------------
# heads. Each spec: build() -> fresh module (used again by the verification),
# call(module, input) -> output, and the fixture's metadata.


def salad_specs(d, commit):
    mod = load_file("parity_salad", os.path.join(d, "models/aggregators/salad.py"))
    cfg = dict(num_channels=16, num_clusters=4, cluster_dim=8, token_dim=6, dropout=0.3)

    def build():
        return mod.SALAD(**cfg)

    def call(m, x):
        # vgloc's SALAD uses the map mean as the scene token (the original takes
        # DINOv2's class token)
        return m((x, x.mean(dim=(2, 3))))

    torch.manual_seed(101)
    inp = torch.randn(B, cfg["num_channels"], H, W)
    return [dict(
        file="salad.json", method="salad", source="serizba/salad models/aggregators/salad.py",
        commit=commit, build=build, call=call, seed=1001, special={"dust_bin": 0.7}, input=inp,
        config=dict(cfg, hidden_dim=512, hidden_dim_note="the 512 of the three MLPs is hard-coded in SALAD.__init__",
                    sinkhorn_iters=3, reg=1.0, output_dim=cfg["num_clusters"] * cfg["cluster_dim"] + cfg["token_dim"]),
        notes=("forward((features, token)) with token = features.mean over (H, W) (vgloc uses the map mean "
               "as the token; the original passes DINOv2's class token). eval mode: dropout off. dust_bin = 0.7. "
               "Output = [normalize(token_features(t)) (token_dim) , normalize-over-cluster_dim of the "
               "aggregated [cluster_dim, num_clusters] matrix flattened cluster_dim-major (index l*num_clusters + k)], "
               "then L2-normalised as a whole. Sinkhorn: 3 log-domain iterations on the (m+1) x n score matrix "
               "(dust-bin row = dust_bin), log_a = -log(n+m) per cluster row and -log(n+m)+log(n-m) for the dust "
               "row, log_b = -log(n+m); result + log(n+m), exp, dust row dropped."),
    )]


def megaloc_specs(d, commit):
    # megaloc_model.py imports torchvision.transforms.functional only for the resize
    # in MegaLoc.forward; the Aggregator head does not use it, so it is stubbed when
    # torchvision is not installed.
    with stub_if_missing("torchvision", "torchvision.transforms", "torchvision.transforms.functional"):
        mod = load_file("parity_megaloc", os.path.join(d, "megaloc_model.py"))
    agg = dict(num_channels=16, num_clusters=4, cluster_dim=8, token_dim=6, mlp_dim=12)
    salad_out = agg["num_clusters"] * agg["cluster_dim"] + agg["token_dim"]
    feat_dim = 20

    def build():
        return mod.Aggregator(feat_dim=feat_dim, agg_config=dict(agg), salad_out_dim=salad_out)

    l2 = mod.L2Norm()

    def call(m, x):
        return l2(m((x, x.mean(dim=(2, 3)))))

    torch.manual_seed(202)
    inp = torch.randn(B, agg["num_channels"], H, W)
    return [dict(
        file="megaloc.json", method="megaloc", source="gmberton/MegaLoc megaloc_model.py (Aggregator + L2Norm)",
        commit=commit, build=build, call=call, seed=2002, special={"agg.dust_bin": 0.7}, input=inp,
        config=dict(feat_dim=feat_dim, agg_config=dict(agg, dropout=0.3), salad_out_dim=salad_out,
                    sinkhorn_iters=3, reg=1.0),
        notes=("The head only: Aggregator (FeatureAggregator = SALAD with mlp_dim hidden width, then "
               "Linear(salad_out_dim, feat_dim)) followed by L2Norm (F.normalize dim=1), as MegaLoc.forward "
               "applies it. In the full model the state-dict names are prefixed 'aggregator.' "
               "(e.g. aggregator.agg.token_features.0.weight, aggregator.linear.weight). "
               "Token = features.mean over (H, W) (vgloc's choice; the original uses DINOv2's class token). "
               "eval mode (dropout 0.3 off), agg.dust_bin = 0.7. FeatureAggregator already L2-normalises its "
               "output; the linear output is normalised again."),
    )]


def mixvpr_specs(d, commit):
    mix = load_file("parity_mixvpr", os.path.join(d, "models/aggregators/mixvpr.py"))
    cap = load_file("parity_convap", os.path.join(d, "models/aggregators/convap.py"))
    mcfg = dict(in_channels=16, in_h=H, in_w=W, out_channels=8, mix_depth=2, mlp_ratio=1, out_rows=3)
    ccfg = dict(in_channels=16, out_channels=8, s1=2, s2=2)
    torch.manual_seed(303)
    minp = torch.randn(B, 16, H, W)
    torch.manual_seed(404)
    cinp = torch.randn(B, 16, H, W)
    return [
        dict(
            file="mixvpr.json", method="mixvpr", source="amaralibey/MixVPR models/aggregators/mixvpr.py",
            commit=commit, build=lambda: mix.MixVPR(**mcfg), call=lambda m, x: m(x), seed=3003, special={},
            input=minp, config=dict(mcfg, output_dim=mcfg["out_channels"] * mcfg["out_rows"]),
            notes=("x.flatten(2) -> [B, C, H*W] (row-major h*W+w); each FeatureMixerLayer: x + "
                   "Linear(ReLU(Linear(LayerNorm_{H*W}(x)))) acting on the H*W axis (LayerNorm eps 1e-5); then "
                   "channel_proj over C, row_proj over H*W, output [B, out_channels, out_rows] flattened "
                   "(index c*out_rows + r) and L2-normalised."),
        ),
        dict(
            file="convap.json", method="convap", source="amaralibey/MixVPR models/aggregators/convap.py",
            commit=commit, build=lambda: cap.ConvAP(**ccfg), call=lambda m, x: m(x), seed=4004, special={},
            input=cinp, config=dict(ccfg, output_dim=ccfg["out_channels"] * ccfg["s1"] * ccfg["s2"]),
            notes=("1x1 conv, AdaptiveAvgPool2d((s1, s2)) on a 5x7 map: PyTorch's adaptive bins are "
                   "[floor(i*H/s), ceil((i+1)*H/s)), here rows [0,3) and [2,5), columns [0,4) and [3,7) "
                   "(they overlap), then flatten(1) (index c*s1*s2 + i*s2 + j) and L2-normalise."),
        ),
    ]


def cosplace_specs(d, commit):
    # cosplace_network.py imports torchvision only to build pretrained backbones
    # (get_pretrained_torchvision_model); get_backbone is replaced below with an
    # Identity backbone of 16 channels, so torchvision is stubbed when missing.
    sys.path.insert(0, d)
    try:
        with stub_if_missing("torchvision"):
            net = load_file("cosplace_model.cosplace_network", os.path.join(d, "cosplace_model/cosplace_network.py"))
    finally:
        sys.path.remove(d)
    C, fc = 16, 10
    net.get_backbone = lambda backbone_name, train_all_layers: (nn.Identity(), C)

    def build():
        # GeoLocalizationNet's own __init__ assembles the aggregation
        # (L2Norm, GeM, Flatten, Linear, L2Norm); the backbone is an Identity with no
        # parameters, so state_dict() is exactly the aggregation.* entries.
        return net.GeoLocalizationNet("ResNet18", fc_output_dim=fc)

    torch.manual_seed(505)
    inp = torch.randn(B, C, H, W).abs() + 0.01
    return [dict(
        file="cosplace_gem_fc.json", method="cosplace_gem_fc",
        source="gmberton/CosPlace cosplace_model/cosplace_network.py + cosplace_model/layers.py",
        commit=commit, build=build, call=lambda m, x: m(x), seed=5005, special={"aggregation.1.p": 2.5},
        input=inp, config=dict(features_dim=C, fc_output_dim=fc, gem_p=2.5, gem_eps=1e-6),
        notes=("GeoLocalizationNet(backbone, fc_output_dim=10) built by its own __init__ with get_backbone "
               "replaced by (Identity, 16): forward = aggregation = Sequential(L2Norm(dim=1) over CHANNELS at "
               "every location, GeM(p=2.5, eps=1e-6): avg over H*W of clamp(x, min=eps)^p then ^(1/p), "
               "Flatten, Linear(16, 10), L2Norm). Input = |N(0,1)| + 0.01 (positive, as after a backbone's "
               "ReLU). Names as in the checkpoint: aggregation.1.p (shape [1]), aggregation.3.weight/bias."),
    )]


def boq_specs(d, commit):
    mod = load_file("parity_boq", os.path.join(d, "src/boq.py"))
    orig_block = mod.BoQBlock

    def build_with_heads(cfg, forced_heads):
        if forced_heads is None:
            return mod.BoQ(**cfg)
        # BoQ.__init__ passes nheads = in_dim // 64 to BoQBlock; swap the module
        # global BoQBlock for a factory during the construction only, so that a small
        # in_dim gets 2 heads. The real class is put back while each block is built
        # (BoQBlock.__init__ calls super(BoQBlock, self), which looks the global up).
        def factory(in_dim, num_queries, nheads=8):
            mod.BoQBlock = orig_block
            try:
                return orig_block(in_dim, num_queries, nheads=forced_heads)
            finally:
                mod.BoQBlock = factory

        mod.BoQBlock = factory
        try:
            return mod.BoQ(**cfg)
        finally:
            mod.BoQBlock = orig_block

    call = lambda m, x: m(x)[0]  # noqa: E731  (the first element: the descriptor)
    c2 = dict(in_channels=16, proj_channels=32, num_queries=4, num_layers=2, row_dim=3)
    c1 = dict(in_channels=8, proj_channels=64, num_queries=3, num_layers=1, row_dim=2)
    torch.manual_seed(606)
    i2 = torch.randn(B, c2["in_channels"], H, W)
    torch.manual_seed(707)
    i1 = torch.randn(B, c1["in_channels"], H, W)
    common = ("proj_c = Conv2d 3x3 padding 1, flatten(2).permute -> [B, H*W, D] tokens (h*W+w), LayerNorm "
              "(eps 1e-5). Each BoQBlock: x = TransformerEncoderLayer(d_model=D, nhead, dim_feedforward=4D, "
              "dropout=0, batch_first, activation relu, norm_first=False i.e. post-norm: x = norm1(x + SA(x)); "
              "x = norm2(x + linear2(relu(linear1(x)))), eps 1e-5); q = queries.repeat(B); q = norm_q(q + "
              "self_attn(q,q,q)); out = norm_out(cross_attn(q, x, x)); x goes on to the next block. "
              "MultiheadAttention: in_proj_weight [3D, D] = [Wq; Wk; Wv] stacked rows, in_proj_bias [3D], "
              "per-head scaling 1/sqrt(D/nhead), softmax over keys, out_proj. Outputs of all blocks "
              "concatenated on the query axis ([B, L*nq, D]), permuted to [B, D, L*nq], fc -> [B, D, row_dim], "
              "flatten (index d*row_dim + r), L2-normalise. Output = first element of BoQ.forward's tuple. "
              "Run under torch.no_grad in eval mode (PyTorch may take its fused fast path; same maths).")
    return [
        dict(
            file="boq.json", method="boq", source="amaralibey/Bag-of-Queries src/boq.py",
            commit=commit, build=lambda: build_with_heads(c2, 2), call=call, seed=6006, special={}, input=i2,
            config=dict(c2, nheads=2, nheads_rule="overridden: BoQ uses in_dim // 64 (= 0 here); forced to 2",
                        output_dim=c2["proj_channels"] * c2["row_dim"]),
            notes=("2 heads of dim 16 on proj_channels=32. BoQ's own rule is nheads = proj_channels // 64, which "
                   "needs proj_channels >= 128 for 2 heads and gives ~3.5 MB of parameters at 2 layers, so the "
                   "BoQBlock constructor is wrapped during construction to pass nheads=2 (the forward code is "
                   "untouched). boq_1head.json checks the real rule (64 -> 1 head). " + common),
        ),
        dict(
            file="boq_1head.json", method="boq", source="amaralibey/Bag-of-Queries src/boq.py",
            commit=commit, build=lambda: build_with_heads(c1, None), call=call, seed=7007, special={}, input=i1,
            config=dict(c1, nheads=c1["proj_channels"] // 64, nheads_rule="BoQ's own: in_dim // 64",
                        output_dim=c1["proj_channels"] * c1["row_dim"]),
            notes="BoQ's own constructor (nheads = 64 // 64 = 1). " + common,
        ),
    ]


# --------------------------------------------------------------------------
# MultiSimilarity loss + miner as MixVPR / GSV-Cities train with them


MS_NOTES = (
    "MixVPR utils/losses.py: MultiSimilarityLoss(alpha=1.0, beta=50, base=0.0, distance=DotProductSimilarity()) "
    "and MultiSimilarityMiner(epsilon=margin, distance=CosineSimilarity()) with miner_margin=0.1 (main.py "
    "VPRModel default and __main__). main.py VPRModel.loss_function: miner_outputs = miner(descriptors, labels); "
    "loss = loss_fn(descriptors, labels, miner_outputs) (the 4-tuple a1,p,a2,n); batch_acc = 1 - "
    "len(set(a1))/batch_size (fraction of anchors with no mined positive), logged as the running mean 'b_acc'. "
    "If the miner finds nothing (or every index list has <= 1 entry: GenericPairLoss.compute_loss checks "
    "all(len(x) <= 1)), the loss is sum(embeddings*0) = 0 with zero gradient. "
    "Both distances normalise the embeddings first (BaseDistance normalize_embeddings=True, also for "
    "DotProductSimilarity), so the gradient passes through F.normalize: it is tangent to the sphere "
    "(g . x_i = 0 for unit inputs). Loss per row i: (1/alpha) log(1 + sum_{p in P_i} exp(-alpha (S_ip - base))) "
    "+ (1/beta) log(1 + sum_{n in N_i} exp(beta (S_in - base))), a term being 0 when its set is empty; "
    "reduced by MeanReducer over ALL batch rows (rows without pairs count as 0). Computed as torch.logsumexp "
    "over the masked row with a 0 column appended (masked entries = finfo(float32).min). Miner (similarity, "
    "inverted): positives j != i of the same label are kept if S_ij - eps < max_{neg} S_in; negatives kept if "
    "S_in + eps > min_{pos} S_ip (strict inequalities). Pair lists come out row by row, within a row in "
    "ascending similarity (torch.sort order): compare them as sets."
)


def ms_fixture(commit):
    import pytorch_metric_learning as pml
    from pytorch_metric_learning import losses, miners
    from pytorch_metric_learning.distances import CosineSimilarity, DotProductSimilarity

    P, K, D = 4, 3, 8
    cfg = dict(P=P, K=K, D=D, alpha=1.0, beta=50.0, base=0.0, loss_distance="DotProductSimilarity",
               epsilon=0.1, miner_distance="CosineSimilarity", seed=8008, noise=0.45)
    g = torch.Generator().manual_seed(cfg["seed"])
    centers = torch.nn.functional.normalize(torch.randn(P, D, generator=g), dim=1)
    x = centers.repeat_interleave(K, dim=0) + cfg["noise"] * torch.randn(P * K, D, generator=g)
    emb0 = torch.nn.functional.normalize(x, dim=1).detach()
    labels = torch.arange(P).repeat_interleave(K)  # GSV-Cities order: places.view(BS*N)

    def compute(emb, use_miner):
        emb = emb.clone().requires_grad_(True)
        loss_fn = losses.MultiSimilarityLoss(alpha=cfg["alpha"], beta=cfg["beta"], base=cfg["base"],
                                             distance=DotProductSimilarity())
        res = {}
        if use_miner:
            miner = miners.MultiSimilarityMiner(epsilon=cfg["epsilon"], distance=CosineSimilarity())
            mined = miner(emb, labels)
            loss = loss_fn(emb, labels, mined)
            a1, p, a2, n = (t.tolist() for t in mined)
            res["pairs"] = {"num_pos": len(a1), "num_neg": len(a2), "a1": a1, "p": p, "a2": a2, "n": n}
            res["batch_acc"] = 1.0 - len(set(a1)) / emb.shape[0]
        else:
            loss = loss_fn(emb, labels)
        loss.backward()
        res["loss"] = float(loss.detach())
        res["loss_f32le"] = enc(loss.detach().reshape(()))["f32le"]
        res["grad"] = enc(emb.grad)
        return res

    with_m, without_m = compute(emb0, True), compute(emb0, False)
    n_pos_all = int(sum((labels == l).sum() - 1 for l in labels))
    n_neg_all = int(len(labels) ** 2 - len(labels) - n_pos_all)
    # how far the closest miner decision is from its threshold (in float64), so that a
    # float32 reimplementation makes the same choices
    S = emb0.double() @ emb0.double().T
    same = labels[:, None] == labels[None, :]
    eye = torch.eye(len(labels), dtype=torch.bool)
    slack = []
    for i in range(len(labels)):
        pos, neg = same[i] & ~eye[i], ~same[i]
        slack.append((S[i][pos] - cfg["epsilon"] - S[i][neg].max()).abs().min())
        slack.append((S[i][neg] + cfg["epsilon"] - S[i][pos].min()).abs().min())
    cfg.update(total_pos_pairs=n_pos_all, total_neg_pairs=n_neg_all,
               min_threshold_slack=float(torch.stack(slack).min()))
    fx = {
        "method": "multi_similarity",
        "source": "amaralibey/MixVPR utils/losses.py + main.py (pytorch_metric_learning)",
        "commit": commit,
        "torch": torch.__version__,
        "pml_version": pml.__version__,
        "config": cfg,
        "embeddings": enc(emb0),
        "labels": labels.tolist(),
        "with_miner": with_m,
        "without_miner": without_m,
        "notes": MS_NOTES,
    }
    return fx, compute


# --------------------------------------------------------------------------


def write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    return os.path.getsize(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    repos = ["salad", "mixvpr", "boq", "cosplace", "megaloc"]
    for r in repos:
        ap.add_argument(f"--{r}", metavar="DIR", help=f"checkout of the original {r} repository")
        ap.add_argument(f"--{r}-commit", metavar="SHA", help="its commit (when DIR has no .git)")
    ap.add_argument("--out", required=True, help="output folder, e.g. tests/fixtures/parity")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)

    makers = {"salad": salad_specs, "megaloc": megaloc_specs, "mixvpr": mixvpr_specs,
              "cosplace": cosplace_specs, "boq": boq_specs}
    ok = True
    for r in repos:
        d = getattr(a, r)
        if not d:
            continue
        d = os.path.abspath(d)
        commit = commit_of(d, getattr(a, f"{r}_commit"))
        for s in makers[r](d, commit):
            m = fill_params(s["build"](), s["seed"], s["special"])
            out = run_head(m, s["input"], s["call"])
            fx = head_fixture(s["method"], s["source"], commit, s["config"], m, s["input"], out, s["notes"])
            path = os.path.join(a.out, s["file"])
            size = write_json(path, fx)
            # verify: reload, rebuild from the stored params, rerun
            with open(path) as f:
                back = json.load(f)
            m2 = s["build"]()
            m2.load_state_dict({k: dec(v) for k, v in back["params"].items()}, strict=True)
            m2.eval()
            out2 = run_head(m2, dec(back["input"]), s["call"])
            diff = (out2 - dec(back["output"])).abs().max().item()
            good = diff <= 1e-6 and back["param_count"] == sum(p.numel() for p in m2.parameters())
            ok &= good
            print(f"{s['file']}: method={s['method']} param_count={fx['param_count']} "
                  f"output={list(out.shape)} bytes={size} reload_maxdiff={diff:.2e} {'OK' if good else 'FAIL'}")
        if r == "mixvpr":
            fx, compute = ms_fixture(commit)
            path = os.path.join(a.out, "multi_similarity.json")
            size = write_json(path, fx)
            with open(path) as f:
                back = json.load(f)
            emb = dec(back["embeddings"])
            good = True
            for key, use in (("with_miner", True), ("without_miner", False)):
                res = compute(emb, use)
                good &= res["loss_f32le"] == back[key]["loss_f32le"]
                good &= (dec(res["grad"]) - dec(back[key]["grad"])).abs().max().item() <= 1e-7
                if use:
                    good &= res["pairs"] == back[key]["pairs"]
            ok &= good
            pr = fx["with_miner"]["pairs"]
            print(f"multi_similarity.json: method=multi_similarity loss_mined={fx['with_miner']['loss']:.6f} "
                  f"loss_all={fx['without_miner']['loss']:.6f} mined_pos={pr['num_pos']}/{fx['config']['total_pos_pairs']} "
                  f"mined_neg={pr['num_neg']}/{fx['config']['total_neg_pairs']} grad={back['embeddings']['shape']} "
                  f"bytes={size} {'OK' if good else 'FAIL'}")
    if not ok:
        sys.exit("verification FAILED")


if __name__ == "__main__":
    main()
