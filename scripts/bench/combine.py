"""Joins a candle report (`bench --json`) and a torch report (`torch_bench.py
--json`) into one table; writes it as Markdown and the merged JSON.

    combine.py --candle C1.json [C2.json ...] --torch T1.json [...] --md OUT.md --json OUT.json
               [--command CMD] [--note TEXT]

Each side may come in several files (bench.sh runs one process per thread count
and stage, candle and torch back to back); their `runs` are concatenated.
"""

import argparse
import json
import sys


def index(runs):
    cells = {(c["stage"], c["batch"], c["threads"]): c for r in runs for c in r["cells"]}
    lat = {r["threads"]: r["latency"] for r in runs if r.get("latency")}
    return cells, lat


def load(paths):
    docs = [json.load(open(p)) for p in paths]
    out = dict(docs[0])
    out["runs"] = [r for d in docs for r in d["runs"]]
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--candle", nargs="+", required=True)
    p.add_argument("--torch", nargs="+", required=True)
    p.add_argument("--md")
    p.add_argument("--json")
    p.add_argument("--command", default="")
    p.add_argument("--note", action="append", default=[])
    a = p.parse_args()
    candle, torch = load(a.candle), load(a.torch)
    cc, cl = index(candle["runs"])
    tc, tl = index(torch["runs"])
    order = {"depth": 0, "seg": 1, "fusion": 2}
    keys = sorted(set(cc) & set(tc), key=lambda k: (order.get(k[0], 9), k[1], k[2]))
    rows = []
    for k in keys:
        c, t = cc[k]["samples_per_s"], tc[k]["samples_per_s"]
        rows.append(dict(stage=k[0], batch=k[1], threads=k[2], candle_samples_per_s=c,
                         torch_samples_per_s=t, ratio=c / t))
    lat_rows = []
    for n in sorted(set(cl) & set(tl)):
        lat_rows.append(dict(threads=n, candle_median_ms=cl[n]["median_ms"], candle_p90_ms=cl[n]["p90_ms"],
                             torch_median_ms=tl[n]["median_ms"], torch_p90_ms=tl[n]["p90_ms"],
                             ratio=tl[n]["median_ms"] / cl[n]["median_ms"]))
    versions = sorted({r["version"] for r in candle["runs"] + torch["runs"]})
    m = candle["machine"]
    lines = [f"machine: {m['cpu']} ({m['logical_cpus']} logical CPUs); {', '.join(versions)}"]
    lines += [f"note: {n}" for n in a.note]
    lines.append("")
    lines.append("training samples/s (forward + loss + backward + AdamW step); ratio = candle / torch")
    lines.append("")
    hdr = f"| {'stage':<6} | {'batch':>5} | {'threads':>7} | {'candle samples/s':>16} | {'torch samples/s':>15} | {'ratio':>6} |"
    lines += [hdr, "|" + "|".join("-" * (len(c) + 0) for c in hdr.split("|")[1:-1]) + "|"]
    for r in rows:
        lines.append(f"| {r['stage']:<6} | {r['batch']:>5} | {r['threads']:>7} | {r['candle_samples_per_s']:>16.1f} "
                     f"| {r['torch_samples_per_s']:>15.1f} | {r['ratio']:>6.3f} |")
    if lat_rows:
        lines += ["", "batch-1 fusion inference latency (seg encoder + depth perception + head), ms;"
                  " ratio = torch median / candle median (> 1: candle faster)", ""]
        hdr = (f"| {'threads':>7} | {'candle median':>13} | {'candle p90':>10} | {'torch median':>12} "
               f"| {'torch p90':>9} | {'ratio':>6} |")
        lines += [hdr, "|" + "|".join("-" * len(c) for c in hdr.split("|")[1:-1]) + "|"]
        for r in lat_rows:
            lines.append(f"| {r['threads']:>7} | {r['candle_median_ms']:>13.3f} | {r['candle_p90_ms']:>10.3f} "
                         f"| {r['torch_median_ms']:>12.3f} | {r['torch_p90_ms']:>9.3f} | {r['ratio']:>6.3f} |")
    table = "\n".join(lines)
    print(table)
    if a.md:
        with open(a.md, "w") as f:
            f.write(f"# Benchmark: candle vs PyTorch\n\nCommand: `{a.command}`\n\n{table}\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(command=a.command, notes=a.note, machine=m, versions=versions, training=rows,
                           latency=lat_rows, candle=candle, torch=torch), f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    sys.exit(main())
