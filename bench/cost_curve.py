"""Issue 23's cost curve as a hand-written SVG (standard library only): build time, query
time, index memory and peak resident set against the database size N, log-log, from the
`vgloc bench index --json` reports of bench/cost-curve.sh (one per N).

    python3 bench/cost_curve.py --out docs/cost-curve.svg runs/cost-curve/{100k,1m,10m}.json

and prints the Markdown table of BENCHMARKS.md (every row, and vgloc ÷ FAISS per N and spec).

One line per (engine, spec) through the sizes it was run at; vgloc solid with filled dots,
FAISS dashed with hollow dots; a dotted grey line of slope 1 (cost ∝ N) for reference.
Reports that do not exist are skipped, so a partial curve still draws.
"""

import argparse
import json
import math
import os
from xml.sax.saxutils import escape

COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
W, H, ML, MR, MT, MB = 470, 360, 62, 16, 34, 46
PANELS = [
    ("build_s", "build (train + add), s", 1.0),
    ("ms_per_query", "query time, ms / query (batch 100)", 1.0),
    ("memory_bytes", "index memory, MB", 1e-6),
    ("peak_rss_bytes", "peak resident set of the process, MB", 1e-6),
]


def decades(lo, hi):
    return range(math.floor(lo), math.ceil(hi) + 1)


def panel(rows, key, label, scale, x0, y0):
    pts = [(r["n"], r[key] * scale) for r in rows if r.get(key)]
    xlo, xhi = math.log10(min(p[0] for p in pts)) - 0.15, math.log10(max(p[0] for p in pts)) + 0.15
    ylo, yhi = math.log10(min(p[1] for p in pts)) - 0.2, math.log10(max(p[1] for p in pts)) + 0.2
    px = lambda v: x0 + ML + (math.log10(v) - xlo) / (xhi - xlo) * (W - ML - MR)
    py = lambda v: y0 + MT + (1 - (math.log10(v) - ylo) / (yhi - ylo)) * (H - MT - MB)
    out = [f'<text x="{x0 + W / 2}" y="{y0 + 20}" text-anchor="middle" font-size="13">{escape(label)}</text>',
           f'<rect x="{x0 + ML}" y="{y0 + MT}" width="{W - ML - MR}" height="{H - MT - MB}" fill="none" stroke="#333"/>']
    for e in decades(xlo, xhi):
        v = 10**e
        if xlo <= e <= xhi:
            X = px(v)
            out.append(f'<line x1="{X:.1f}" y1="{y0 + MT}" x2="{X:.1f}" y2="{y0 + H - MB}" stroke="#ddd"/>')
            out.append(f'<text x="{X:.1f}" y="{y0 + H - MB + 14}" text-anchor="middle" font-size="10">{v:,.0f}</text>')
    for e in decades(ylo, yhi):
        for m in (1, 3):
            v = m * 10.0**e
            if ylo <= math.log10(v) <= yhi:
                Y = py(v)
                out.append(f'<line x1="{x0 + ML}" y1="{Y:.1f}" x2="{x0 + W - MR}" y2="{Y:.1f}" stroke="#eee"/>')
                out.append(f'<text x="{x0 + ML - 4}" y="{Y + 3:.1f}" text-anchor="end" font-size="10">{v:g}</text>')
    out.append(f'<text x="{x0 + W / 2}" y="{y0 + H - 12}" text-anchor="middle" font-size="11">database vectors N (log)</text>')
    # Slope-1 reference through the panel's lowest point at the smallest N.
    n0 = min(p[0] for p in pts)
    v0 = min(p[1] for p in pts if p[0] == n0)
    n1 = 10 ** (xhi - 0.05)
    if v0 * n1 / n0 > 10**yhi:
        n1 = n0 * 10**yhi / v0
    out.append(f'<line x1="{px(n0):.1f}" y1="{py(v0):.1f}" x2="{px(n1):.1f}" y2="{py(v0 * n1 / n0):.1f}" stroke="#999" stroke-dasharray="1,3"/>')
    specs = list(dict.fromkeys(r["spec"] for r in rows))
    for si, spec in enumerate(specs):
        color = COLORS[si % len(COLORS)]
        for engine, dash, fill in (("vgloc", "", color), ("faiss", ' stroke-dasharray="5,3"', "white")):
            line = sorted((r["n"], r[key] * scale) for r in rows
                          if r["spec"] == spec and r["engine"] == engine and r.get(key))
            if not line:
                continue
            path = " ".join(f"{px(n):.1f},{py(v):.1f}" for n, v in line)
            out.append(f'<polyline points="{path}" fill="none" stroke="{color}" stroke-width="1.5"{dash}/>')
            for n, v in line:
                out.append(f'<circle cx="{px(n):.1f}" cy="{py(v):.1f}" r="3" fill="{fill}" stroke="{color}">'
                           f'<title>{escape(f"{engine} {spec} N={n:,}: {v:.4g}")}</title></circle>')
    return out


def table(rows):
    print("| N | spec | engine | build s | index MB | peak RSS MB | QPS | ms/query | R@10 | 1-R@1 | QPS vgloc ÷ FAISS |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: (r["n"], list(dict.fromkeys(x["spec"] for x in rows)).index(r["spec"]), r["engine"] != "vgloc")):
        other = [f for f in rows if f["n"] == r["n"] and f["spec"] == r["spec"] and f["engine"] == "faiss"]
        ratio = f"**{r['qps'] / other[0]['qps']:.2f}**" if r["engine"] == "vgloc" and other else ""
        peak = f"{r['peak_rss_bytes'] / 1e6:,.0f}" if r.get("peak_rss_bytes") else "–"
        print(f"| {r['n']:,} | {r['spec']} | {r['engine']} | {r['build_s']:.1f} | {r['memory_bytes'] / 1e6:,.1f} | {peak} "
              f"| {r['qps']:,.0f} | {r['ms_per_query']:.3f} | {r['recall_at_k']:.3f} | {r['nn_recall_at_1']:.3f} | {ratio} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("reports", nargs="+")
    a = ap.parse_args()
    rows = []
    for path in a.reports:
        if not os.path.exists(path):
            continue
        rep = json.load(open(path))
        for r in rep["rows"]:
            rows.append(dict(r, n=rep["n"]))
    parts = []
    for i, (key, label, scale) in enumerate(PANELS):
        parts += panel(rows, key, label, scale, (i % 2) * W, (i // 2) * H)
    specs = list(dict.fromkeys(r["spec"] for r in rows))
    ly = 2 * H + 16
    legend = []
    for si, spec in enumerate(specs):
        x = 20 + si * 150
        color = COLORS[si % len(COLORS)]
        legend.append(f'<line x1="{x}" y1="{ly}" x2="{x + 20}" y2="{ly}" stroke="{color}" stroke-width="2"/>')
        legend.append(f'<text x="{x + 25}" y="{ly + 4}" font-size="11">{escape(spec)}</text>')
    legend.append(f'<text x="20" y="{ly + 22}" font-size="11">solid ● vgloc · dashed ○ FAISS · dotted grey: cost ∝ N. '
                  f'1000 queries, k = 10, 2 threads, 256-d clustered unit vectors (bench/cost-curve.sh)</text>')
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{2 * W}" height="{2 * H + 40}" font-family="sans-serif">',
           '<rect width="100%" height="100%" fill="white"/>'] + parts + legend + ["</svg>"]
    open(a.out, "w").write("\n".join(svg) + "\n")
    table(rows)


if __name__ == "__main__":
    main()
