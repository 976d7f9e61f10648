"""Markdown table of a `vgloc bench index --json` report: vgloc and FAISS side by side.

    python3 bench/table.py REPORT.json
"""

import json
import sys


def main():
    rep = json.load(open(sys.argv[1]))
    rows = rep["rows"]
    geo = any(r.get("geo_recall_at_1") is not None for r in rows)
    knob = lambda r: f"nprobe={r['nprobe']}" if r.get("nprobe") else (f"ef={r['ef_search']}" if r.get("ef_search") else "-")
    head = ["spec", "knob", "QPS vgloc / FAISS", "×", "1-R@1", f"R@{rep['k']}"]
    if geo:
        head.append("geo R@1")
    head += ["build s", "MB"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    faiss = {(r["spec"], knob(r)): r for r in rows if r["engine"] == "faiss"}
    for r in rows:
        if r["engine"] != "vgloc":
            continue
        f = faiss.get((r["spec"], knob(r)))
        pair = lambda key, fmt: fmt.format(r[key]) + (" / " + fmt.format(f[key]) if f else "")
        cells = [r["spec"], knob(r), pair("qps", "{:.0f}"), f"{r['qps'] / f['qps']:.2f}" if f else "-",
                 pair("nn_recall_at_1", "{:.3f}"), pair("recall_at_k", "{:.3f}")]
        if geo:
            cells.append(pair("geo_recall_at_1", "{:.1f}"))
        cells += [pair("build_s", "{:.2f}"), f"{r['memory_bytes'] / 1e6:.2f}" + (f" / {f['memory_bytes'] / 1e6:.2f}" if f else "")]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
