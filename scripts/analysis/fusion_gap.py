"""Where the fused path of a head loses to its RGB-only path (docs/results.md,
"Both sensors is not the best ClearNoon cell").

Reads an `evaluate` predictions.csv (ClearNoon rows) and prints, per model and
seed, the Huber loss (x 1e-3) of the both / RGB-only / depth-only paths over
every frame, over turning (|steer| >= 0.05) and straight frames and over bins
of the frame index (the test drives' turns run between frames ~45 and ~90);
the least-squares fit of the both-prediction on the two single-sensor ones
(how much the fused path leans on depth) beside the fit of the target on them
(how much it should); and the mean prediction signed by the turn to come in
the frames before it. With --val EP,EP,... (an evaluate run over
train-fusion/, the heads' own training set), rows are split into the heads'
training and validation episodes instead of frame bins.

  python3 scripts/analysis/fusion_gap.py runs/paper/eval/predictions.csv \
      --dataset data/paper/test-ClearNoon --models conditional "conditional, blank RGB"
"""
import argparse
import collections
import csv
import json

import numpy as np


def huber_e3(e):
    a = np.abs(e)
    return float(np.where(a < 1, 0.5 * e * e, a - 0.5).mean() * 1e3) if len(e) else float("nan")


def fit(preds, y):
    x = np.stack([preds["rgb-only"], preds["depth-only"], np.ones_like(y)], 1)
    c, *_ = np.linalg.lstsq(x, y, rcond=None)
    return c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("predictions")
    ap.add_argument("--dataset", help="test set folder (dataset.json: the turn of each episode)")
    ap.add_argument("--models", nargs="*")
    ap.add_argument("--val", help="comma-separated validation episodes of the heads")
    args = ap.parse_args()
    rows = collections.defaultdict(dict)
    with open(args.predictions) as f:
        for r in csv.DictReader(f):
            if r["weather"] != "ClearNoon" or (args.models and r["model"] not in args.models):
                continue
            key = (r["episode"], int(r["frame"]))
            rows[(r["model"], r["seed"], r["sensors"])][key] = (float(r["target"]), float(r["prediction"]))
    turn_sign = {}
    if args.dataset:
        info = json.load(open(f"{args.dataset}/dataset.json"))
        for e in info["episodes"]:
            sc = e.get("scenario") or {}
            turn_sign[e["id"]] = {"right": 1, "left": -1}.get(sc.get("turn"), 0)
    val = set(args.val.split(",")) if args.val else None
    for model, seed in sorted({(m, s) for m, s, _ in rows}):
        keys = sorted(rows[(model, seed, "both")])
        t = np.array([rows[(model, seed, "both")][k][0] for k in keys])
        p = {s: np.array([rows[(model, seed, s)][k][1] for k in keys]) for s in ("both", "rgb-only", "depth-only")}
        frame = np.array([k[1] for k in keys])
        turning = np.abs(t) >= 0.05
        if val is not None:
            held = np.array([k[0] in val for k in keys])
            parts = [("train", ~held), ("val", held), ("val turning", held & turning), ("val straight", held & ~turning)]
        else:
            parts = [("all", frame >= 0), ("turning", turning), ("straight", ~turning)]
            parts += [(f"frames {a}-{b}", (frame >= a) & (frame < b)) for a, b in
                      [(0, 30), (30, 45), (45, 60), (60, 75), (75, 90), (90, 120), (120, 150)]]
        print(f"{model}, seed {seed}")
        for name, m in parts:
            sub = {s: v[m] for s, v in p.items()}
            cb, ct = fit(sub, sub["both"]), fit(sub, t[m])
            losses = " ".join(f"{s} {huber_e3(sub[s] - t[m]):.2f}" for s in sub)
            print(f"  {name:16s} ({m.mean():.2f} of rows) {losses} | both ~ {cb[0]:.2f} rgb + {cb[1]:.2f} depth;"
                  f" target ~ {ct[0]:.2f} rgb + {ct[1]:.2f} depth")
        if turn_sign:
            sign = np.array([turn_sign.get(k[0], 0) for k in keys])
            m = (frame >= 38) & (frame < 45)
            signed = " ".join(f"{s} {np.mean((p[s] * sign)[m]):+.3f}" for s in p)
            print(f"  frames 38-45, prediction signed by the coming turn (target {np.mean(np.abs(t[m])):.3f}): {signed}")


if __name__ == "__main__":
    main()
