//! The custom CPU kernels against candle's stock ops: forward outputs and
//! input / weight / bias gradients on random inputs of every shape the models
//! use, and short training runs of both conv nets with either kernel set.
//!
//! Tolerance: `max |ours - stock| <= 1e-4 * max |stock|` per tensor (relative to
//! the tensor's largest magnitude; elementwise relative error is meaningless
//! for entries near zero). Summation orders differ, so bit equality is not
//! expected.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fusion_core::models::fusion::{is_trained, GateFallback};
use fusion_core::models::health;
use fusion_core::models::{
    build_initialised, init_pytorch_default, CondActivation, DepthNet, DepthNetConfig,
    FusionConfig, FusionHead, FusionMode, SegNet, SegNetConfig,
};
use fusion_core::ops::{conv2d, conv2d_stock, conv_transpose2d, conv_transpose2d_stock, Kernels};
use fusion_core::train::loss::laplace_nll;
use fusion_core::train::{
    huber, pixel_cross_entropy_stock, pixel_cross_entropy_with, AdamW, AdamWConfig, Gradients,
};
use fusion_sim::Rng;

fn randn(rng: &mut Rng, shape: &[usize], scale: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| (rng.normal() * scale) as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// `max |a - b| / max |b|`.
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let m = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / m.to_scalar::<f32>().unwrap().max(1e-20)
}

type Op = fn(&Tensor, &Tensor, &Tensor, usize, usize, bool) -> candle_core::Result<Tensor>;

/// Forward and every gradient of `ours` vs `stock` on one random problem.
/// `x_is_data`: the input is plain data (a first layer), so no input gradient
/// may be produced.
#[allow(clippy::too_many_arguments)]
fn compare(
    what: &str,
    ours: Op,
    stock: Op,
    x_shape: &[usize],
    w_shape: &[usize],
    (s, p, relu): (usize, usize, bool),
    x_is_data: bool,
    seed: u64,
) {
    let mut rng = Rng::new(seed);
    let x = randn(&mut rng, x_shape, 1.0);
    let fan: usize = w_shape[1..].iter().product();
    let w = Var::from_tensor(&randn(&mut rng, w_shape, 1.0 / (fan as f64).sqrt())).unwrap();
    let co = if what.contains("transpose") {
        w_shape[1]
    } else {
        w_shape[0]
    };
    let b = Var::from_tensor(&randn(&mut rng, &[co], 0.1)).unwrap();
    let xv = Var::from_tensor(&x).unwrap();
    let xin = if x_is_data {
        x.clone()
    } else {
        xv.as_tensor().clone()
    };

    let y1 = ours(&xin, w.as_tensor(), b.as_tensor(), s, p, relu).unwrap();
    let y2 = stock(&xin, w.as_tensor(), b.as_tensor(), s, p, relu).unwrap();
    let r = randn(&mut rng, y2.dims(), 1.0);
    let e = rel_diff(&y1, &y2);
    assert!(e <= 1e-4, "{what} {x_shape:?}: forward off by {e}");

    let g1 = (&y1 * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (&y2 * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, var) in [("weight", &w), ("bias", &b)] {
        let e = rel_diff(g1.get(var).unwrap(), g2.get(var).unwrap());
        assert!(e <= 1e-4, "{what} {x_shape:?}: {name} gradient off by {e}");
    }
    if x_is_data {
        assert!(g1.get(&x).is_none(), "{what}: gradient of plain input data");
    } else {
        let e = rel_diff(g1.get(&xv).unwrap(), g2.get(&xv).unwrap());
        assert!(e <= 1e-4, "{what} {x_shape:?}: input gradient off by {e}");
    }
}

#[test]
fn conv2d_matches_candle_on_every_model_shape() {
    // Seg encoder: k4 s2 p1, 3-16-32-64-128, 128x128 down to 16x16 inputs.
    let seg = [(3, 16, 128), (16, 32, 64), (32, 64, 32), (64, 128, 16)];
    for (i, (ci, co, h)) in seg.into_iter().enumerate() {
        for relu in [true, false] {
            let first = i == 0;
            compare(
                "conv2d",
                conv2d,
                conv2d_stock,
                &[3, ci, h, h],
                &[co, ci, 4, 4],
                (2, 1, relu),
                first,
                i as u64,
            );
        }
    }
    // Depth perception: k5 s2 p0, 5 filters, on 128, 31 and 7.
    for (i, (ci, h)) in [(1, 128), (5, 31), (5, 7)].into_iter().enumerate() {
        for relu in [true, false] {
            compare(
                "conv2d",
                conv2d,
                conv2d_stock,
                &[3, ci, h, h],
                &[5, ci, 5, 5],
                (2, 0, relu),
                i == 0,
                10 + i as u64,
            );
        }
    }
    // The first layer with an input that does need its gradient, batch 1.
    compare(
        "conv2d",
        conv2d,
        conv2d_stock,
        &[1, 1, 128, 128],
        &[5, 1, 5, 5],
        (2, 0, true),
        false,
        20,
    );
    compare(
        "conv2d",
        conv2d,
        conv2d_stock,
        &[1, 3, 128, 128],
        &[16, 3, 4, 4],
        (2, 1, true),
        false,
        21,
    );
}

#[test]
fn conv_transpose2d_matches_candle_on_every_model_shape() {
    // Seg decoder: k4 s2 p1, 128-64-32-16-8 classes, 8x8 up to 128x128; ReLU
    // on all but the last.
    let dec = [(128, 64, 8), (64, 32, 16), (32, 16, 32), (16, 8, 64)];
    for (i, (ci, co, h)) in dec.into_iter().enumerate() {
        for relu in [true, false] {
            compare(
                "conv_transpose2d",
                conv_transpose2d,
                conv_transpose2d_stock,
                &[3, ci, h, h],
                &[ci, co, 4, 4],
                (2, 1, relu),
                false,
                30 + i as u64,
            );
        }
    }
    compare(
        "conv_transpose2d",
        conv_transpose2d,
        conv_transpose2d_stock,
        &[2, 3, 5, 6],
        &[3, 2, 3, 3],
        (1, 1, true),
        true,
        40,
    );
}

#[test]
fn custom_ops_reject_mismatched_shapes() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 3, 8, 8), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((4, 2, 3, 3), DType::F32, &dev).unwrap();
    let b = Tensor::zeros(4, DType::F32, &dev).unwrap();
    assert!(conv2d(&x, &w, &b, 1, 0, false).is_err());
    let w = Tensor::zeros((4, 3, 9, 9), DType::F32, &dev).unwrap();
    assert!(conv2d(&x, &w, &b, 1, 0, false).is_err());
    let w = Tensor::zeros((2, 4, 3, 3), DType::F32, &dev).unwrap();
    assert!(conv_transpose2d(&x, &w, &b, 1, 0, false).is_err());
}

fn build<T>(seed: u64, f: impl FnOnce(VarBuilder) -> candle_core::Result<T>) -> (VarMap, T) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = f(vb).unwrap();
    init_pytorch_default(&vm, &mut Rng::new(seed)).unwrap();
    (vm, model)
}

/// Loss after each of `steps` AdamW steps on one fixed batch.
fn train_losses<M>(
    steps: usize,
    make: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    loss: impl Fn(&M) -> Tensor,
) -> Vec<f32> {
    let (vm, net) = build(7, make);
    let mut opt = AdamW::from_varmap(&vm, AdamWConfig::default()).unwrap();
    (0..steps)
        .map(|_| {
            let l = loss(&net);
            opt.backward_step(&l).unwrap();
            l.to_scalar::<f32>().unwrap()
        })
        .collect()
}

#[test]
fn depth_net_trains_to_the_same_loss_with_either_kernels() {
    let mut rng = Rng::new(3);
    let x = randn(&mut rng, &[16, 1, 128, 128], 1.0).abs().unwrap();
    let y = randn(&mut rng, &[16, 1], 0.5);
    let run = |kernels| {
        let cfg = DepthNetConfig {
            kernels,
            ..Default::default()
        };
        train_losses(
            30,
            |vb| DepthNet::new(&cfg, vb),
            |n| huber(&n.forward(&x).unwrap(), &y).unwrap(),
        )
    };
    let (fused, stock) = (run(Kernels::Fused), run(Kernels::Candle));
    assert!(fused[29] < fused[0], "fused did not learn: {fused:?}");
    for (i, (a, b)) in fused.iter().zip(&stock).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "step {i}: {a} vs {b}"
        );
    }
}

#[test]
fn seg_net_trains_to_the_same_loss_with_either_kernels() {
    let mut rng = Rng::new(4);
    let x = randn(&mut rng, &[4, 3, 128, 128], 1.0);
    let ids: Vec<u8> = (0..4 * 128 * 128).map(|_| rng.below(8) as u8).collect();
    let t = Tensor::from_vec(ids, (4, 128, 128), &Device::Cpu).unwrap();
    let run = |kernels| {
        let cfg = SegNetConfig {
            kernels,
            ..Default::default()
        };
        let loss = |n: &SegNet| {
            pixel_cross_entropy_with(&n.forward(&x).unwrap(), &t, None, kernels).unwrap()
        };
        train_losses(6, |vb| SegNet::new(&cfg, vb), loss)
    };
    let (fused, stock) = (run(Kernels::Fused), run(Kernels::Candle));
    assert!(fused[5] < fused[0], "fused did not learn: {fused:?}");
    for (i, (a, b)) in fused.iter().zip(&stock).enumerate() {
        assert!((a - b).abs() <= 1e-4 * b.abs(), "step {i}: {a} vs {b}");
    }
    // The fused whole-net step seg-train takes on the CPU, step for step.
    let (vm, net) = build(7, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let mut opt = AdamW::from_varmap(&vm, AdamWConfig::default()).unwrap();
    for (i, b) in stock.iter().enumerate() {
        let (a, grads) = net.fused_loss_and_grads(&x, &t, None).unwrap().unwrap();
        opt.step(&grads).unwrap();
        assert!(
            (a - b).abs() <= 1e-4 * b.abs(),
            "fused step {i}: {a} vs {b}"
        );
    }
}

#[test]
fn fused_seg_step_matches_the_graph_loss_and_every_gradient() {
    // Batch 1 (one thread's share), 3 (uneven split over 2 threads) and 8;
    // without and with class weights; u8 and u32 targets. The graph runs the
    // same per-sample kernels op by op (and candle's matmul for the dense
    // layers), so only the order of float additions differs.
    let mut rng = Rng::new(41);
    let (vm, net) = build(9, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let wts: Vec<f32> = (0..8).map(|_| rng.range(0.2, 3.0) as f32).collect();
    let wt = Tensor::new(wts.as_slice(), &Device::Cpu).unwrap();
    let vars = vm.all_vars();
    assert_eq!(vars.len(), 20, "10 layers, weight and bias each");
    for (b, weights, wide) in [(1, None, false), (3, Some(&wt), true), (8, None, true)] {
        let x = randn(&mut rng, &[b, 3, 128, 128], 1.0);
        let ids: Vec<u8> = (0..b * 128 * 128).map(|_| rng.below(8) as u8).collect();
        let t8 = Tensor::from_vec(ids, (b, 128, 128), &Device::Cpu).unwrap();
        let t = if wide {
            t8.to_dtype(DType::U32).unwrap()
        } else {
            t8
        };
        let graph =
            pixel_cross_entropy_with(&net.forward(&x).unwrap(), &t, weights, Kernels::Fused)
                .unwrap();
        let want = graph.backward().unwrap();
        let (loss, got) = net.fused_loss_and_grads(&x, &t, weights).unwrap().unwrap();
        let l = graph.to_scalar::<f32>().unwrap();
        assert!(
            (loss - l).abs() <= 1e-5 * l.abs(),
            "batch {b}: loss {loss} vs {l}"
        );
        assert_eq!(got.len(), vars.len(), "batch {b}: a gradient per variable");
        for (i, v) in vars.iter().enumerate() {
            let (g, w) = (got.of(v).unwrap(), want.get(v).unwrap());
            let e = rel_diff(g, w);
            assert!(
                e <= 1e-4,
                "batch {b}, variable {i} {:?}: off by {e}",
                v.dims()
            );
        }
    }
    // Where it does not apply, the caller is told to use the graph.
    let cfg = SegNetConfig {
        kernels: Kernels::Candle,
        ..Default::default()
    };
    let (_, stock) = build(9, |vb| SegNet::new(&cfg, vb));
    let x = Tensor::zeros((1, 3, 128, 128), DType::F32, &Device::Cpu).unwrap();
    let t = Tensor::zeros((1, 128, 128), DType::U8, &Device::Cpu).unwrap();
    assert!(stock.fused_loss_and_grads(&x, &t, None).unwrap().is_none());
    // Bad targets are an error, not a panic.
    let t_bad = Tensor::full(9u8, (1, 128, 128), &Device::Cpu).unwrap();
    assert!(net.fused_loss_and_grads(&x, &t_bad, None).is_err());
    let t_short = Tensor::zeros((1, 64, 128), DType::U8, &Device::Cpu).unwrap();
    assert!(net.fused_loss_and_grads(&x, &t_short, None).is_err());
}

#[test]
fn pixel_cross_entropy_matches_candle_value_and_gradient() {
    // The seg net's logits [B, 8, 128, 128] (batch 3 and 1) and a small odd
    // shape whose pixel count is not a multiple of the kernel's block; plain
    // mean and class weights; u8 and u32 targets; an upstream gradient != 1.
    let mut rng = Rng::new(30);
    for (i, &(b, c, h, w)) in [(3, 8, 128, 128), (1, 8, 128, 128), (2, 5, 23, 29)]
        .iter()
        .enumerate()
    {
        let z = Var::from_tensor(&randn(&mut rng, &[b, c, h, w], 3.0)).unwrap();
        let ids: Vec<u8> = (0..b * h * w).map(|_| rng.below(c) as u8).collect();
        let t8 = Tensor::from_vec(ids, (b, h, w), &Device::Cpu).unwrap();
        let t32 = t8.to_dtype(DType::U32).unwrap();
        let wts: Vec<f32> = (0..c).map(|_| rng.range(0.2, 3.0) as f32).collect();
        let wt = Tensor::new(wts.as_slice(), &Device::Cpu).unwrap();
        for (t, weights) in [(&t8, None), (&t32, Some(&wt)), (&t8, Some(&wt))] {
            let what = format!("shape {i}, {:?}, weights {}", t.dtype(), weights.is_some());
            let ours = pixel_cross_entropy_with(z.as_tensor(), t, weights, Kernels::Fused).unwrap();
            let stock = pixel_cross_entropy_stock(z.as_tensor(), t, weights).unwrap();
            let e = rel_diff(&ours, &stock);
            assert!(e <= 1e-4, "{what}: loss off by {e}");
            let up = |l: &Tensor| ((l * 2.5).unwrap() + 1.0).unwrap().backward().unwrap();
            let want = up(&stock);
            let want = want.get(&z).unwrap();
            // The gradient kept by the forward pass (first backward), and the
            // one the backward makes itself (a second backward of the same loss).
            for pass in ["first", "second"] {
                let got = up(&ours);
                let e = rel_diff(got.get(&z).unwrap(), want);
                assert!(e <= 1e-4, "{what}: {pass} gradient off by {e}");
            }
        }
    }
}

#[test]
fn pixel_cross_entropy_kernels_reject_bad_arguments_alike() {
    let dev = Device::Cpu;
    let l = Tensor::zeros((1, 3, 2, 2), DType::F32, &dev).unwrap();
    let bad_id = Tensor::new(&[[[0u8, 3], [1, 0]]], &dev).unwrap();
    let bad_shape = Tensor::zeros((1, 2, 3), DType::U8, &dev).unwrap();
    let bad_dtype = Tensor::zeros((1, 2, 2), DType::F32, &dev).unwrap();
    let ok = Tensor::zeros((1, 2, 2), DType::U8, &dev).unwrap();
    let bad_w = Tensor::ones(2, DType::F32, &dev).unwrap();
    for k in [Kernels::Fused, Kernels::Candle] {
        for (t, w) in [
            (&bad_id, None),
            (&bad_shape, None),
            (&bad_dtype, None),
            (&ok, Some(&bad_w)),
        ] {
            assert!(pixel_cross_entropy_with(&l, t, w, k).is_err(), "{k:?}");
        }
    }
}

/// The fused per-pixel entropy gives the health probe of the candle
/// definition (`models::health::mean_entropy`) to within float noise (its
/// `exp` is `ops::exp`'s, within 2 ulp of glibc's), on a trained-like range
/// of logits, a strip-crossing plane size, ties, and more classes than the
/// kernel's stack buffer.
#[test]
fn fused_mean_entropy_matches_the_candle_definition() {
    use fusion_core::models::health::mean_entropy;
    let close = |ours: &[f32], def: &[f32], what: &str| {
        assert_eq!(ours.len(), def.len());
        for (a, b) in ours.iter().zip(def) {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "{what}: {a} against {b}"
            );
        }
    };
    let mut rng = Rng::new(11);
    for (shape, scale) in [
        ([3, 8, 16, 16], 4.0),
        ([2, 8, 9, 13], 30.0),
        ([1, 3, 5, 7], 0.5),
        ([2, 20, 4, 17], 8.0),
    ] {
        let x = randn(&mut rng, &shape, scale);
        let ours = fusion_core::ops::entropy::mean_entropy(&x).unwrap();
        close(
            &ours,
            &mean_entropy(&x).unwrap(),
            &format!("{shape:?} x {scale}"),
        );
    }
    // Equal logits (ties in the max, entropy ln C) and a non-contiguous input.
    let flat = Tensor::zeros((2, 8, 4, 4), DType::F32, &Device::Cpu).unwrap();
    let t = randn(&mut rng, &[2, 8, 6, 5], 3.0).transpose(2, 3).unwrap();
    for x in [flat, t] {
        let ours = fusion_core::ops::entropy::mean_entropy(&x).unwrap();
        close(&ours, &mean_entropy(&x).unwrap(), "ties / transposed");
    }
}

/// A head of `cfg` with seeded random weights, input statistics and (health
/// head) constants, the gate thresholds low enough that it gates some rows.
fn random_head(cfg: &FusionConfig, seed: u64) -> (VarMap, FusionHead) {
    let mut rng = Rng::new(seed);
    let (vm, head) =
        build_initialised(&mut rng, |vb| FusionHead::new(cfg, vb)).expect("head builds");
    let data = vm.data().lock().unwrap();
    // In name order: the VarMap's hash order differs between runs, and the
    // draws must not.
    let mut vars: Vec<_> = data.iter().collect();
    vars.sort_by(|a, b| a.0.cmp(b.0));
    for (name, var) in vars {
        let dims = var.dims().to_vec();
        let t = if name.ends_with(".std") {
            (randn(&mut rng, &dims, 0.2).abs().unwrap() + 0.5).unwrap()
        } else if name.ends_with("threshold") {
            Tensor::new(&[0.3f32], &Device::Cpu).unwrap()
        } else if name.ends_with(".blank_score") {
            // Some doubly gated rows at or beyond it (the prior steers them), some not.
            Tensor::new(&[1.0f32], &Device::Cpu).unwrap()
        } else if name.starts_with("standardise") || name.starts_with("health") {
            randn(&mut rng, &dims, 0.3)
        } else {
            continue;
        };
        var.set(&t).unwrap();
    }
    drop(data);
    (vm, head)
}

/// The fused step's loss and gradients against candle's autograd of the same
/// head on one random batch: every trained variable, `max |a - b| / max |b|`.
fn check_fused_step(cfg: &FusionConfig, seed: u64) {
    let (vm, head) = random_head(cfg, seed);
    let mut rng = Rng::new(seed + 100);
    let b = 32;
    let d = randn(&mut rng, &[b, cfg.depth_dim], 1.0);
    let e = randn(&mut rng, &[b, cfg.embedding_dim], 1.0);
    let q = randn(
        &mut rng,
        &[b, health::RGB_PROBES + health::DEPTH_PROBES],
        1.0,
    )
    .abs()
    .unwrap();
    let probes = (cfg.mode == FusionMode::HealthConditional).then_some(&q);
    // Targets wide enough that some residuals take Huber's linear branch.
    let y = randn(&mut rng, &[b, 1], 1.5);
    let out = head.forward_with_probes(&d, &e, probes).unwrap();
    let mut loss = huber(&out.steer, &y).unwrap();
    if let Some(s) = &out.log_scale {
        loss = (loss + laplace_nll(&out.steer.detach(), s, &y).unwrap()).unwrap();
    }
    let grads = loss.backward().unwrap();
    let target = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let step = head
        .fused_step(&d, &e, probes, &target, true)
        .unwrap()
        .expect("the mode has a fused step");
    let (fused_loss, fused) = (step.loss, step.grads);
    let losses = head
        .fused_step(&d, &e, probes, &target, false)
        .unwrap()
        .unwrap();
    assert_eq!(losses.loss, fused_loss, "the losses alone are the step's");
    assert!(losses.grads.is_empty());
    let want = loss.to_scalar::<f32>().unwrap();
    assert!(
        (fused_loss - want).abs() <= 1e-5 * want.abs().max(1e-3),
        "{:?}: loss {fused_loss} against {want}",
        cfg.mode
    );
    let data = vm.data().lock().unwrap();
    let mut checked = 0;
    for (name, var) in data.iter().filter(|(n, _)| is_trained(n)) {
        let reference = grads.get(var.as_tensor()).expect("candle has the gradient");
        let (_, g) = fused
            .iter()
            .find(|(v, _)| v.id() == var.as_tensor().id())
            .unwrap_or_else(|| panic!("{name}: no fused gradient"));
        let r = rel_diff(g, reference);
        assert!(r <= 1e-5, "{:?} {name}: relative difference {r}", cfg.mode);
        checked += 1;
    }
    assert_eq!(
        checked,
        fused.len(),
        "one fused gradient per trained variable"
    );
}

#[test]
fn fused_fusion_step_matches_candle_autograd_in_every_conditional_variant() {
    let conditional = FusionConfig::default();
    check_fused_step(&conditional, 1);
    for (cond_size, activation, certainty) in [
        (16, CondActivation::Tanh, false),
        (4, CondActivation::None, true),
    ] {
        let cfg = FusionConfig {
            cond_size,
            cond_activation: activation,
            certainty,
            ..conditional.clone()
        };
        check_fused_step(&cfg, 2);
    }
    let health = FusionConfig {
        mode: FusionMode::HealthConditional,
        cond_size: 16,
        certainty: true,
        ..conditional.clone()
    };
    check_fused_step(&health, 3);
    for fallback in [GateFallback::DepthNet, GateFallback::Head] {
        let gated = FusionConfig {
            gate_false_alarm: Some(0.005),
            gate_fallback: Some(fallback),
            ..health.clone()
        };
        check_fused_step(&gated, 4);
    }
    let multiplier = FusionConfig {
        mode: FusionMode::Multiplier,
        ..conditional
    };
    let (_, head) = random_head(&multiplier, 5);
    let x = Tensor::zeros((2, 5), DType::F32, &Device::Cpu).unwrap();
    let e = Tensor::zeros((2, 64), DType::F32, &Device::Cpu).unwrap();
    assert!(head
        .fused_step(&x, &e, None, &[0.0, 0.0], true)
        .unwrap()
        .is_none());
}
