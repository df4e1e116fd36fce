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


def index(runs, kernels=None, latency="latency"):
    """Cells and latencies (the runs' `latency` key: `latency` for
    fusion-infer, `health_latency` for health-infer) of the runs with these
    candle kernels (None: all, for torch; candle runs from before the kernel
    choice count as "candle")."""
    runs = [r for r in runs if kernels is None or r.get("kernels", "candle") == kernels]
    cells = {(c["stage"], c["batch"], c["threads"]): c for r in runs for c in r["cells"]}
    lat = {r["threads"]: r[latency] for r in runs if r.get(latency)}
    return cells, lat


def latency_rows(fl, sl, tl):
    """Rows of batch-1 medians and p90s by thread count: fused, stock, torch."""
    nan = float("nan")
    rows = []
    for n in sorted((set(fl) | set(sl)) & set(tl)):
        med = lambda d: d[n]["median_ms"] if n in d else nan
        p90 = lambda d: d[n]["p90_ms"] if n in d else nan
        rows.append(dict(threads=n, fused_median_ms=med(fl), fused_p90_ms=p90(fl),
                         candle_median_ms=med(sl), candle_p90_ms=p90(sl),
                         torch_median_ms=tl[n]["median_ms"], torch_p90_ms=tl[n]["p90_ms"],
                         ratio=tl[n]["median_ms"] / med(fl)))
    return rows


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
    fc, fl = index(candle["runs"], "fused")
    sc, sl = index(candle["runs"], "candle")
    tc, tl = index(torch["runs"])
    order = {"depth": 0, "seg": 1, "fusion": 2}
    keys = sorted((set(fc) | set(sc)) & set(tc), key=lambda k: (order.get(k[0], 9), k[1], k[2]))
    nan = float("nan")
    sps = lambda d, k: d[k]["samples_per_s"] if k in d else nan
    rows = []
    for k in keys:
        f, c, t = sps(fc, k), sps(sc, k), tc[k]["samples_per_s"]
        rows.append(dict(stage=k[0], batch=k[1], threads=k[2], fused_samples_per_s=f,
                         candle_samples_per_s=c, torch_samples_per_s=t, ratio=f / t, stock_ratio=c / t))
    lat_rows = latency_rows(fl, sl, tl)
    health_rows = latency_rows(*(index(runs, k, "health_latency")[1] for runs, k in
                                 ((candle["runs"], "fused"), (candle["runs"], "candle"), (torch["runs"], None))))
    versions = sorted({r["version"] for r in candle["runs"] + torch["runs"]})
    m = candle["machine"]
    lines = [f"machine: {m['cpu']} ({m['logical_cpus']} logical CPUs); {', '.join(versions)}"]
    lines += [f"note: {n}" for n in a.note]
    lines.append("")
    lines.append("training samples/s (forward + loss + backward + AdamW step). fused = candle with this "
                 "project's conv kernels (the default), stock = candle's own ops; ratio = fused / torch, "
                 "stock ratio = stock / torch")
    lines.append("")
    cols = [("stage", 6, "s"), ("batch", 5, "d"), ("threads", 7, "d"), ("fused", 10, ".1f"),
            ("stock", 10, ".1f"), ("torch", 10, ".1f"), ("ratio", 6, ".3f"), ("stock ratio", 11, ".3f")]
    keys_r = ["stage", "batch", "threads", "fused_samples_per_s", "candle_samples_per_s",
              "torch_samples_per_s", "ratio", "stock_ratio"]
    def table(cols, keys_r, rows):
        out = ["| " + " | ".join(f"{n:<{w}}" if f == "s" else f"{n:>{w}}" for n, w, f in cols) + " |",
               "|" + "|".join("-" * (w + 2) for _, w, _ in cols) + "|"]
        for r in rows:
            out.append("| " + " | ".join(f"{r[k]:<{w}{f}}" if f == "s" else f"{r[k]:>{w}{f}}"
                                         for (_, w, f), k in zip(cols, keys_r)) + " |")
        return out
    lines += table(cols, keys_r, rows)
    # One paper-scale epoch (8000 samples) of training compute, from the samples/s above.
    ep = [dict(stage=r["stage"], batch=r["batch"], threads=r["threads"],
               fused=8000 / r["fused_samples_per_s"], stock=8000 / r["candle_samples_per_s"],
               torch=8000 / r["torch_samples_per_s"]) for r in rows]
    lines += ["", "one paper-scale epoch (8000 samples), seconds of training compute = 8000 / samples/s "
              "(excludes data loading: decoding is measured by the data cache work, not here)", ""]
    lines += table([("stage", 6, "s"), ("batch", 5, "d"), ("threads", 7, "d"), ("fused s", 10, ".2f"),
                    ("stock s", 10, ".2f"), ("torch s", 10, ".2f")],
                   ["stage", "batch", "threads", "fused", "stock", "torch"], ep)
    latency_tables = [
        (lat_rows, "batch-1 fusion inference latency (seg encoder + depth perception + head), ms;"),
        (health_rows, "batch-1 health-head inference latency (the gated health head of "
                      "fusion-health-gate.toml with its health signals: seg encoder and decoder entropy, "
                      "depth perception and fractions, Mahalanobis distances, gate, depth-net fallback), ms;"),
    ]
    for rows_l, title in latency_tables:
        if not rows_l:
            continue
        lines += ["", title + " ratio = torch median / fused median (> 1: candle faster)", ""]
        lines += table([("threads", 7, "d"), ("fused median", 12, ".3f"), ("fused p90", 9, ".3f"),
                        ("stock median", 12, ".3f"), ("stock p90", 9, ".3f"), ("torch median", 12, ".3f"),
                        ("torch p90", 9, ".3f"), ("ratio", 6, ".3f")],
                       ["threads", "fused_median_ms", "fused_p90_ms", "candle_median_ms", "candle_p90_ms",
                        "torch_median_ms", "torch_p90_ms", "ratio"], rows_l)
    serve_rows = [dict(transport=l["transport"], kernels=r.get("kernels", "candle"), threads=r["threads"],
                       median_ms=l["latency"]["median_ms"], p90_ms=l["latency"]["p90_ms"],
                       server_ms=l["server_ms_median"], runs=l["latency"]["runs"])
                  for r in candle["runs"] for l in r.get("serve", [])]
    if serve_rows:
        lines += ["", "policy server (`drive`) round trip of one 128x128 frame in CARLA's BGRA layout, ms "
                  "(client: request written to reply read; server: its decoding + inference), candle only", ""]
        lines += table([("transport", 9, "s"), ("kernels", 7, "s"), ("threads", 7, "d"), ("median", 8, ".3f"),
                        ("p90", 8, ".3f"), ("server", 8, ".3f"), ("runs", 6, "d")],
                       ["transport", "kernels", "threads", "median_ms", "p90_ms", "server_ms", "runs"], serve_rows)
    table = "\n".join(lines)
    print(table)
    if a.md:
        with open(a.md, "w") as f:
            f.write(f"# Benchmark: candle vs PyTorch\n\nCommand: `{a.command}`\n\n{table}\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(command=a.command, notes=a.note, machine=m, versions=versions, training=rows,
                           epoch_8000=ep, latency=lat_rows, health_latency=health_rows, serve=serve_rows, candle=candle, torch=torch), f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    sys.exit(main())
