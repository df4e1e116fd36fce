#!/usr/bin/env python3
"""Offline check: how well could a label-free pair signal see a swapped RGB image?

Reads two feature banks written by fusion-train / evaluate
(`<dataset>/.cache/bank-*.safetensors` or $FUSION_CACHE_DIR: rows 0..n-1 are
the samples' own depth features and seg embeddings, n from the file's
`fusion.bank.n`; the rows after them, the blank input and any corrupted
rows, are not read)
and scores three detectors of a swapped pair (the embedding of another
frame beside this frame's depth features), each fitted on the clean
training rows only (every fifth episode of 200 frames held out):

  linear       residual Mahalanobis of the depth features given the
               embedding under a linear regression (what the head's
               `cross_sensor` signal is, without its shrinkage);
  mlp-reg      the same with an MLP regression;
  contrastive  an MLP told matched pairs from pairs shuffled within the
               clean training rows (self-supervised: shuffling makes the
               negatives, no failure label).

Prints the AUROC of each on the training bank's held-out episodes (random
swaps) and on the test bank (random swaps, and the evaluation catalogue's
swap: the sample half the set away). Needs numpy, torch and safetensors
(the bench's venv: scripts/bench/torch_bench.py).

  python scripts/analysis/swap_detectors.py TRAIN_BANK TEST_BANK
"""
import argparse

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import load_file


def auroc(pos, neg):
    s = np.concatenate([pos, neg])
    r = s.argsort().argsort() + 1
    return (r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg))


def samples(path):
    """The bank's clean rows: (embeddings [n, 64], depth features [n, 5])."""
    with safe_open(path, "np") as f:
        n = int(f.metadata()["fusion.bank.n"])
    t = load_file(path)
    return t["rgb.values"][:n], t["depth.values"][:n]


def mlp(i, o, h=64):
    return torch.nn.Sequential(
        torch.nn.Linear(i, h), torch.nn.ReLU(), torch.nn.Linear(h, h), torch.nn.ReLU(), torch.nn.Linear(h, o)
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("train_bank")
    ap.add_argument("test_bank")
    ap.add_argument("--episode-frames", type=int, default=200)
    a = ap.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    E, D = samples(a.train_bank)
    Et, Dt = samples(a.test_bank)
    val = (np.arange(len(E)) // a.episode_frames) % 5 == 0
    trn = ~val
    m = len(Et)
    mu_e, sd_e = E[trn].mean(0), E[trn].std(0) + 1e-6
    mu_d, sd_d = D[trn].mean(0), D[trn].std(0) + 1e-6
    ne = lambda x: (x - mu_e) / sd_e
    nd = lambda x: (x - mu_d) / sd_d

    X = np.c_[ne(E[trn]), np.ones(trn.sum())]
    Y = nd(D[trn])
    B = np.linalg.lstsq(X, Y, rcond=None)[0]
    P = np.linalg.inv(np.cov((Y - X @ B).T) + 1e-6 * np.eye(D.shape[1]))

    def linear(e, d):
        r = nd(d) - np.c_[ne(e), np.ones(len(e))] @ B
        return np.einsum("ij,jk,ik->i", r, P, r)

    xe, xd = torch.tensor(ne(E[trn])), torch.tensor(nd(D[trn]))
    f = mlp(E.shape[1], D.shape[1])
    opt = torch.optim.AdamW(f.parameters(), 1e-3, weight_decay=1e-2)
    for _ in range(3000):
        k = torch.randint(0, len(xe), (256,))
        loss = ((f(xe[k]) - xd[k]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        Pm = np.linalg.inv(np.cov((xd - f(xe)).numpy().T) + 1e-6 * np.eye(D.shape[1]))

    def mlp_reg(e, d):
        with torch.no_grad():
            r = nd(d) - f(torch.tensor(ne(e))).numpy()
        return np.einsum("ij,jk,ik->i", r, Pm, r)

    g = mlp(E.shape[1] + D.shape[1], 1)
    opt = torch.optim.AdamW(g.parameters(), 1e-3, weight_decay=1e-2)
    for _ in range(4000):
        k = torch.randint(0, len(xe), (256,))
        j = torch.randint(0, len(xe), (256,))
        x = torch.cat([torch.cat([xe[k], xd[k]], 1), torch.cat([xe[j], xd[k]], 1)])
        y = torch.cat([torch.zeros(256), torch.ones(256)])
        loss = torch.nn.functional.binary_cross_entropy_with_logits(g(x).squeeze(1), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def contrastive(e, d):
        with torch.no_grad():
            return g(torch.tensor(np.c_[ne(e), nd(d)]).float()).squeeze(1).numpy()

    detectors = [("linear", linear), ("mlp-reg", mlp_reg), ("contrastive", contrastive)]

    def report(name, e, d, swapped):
        scores = " ".join(f"{k} {auroc(fn(swapped, d), fn(e, d)):.3f}" for k, fn in detectors)
        print(f"{name:32s} {scores}")

    Ev, Dv = E[val], D[val]
    i = np.arange(len(Ev))
    report("train bank, held out, random", Ev, Dv, Ev[(i + rng.integers(1, len(Ev), len(Ev))) % len(Ev)])
    i = np.arange(m)
    report("test bank, random", Et, Dt, Et[(i + rng.integers(1, m, m)) % m])
    report("test bank, half the set away", Et, Dt, Et[(i + m // 2) % m])


if __name__ == "__main__":
    main()
