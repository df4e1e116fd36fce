"""PyTorch side of the benchmark (docs/performance.md).

    torch_bench.py --batch 8,32,128 --threads 2 --seconds 3 --json out.json
    torch_bench.py --check DIR   # DIR written by `bench --export-dir DIR --export-only`

Same workloads, batch sizes and timing loop as crates/fusion-core/src/bench:
training step = forward + loss + backward + AdamW step (PyTorch defaults
lr 1e-3, wd 0.01), on one fixed synthetic batch; `measure` warms up for at least
one step and `warmup` seconds, then times steps until `seconds` have passed and
at least `min_steps` ran. Batch-1 fusion latency runs under `torch.inference_mode`.
Prints one JSON object per thread count (the `ThreadRun` schema of report.rs).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

from torch_models import DepthNet, FusionHead, HealthHead, SegNet, mean_entropy

SIDE, N_CLASSES = 128, 8


def quantile(values, q):
    v = sorted(values)
    return v[round(min(max(q, 0.0), 1.0) * (len(v) - 1))]


def measure(warmup, seconds, min_steps, step):
    t0 = time.perf_counter()
    warmup_steps = 0
    while warmup_steps == 0 or time.perf_counter() - t0 < warmup:
        step()
        warmup_steps += 1
    step_s = []
    start = time.perf_counter()
    while len(step_s) < min_steps or time.perf_counter() - start < seconds:
        t = time.perf_counter()
        step()
        step_s.append(time.perf_counter() - t)
    return warmup_steps, step_s, time.perf_counter() - start


def train_step(stage, b, gen):
    if stage == "depth":
        net = DepthNet()
        x = torch.rand(b, 1, SIDE, SIDE, generator=gen)
        y = torch.rand(b, 1, generator=gen) * 2 - 1
        loss_fn = lambda: F.huber_loss(net(x), y, delta=1.0)
    elif stage == "seg":
        net = SegNet(N_CLASSES)
        x = torch.rand(b, 3, SIDE, SIDE, generator=gen)
        t = torch.randint(0, N_CLASSES, (b, SIDE, SIDE), generator=gen)
        loss_fn = lambda: F.cross_entropy(net(x), t)
    elif stage == "fusion":
        net = FusionHead()
        d = torch.randn(b, 5, generator=gen)
        e = torch.randn(b, 64, generator=gen)
        y = torch.rand(b, 1, generator=gen) * 2 - 1
        loss_fn = lambda: F.huber_loss(net(d, e), y, delta=1.0)
    else:
        raise ValueError(stage)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        opt.step()
        return loss.item()

    return step


def run(args, threads):
    torch.set_num_threads(threads)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cells = []
    for stage in [s for s in args.stages if s not in ("fusion-infer", "health-infer")]:
        for b in args.batch:
            step = train_step(stage, b, gen)
            warm, step_s, total = measure(args.warmup, args.seconds, args.min_steps, step)
            cell = dict(
                stage=stage, batch=b, threads=threads,
                samples_per_s=b * len(step_s) / total, steps=len(step_s), warmup_steps=warm,
                total_s=total, step_ms_median=quantile(step_s, 0.5) * 1e3,
                step_ms_p90=quantile(step_s, 0.9) * 1e3,
            )
            print(f"  {stage:<8} batch {b:>4}  threads {threads}  {cell['samples_per_s']:>9.1f} samples/s"
                  f"  ({len(step_s)} steps)", file=sys.stderr)
            cells.append(cell)
    def batch1(name, head, infer):
        """Batch-1 latency of `infer(seg, depth, head, rgb, dep)` on one fixed synthetic frame."""
        seg, depth = SegNet(N_CLASSES).eval(), DepthNet().eval()
        head = head.eval()
        rgb = torch.rand(1, 3, SIDE, SIDE, generator=gen)
        dep = torch.rand(1, 1, SIDE, SIDE, generator=gen)

        def step():
            with torch.inference_mode():
                return infer(seg, depth, head, rgb, dep).tolist()

        warm, step_s, _ = measure(args.warmup, args.seconds, args.latency_runs, step)
        lat = dict(threads=threads, median_ms=quantile(step_s, 0.5) * 1e3,
                   p90_ms=quantile(step_s, 0.9) * 1e3, runs=len(step_s), warmup_runs=warm)
        print(f"  {name} batch    1  threads {threads}  median {lat['median_ms']:.3f} ms"
              f"  p90 {lat['p90_ms']:.3f} ms  ({len(step_s)} runs)", file=sys.stderr)
        return lat

    def fusion_step(seg, depth, head, rgb, dep):
        return head(depth.features(dep), seg.encode(rgb))

    def health_step(seg, depth, head, rgb, dep):
        # The gated health head with its signals, as crates/fusion-core/src/bench/workloads.rs.
        e, appearance = seg.encoder.forward_with_appearance(rgb)
        entropy = mean_entropy(seg.decoder(e))
        probes = torch.cat([entropy[:, None], appearance, (dep <= 0).float().mean().reshape(1, 1),
                            (dep >= 1).float().mean().reshape(1, 1)], 1)
        steer, _ = head(depth.features(dep), e, probes)
        return steer

    latency = batch1("fusion-infer", FusionHead(), fusion_step) if "fusion-infer" in args.stages else None
    health_head = HealthHead()
    # As crates/fusion-core/src/bench/workloads.rs (BENCH_FUSED_WEIGHT): both paths run.
    health_head.health.gate.fused_weight.fill_(0.75)
    health_latency = (batch1("health-infer", health_head, health_step)
                      if "health-infer" in args.stages else None)
    return dict(framework="torch", version=f"torch {torch.__version__}", threads=threads,
                reported_threads=torch.get_num_threads(), cells=cells, latency=latency,
                health_latency=health_latency)


def run_isolated(threads):
    """One fresh process per thread count, as the candle bench does (OpenMP and
    MKL size their pools from these variables when they start)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    argv = [a for a in sys.argv[1:]]
    for flag in ("--threads", "--json"):
        while flag in argv:
            i = argv.index(flag)
            del argv[i : i + 2]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run.json")
        subprocess.run([sys.executable, __file__, *argv, "--threads", str(threads), "--json", out],
                       env=env, check=True)
        with open(out) as f:
            return json.load(f)["runs"][0]


def check(directory, tol=1e-4):
    """Loads our weight files strictly and compares forward outputs to ours."""
    from safetensors.torch import load_file

    seg, depth, head = SegNet(N_CLASSES), DepthNet(), FusionHead()
    for model, name in ((seg, "seg"), (depth, "depth"), (head, "fusion")):
        model.load_state_dict(load_file(f"{directory}/{name}.safetensors"), strict=True)
        model.eval()
    io = load_file(f"{directory}/io.safetensors")
    with torch.no_grad():
        ours = {
            "seg_embedding": seg.encode(io["rgb"]),
            "seg_logits": seg(io["rgb"]),
            "depth_features": depth.features(io["depth"]),
            "depth_steer": depth(io["depth"]),
            "fusion_steer": head(io["depth_features"], io["seg_embedding"]),
        }
    health = HealthHead()
    health.load_state_dict(load_file(f"{directory}/health.safetensors"), strict=True)
    health.eval()
    with torch.no_grad():
        e, appearance = seg.encoder.forward_with_appearance(io["health_rgb"])
        dep = io["health_depth"]
        probes = torch.cat([mean_entropy(seg.decoder(e))[:, None], appearance,
                            (dep <= 0).float().flatten(1).mean(1, keepdim=True),
                            (dep >= 1).float().flatten(1).mean(1, keepdim=True)], 1)
        ours["health_depth_features"] = depth.features(dep)
        ours["health_embedding"] = e
        ours["health_probes"] = probes
        # The head on candle's inputs, so its check does not inherit the producers' last bits.
        d_in, e_in, q_in = io["health_depth_features"], io["health_embedding"], io["health_probes"]
        steer, log_b = health(d_in, e_in, q_in)
        ours["health_steer"], ours["health_log_scale"] = steer, log_b
        ours["health_gate_margin"] = health.gate_margins(d_in, e_in, q_in)
    m = ours["health_gate_margin"]
    paths = {k: int(v.sum()) for k, v in (("none", (m[:, 0] <= 0) & (m[:, 1] <= 0)),
                                          ("depth", (m[:, 0] > 0) & (m[:, 1] <= 0)),
                                          ("rgb", (m[:, 0] <= 0) & (m[:, 1] > 0)),
                                          ("both", (m[:, 0] > 0) & (m[:, 1] > 0)))}
    g = health.health.gate
    both = (m[:, 0] > 0) & (m[:, 1] > 0)
    rgb_kept = both & (m[:, 1] / (g.rgb.threshold - g.rgb.median).clamp_min(1e-3)
                       < m[:, 0] / (g.depth.threshold - g.depth.median).clamp_min(1e-3))
    paths["both, RGB kept"], paths["both, depth net"] = int(rgb_kept.sum()), int((both & ~rgb_kept).sum())
    print(f"check: health gate paths over {m.shape[0]} frames: {paths}", file=sys.stderr)
    worst = 0.0
    for name, t in ours.items():
        want = io[name]
        if t.shape != want.shape:
            sys.exit(f"check: {name}: torch shape {tuple(t.shape)} != candle {tuple(want.shape)}")
        diff = (t - want).abs().max().item()
        worst = max(worst, diff)
        print(f"check: {name:<15} {str(tuple(t.shape)):<18} max |torch - candle| = {diff:.2e}", file=sys.stderr)
    if worst > tol:
        sys.exit(f"check: FAILED, max difference {worst:.2e} > {tol:.0e}")
    print(f"check: strict load ok, outputs match to {tol:.0e} (worst {worst:.2e})", file=sys.stderr)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ints = lambda s: [int(v) for v in s.split(",")]
    p.add_argument("--batch", type=ints, default=[8, 32, 128])
    p.add_argument("--threads", type=ints, default=[1, 2])
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--warmup", type=float, default=1.0)
    p.add_argument("--min-steps", type=int, default=2)
    p.add_argument("--latency-runs", type=int, default=50)
    p.add_argument("--stages", type=lambda s: s.split(","), default=["depth", "seg", "fusion", "fusion-infer", "health-infer"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write {runs: [...]} here")
    p.add_argument("--check", metavar="DIR", help="strict-load and compare against `bench --export-dir DIR`")
    args = p.parse_args()
    if args.check:
        check(args.check)
        return
    if len(args.threads) == 1:
        runs = [run(args, args.threads[0])]
    else:
        runs = [run_isolated(n) for n in args.threads]
    out = dict(runs=runs)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    else:
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
