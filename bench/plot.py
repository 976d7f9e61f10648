"""Recall vs matching time per query, memory as labels (like the thesis's Fig. 4.2), as a
hand-written SVG from one or more `vgloc bench index --json` reports (one panel each).

    python3 bench/plot.py --out docs/search-recall-vs-time.svg A.json [B.json ...]

y: geographic Recall@1 when the report has positions, else the recall of the exact top-k;
x: milliseconds per query, log scale. One line per (engine, spec) over its knob values;
vgloc solid with filled dots, FAISS dashed with hollow dots. Standard library only.
"""

import argparse
import json
import math
from xml.sax.saxutils import escape

COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf", "#7f7f7f"]
W, H, ML, MR, MT, MB = 560, 420, 60, 20, 40, 50


def panel(rep, title, x0):
    rows = rep["rows"]
    geo = any(r.get("geo_recall_at_1") is not None for r in rows)
    yk = "geo_recall_at_1" if geo else "recall_at_k"
    ys = [r[yk] / (100.0 if geo else 1.0) for r in rows]
    xs = [r["ms_per_query"] for r in rows]
    lo, hi = math.log10(min(xs)) - 0.1, math.log10(max(xs)) + 0.1
    ylo = max(0.0, math.floor(min(ys) * 10) / 10)
    px = lambda v: x0 + ML + (math.log10(v) - lo) / (hi - lo) * (W - ML - MR)
    py = lambda v: MT + (1 - (v - ylo) / (1.0 - ylo + 1e-9)) * (H - MT - MB)
    out = [f'<text x="{x0 + W / 2}" y="20" text-anchor="middle" font-size="14">{escape(title)}</text>']
    out.append(f'<rect x="{x0 + ML}" y="{MT}" width="{W - ML - MR}" height="{H - MT - MB}" fill="none" stroke="#333"/>')
    for e in range(math.floor(lo), math.ceil(hi) + 1):
        for m in (1, 2, 5):
            v = m * 10**e
            if lo <= math.log10(v) <= hi:
                X = px(v)
                out.append(f'<line x1="{X:.1f}" y1="{MT}" x2="{X:.1f}" y2="{H - MB}" stroke="#ddd"/>')
                out.append(f'<text x="{X:.1f}" y="{H - MB + 15}" text-anchor="middle" font-size="10">{v:g}</text>')
    steps = 10
    for i in range(steps + 1):
        v = ylo + (1.0 - ylo) * i / steps
        Y = py(v)
        out.append(f'<line x1="{x0 + ML}" y1="{Y:.1f}" x2="{x0 + W - MR}" y2="{Y:.1f}" stroke="#eee"/>')
        out.append(f'<text x="{x0 + ML - 5}" y="{Y + 3:.1f}" text-anchor="end" font-size="10">{v:.2f}</text>')
    ylabel = "geographic Recall@1" if geo else f"recall of exact top-{rep['k']}"
    out.append(f'<text x="{x0 + W / 2}" y="{H - 12}" text-anchor="middle" font-size="11">matching time per query (ms, log), batch {rep["batch"]}, {rep["threads"]} threads</text>')
    out.append(f'<text transform="translate({x0 + 14},{H / 2}) rotate(-90)" text-anchor="middle" font-size="11">{ylabel}</text>')
    specs = sorted({r["spec"] for r in rows}, key=lambda s: [r["spec"] for r in rows].index(s))
    legend_y = MT + 12
    for si, spec in enumerate(specs):
        color = COLORS[si % len(COLORS)]
        for engine, dash, fill in (("vgloc", "", color), ("faiss", ' stroke-dasharray="5,3"', "white")):
            pts = [r for r in rows if r["spec"] == spec and r["engine"] == engine]
            if not pts:
                continue
            pts.sort(key=lambda r: r["ms_per_query"])
            path = " ".join(f"{px(r['ms_per_query']):.1f},{py(r[yk] / (100.0 if geo else 1.0)):.1f}" for r in pts)
            out.append(f'<polyline points="{path}" fill="none" stroke="{color}" stroke-width="1.5"{dash}/>')
            for r in pts:
                X, Y = px(r["ms_per_query"]), py(r[yk] / (100.0 if geo else 1.0))
                knob = r.get("nprobe") or r.get("ef_search") or ""
                tip = f"{engine} {spec} {knob}: {r['memory_bytes'] / 1e6:.1f} MB"
                out.append(f'<circle cx="{X:.1f}" cy="{Y:.1f}" r="3" fill="{fill}" stroke="{color}"><title>{escape(tip)}</title></circle>')
            # Memory label once per line, at its fastest point.
            r = pts[0]
            X, Y = px(r["ms_per_query"]), py(r[yk] / (100.0 if geo else 1.0))
            dy = -6 if engine == "vgloc" else 12
            out.append(f'<text x="{X + 4:.1f}" y="{Y + dy:.1f}" font-size="9" fill="{color}">{r["memory_bytes"] / 1e6:.1f} MB</text>')
        out.append(f'<line x1="{x0 + W - MR - 150}" y1="{legend_y}" x2="{x0 + W - MR - 130}" y2="{legend_y}" stroke="{color}" stroke-width="2"/>')
        out.append(f'<text x="{x0 + W - MR - 125}" y="{legend_y + 3}" font-size="10">{escape(spec)}</text>')
        legend_y += 13
    out.append(f'<text x="{x0 + W - MR - 150}" y="{legend_y + 6}" font-size="9">solid ● vgloc · dashed ○ FAISS</text>')
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", action="append", default=[])
    ap.add_argument("reports", nargs="+")
    a = ap.parse_args()
    parts = []
    for i, path in enumerate(a.reports):
        rep = json.load(open(path))
        title = a.title[i] if i < len(a.title) else f"{rep['n']} × {rep['dim']} ({rep['metric']}), k={rep['k']}"
        parts += panel(rep, title, i * W)
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W * len(a.reports)}" height="{H}" font-family="sans-serif">',
           '<rect width="100%" height="100%" fill="white"/>'] + parts + ["</svg>"]
    open(a.out, "w").write("\n".join(svg) + "\n")


if __name__ == "__main__":
    main()
