//! Models and training primitives: layer shapes, tensor-name snapshots (the
//! cross-stage / PyTorch contract), seeded init, gradient sanity, frozen
//! producers and bit-identical resume from a checkpoint.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fusion_core::models::fusion::{self, InputStats};
use fusion_core::models::{
    init_pytorch_default, recycle_dead_filters, DepthNet, DepthNetConfig, FusionConfig, FusionHead,
    FusionMode, SegNet, SegNetConfig,
};
use fusion_core::train::{
    huber, load_checkpoint, load_weights_strict, pixel_cross_entropy, save_checkpoint,
    save_weights, AdamW, AdamWConfig, TrainingState,
};
use fusion_sim::Rng;

const ALL_MODES: [FusionMode; 5] = [
    FusionMode::Conditional,
    FusionMode::Multiplier,
    FusionMode::Naive,
    FusionMode::WeightedSum,
    FusionMode::RgbOnly,
];

/// Builds a model in a fresh `VarMap` and initialises it from `seed`.
fn build<T>(seed: u64, f: impl FnOnce(VarBuilder) -> Result<T>) -> (VarMap, T) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = f(vb).unwrap();
    init_pytorch_default(&vm, &mut Rng::new(seed)).unwrap();
    (vm, model)
}

fn randn(rng: &mut Rng, shape: &[usize], scale: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| (rng.normal() * scale) as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn uniform(rng: &mut Rng, shape: &[usize], lo: f64, hi: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.range(lo, hi) as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

type NameList = Vec<(String, Vec<usize>)>;

/// Sorted `(name, shape)` of every variable.
fn names(vm: &VarMap) -> NameList {
    let mut out: Vec<_> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    out.sort();
    out
}

fn literal(list: &[(&str, &[usize])]) -> NameList {
    list.iter()
        .map(|(n, s)| (n.to_string(), s.to_vec()))
        .collect()
}

fn values(vm: &VarMap) -> Vec<(String, Vec<u32>)> {
    let mut out: Vec<_> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let bits = v
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (k.clone(), bits)
        })
        .collect();
    out.sort();
    out
}

fn scalar(t: &Tensor) -> f32 {
    t.to_scalar::<f32>().unwrap()
}

fn fusion_cfg(mode: FusionMode) -> FusionConfig {
    FusionConfig {
        mode,
        ..Default::default()
    }
}

// ---------------------------------------------------------------- shapes

#[test]
fn depth_net_layer_shapes_are_the_papers() {
    let (_, net) = build(1, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let b = 3;
    let x = uniform(&mut Rng::new(2), &[b, 1, 128, 128], 0.0, 1.0);
    let trace = net.trace(&x).unwrap();
    let got: Vec<(&str, Vec<usize>)> = trace.iter().map(|(n, t)| (*n, t.dims().to_vec())).collect();
    let want: Vec<(&str, Vec<usize>)> = vec![
        ("conv1", vec![b, 5, 62, 62]),
        ("relu1", vec![b, 5, 62, 62]),
        ("pool1", vec![b, 5, 31, 31]),
        ("conv2", vec![b, 5, 14, 14]),
        ("relu2", vec![b, 5, 14, 14]),
        ("pool2", vec![b, 5, 7, 7]),
        ("conv3", vec![b, 5, 2, 2]),
        ("relu3", vec![b, 5, 2, 2]),
        ("pool3", vec![b, 5, 1, 1]),
        ("flatten", vec![b, 5]),
        ("fc1", vec![b, 10]),
        ("relu4", vec![b, 10]),
        ("fc2", vec![b, 1]),
    ];
    assert_eq!(got, want);
    assert_eq!(
        DepthNetConfig::default().spatial_sizes().unwrap(),
        vec![128, 62, 31, 14, 7, 2, 1]
    );
    let f = net.features(&x).unwrap();
    assert_eq!(f.dims(), &[b, 5]);
    let diff = (f - &trace[9].1).unwrap().abs().unwrap().max_all().unwrap();
    assert_eq!(scalar(&diff), 0.0);
    assert_eq!(net.forward(&x).unwrap().dims(), &[b, 1]);
    // A wrong input size is an error, not a panic.
    let bad = Tensor::zeros((1, 1, 64, 64), DType::F32, &Device::Cpu).unwrap();
    assert!(net.features(&bad).is_err());
}

#[test]
fn seg_net_layer_shapes() {
    let cfg = SegNetConfig::default();
    let (_, net) = build(1, |vb| SegNet::new(&cfg, vb));
    let b = 2;
    let x = uniform(&mut Rng::new(3), &[b, 3, 128, 128], 0.0, 1.0);
    let got: Vec<(String, Vec<usize>)> = net
        .trace(&x)
        .unwrap()
        .into_iter()
        .map(|(n, t)| (n, t.dims().to_vec()))
        .collect();
    let want = literal(&[
        ("conv1", &[b, 16, 64, 64]),
        ("conv2", &[b, 32, 32, 32]),
        ("conv3", &[b, 64, 16, 16]),
        ("conv4", &[b, 128, 8, 8]),
        ("flatten", &[b, 8192]),
        ("embedding", &[b, 64]),
        ("decoder.fc", &[b, 8192]),
        ("reshape", &[b, 128, 8, 8]),
        ("deconv1", &[b, 64, 16, 16]),
        ("deconv2", &[b, 32, 32, 32]),
        ("deconv3", &[b, 16, 64, 64]),
        ("deconv4", &[b, 8, 128, 128]),
    ]);
    assert_eq!(got, want);
    let z = net.encode(&x).unwrap();
    assert_eq!(z.dims(), &[b, 64]);
    assert_eq!(net.decode(&z).unwrap().dims(), &[b, 8, 128, 128]);
    assert_eq!(net.forward(&x).unwrap().dims(), &[b, 8, 128, 128]);
    let bad = Tensor::zeros((1, 1, 128, 128), DType::F32, &Device::Cpu).unwrap();
    assert!(net.encode(&bad).is_err());
}

#[test]
fn the_appearance_statistics_are_the_first_convs_channel_means_and_stds() {
    let (_, net) = build(1, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let x = uniform(&mut Rng::new(4), &[2, 3, 128, 128], 0.0, 1.0);
    let (e, a) = net.embed_with_appearance(&x).unwrap();
    // The embedding's bits are embed's.
    assert_eq!(flat(&e), flat(&net.embed(&x).unwrap()));
    assert_eq!(a.dims(), &[2, fusion_core::models::health::APPEARANCE_DIM]);
    // By hand from the trace, in f64: conv1 means, stds, conv2 means, stds.
    let trace = net.trace(&x).unwrap();
    let av = flat(&a);
    for r in 0..2 {
        let mut want = Vec::new();
        for layer in ["conv1", "conv2"] {
            let t = &trace.iter().find(|(n, _)| n == layer).unwrap().1;
            let (_, c, h, w) = t.dims4().unwrap();
            let v = flat(&t.get(r).unwrap());
            let px = h * w;
            let mean: Vec<f64> = (0..c)
                .map(|k| {
                    v[k * px..(k + 1) * px]
                        .iter()
                        .map(|&x| f64::from(x))
                        .sum::<f64>()
                        / px as f64
                })
                .collect();
            let std: Vec<f64> = (0..c)
                .map(|k| {
                    let m = mean[k];
                    let ss: f64 = v[k * px..(k + 1) * px]
                        .iter()
                        .map(|&x| (f64::from(x) - m).powi(2))
                        .sum();
                    (ss / px as f64).sqrt()
                })
                .collect();
            want.extend(mean);
            want.extend(std);
        }
        for (k, w) in want.iter().enumerate() {
            let got = f64::from(av[r * want.len() + k]);
            assert!(
                (got - w).abs() < 1e-5 * (1.0 + w.abs()),
                "row {r} stat {k}: {got} vs {w}"
            );
        }
    }
    // A darker image moves them.
    let dark = (x * 0.2).unwrap();
    let (_, ad) = net.embed_with_appearance(&dark).unwrap();
    let moved: f32 = flat(&ad).iter().zip(&av).map(|(a, b)| (a - b).abs()).sum();
    assert!(moved > 1e-2, "{moved}");
}

#[test]
fn a_samples_embedding_has_the_same_bits_in_any_batch() {
    // gemm takes other kernels for 1-4 rows than for more; `embed` (the
    // frozen-feature path: fusion-train, evaluate, the policy server) must
    // not depend on them, so a frame served alone steers as in a batch.
    let (_vm, net) = build(5, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let mut rng = Rng::new(6);
    let x = uniform(&mut rng, &[12, 3, 128, 128], 0.0, 1.0);
    let all = net.embed(&x).unwrap().to_vec2::<f32>().unwrap();
    for (start, len) in [(0, 1), (3, 2), (5, 4), (4, 8)] {
        let part = net.embed(&x.narrow(0, start, len).unwrap()).unwrap();
        let part = part.to_vec2::<f32>().unwrap();
        for (k, row) in part.iter().enumerate() {
            assert_eq!(
                row,
                &all[start + k],
                "sample {} in a batch of {len}",
                start + k
            );
        }
    }
    // The same function as `encode`, up to the kernels' rounding.
    let enc = net.encode(&x).unwrap().to_vec2::<f32>().unwrap();
    for (a, b) in all.iter().flatten().zip(enc.iter().flatten()) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    }
}

#[test]
fn every_fusion_mode_gives_one_steering_value_and_bounded_multipliers() {
    let b = 7;
    let mut rng = Rng::new(4);
    let d = randn(&mut rng, &[b, 5], 3.0);
    let e = randn(&mut rng, &[b, 64], 3.0);
    for mode in ALL_MODES {
        let (_, head) = build(5, |vb| FusionHead::new(&fusion_cfg(mode), vb));
        let out = head.forward_with_aux(&d, &e).unwrap();
        assert_eq!(out.steer.dims(), &[b, 1], "{mode:?}");
        assert_eq!(head.forward(&d, &e).unwrap().dims(), &[b, 1]);
        match mode {
            FusionMode::Multiplier | FusionMode::WeightedSum => {
                let m = out.multipliers.expect("multipliers");
                assert_eq!(m.dims(), &[b, 2], "{mode:?}");
                for v in m.flatten_all().unwrap().to_vec1::<f32>().unwrap() {
                    assert!(v > -1.0 && v < 1.0, "{mode:?}: {v}");
                }
                if mode == FusionMode::WeightedSum {
                    // Softmax gates: each row sums to 1.
                    for s in m.sum(1).unwrap().to_vec1::<f32>().unwrap() {
                        assert!((s - 1.0).abs() < 1e-6);
                    }
                }
                assert!(out.conditional.is_none());
            }
            FusionMode::Conditional => {
                let c = out.conditional.expect("conditional vector");
                assert_eq!(c.dims(), &[b, 1]);
                for v in c.flatten_all().unwrap().to_vec1::<f32>().unwrap() {
                    assert!(v > -1.0 && v < 1.0);
                }
                assert!(out.multipliers.is_none());
            }
            FusionMode::Naive | FusionMode::RgbOnly => {
                assert!(out.multipliers.is_none() && out.conditional.is_none())
            }
            FusionMode::HealthConditional => unreachable!("needs probes: its own test"),
        }
        // Mismatched inputs are an error.
        assert!(head.forward(&e, &d).is_err());
    }
    let cfg = FusionConfig {
        cond_size: 4,
        ..Default::default()
    };
    let (_, head) = build(5, |vb| FusionHead::new(&cfg, vb));
    let out = head.forward_with_aux(&d, &e).unwrap();
    assert_eq!(out.conditional.unwrap().dims(), &[b, 4]);
}

/// Probes of `b` rows, `[b, RGB_PROBES + DEPTH_PROBES]` row-major (entropy,
/// 96 appearance statistics, invalid and far fractions), deterministic.
fn health_probes(rng: &mut Rng, b: usize) -> (Vec<f32>, Tensor) {
    use fusion_core::models::health::{DEPTH_PROBES, RGB_PROBES};
    let w = RGB_PROBES + DEPTH_PROBES;
    let v = flat(&randn(rng, &[b, w], 0.3))
        .into_iter()
        .enumerate()
        // The fractions in [0, 1], as a depth map gives them.
        .map(|(i, x)| {
            if i % w >= RGB_PROBES {
                x.abs().min(1.0)
            } else {
                x
            }
        })
        .collect::<Vec<_>>();
    let t = Tensor::from_slice(&v, (b, w), &Device::Cpu).unwrap();
    (v, t)
}

/// `(rgb, depth)` probe columns of row-major probes `q`.
fn split_probes(q: &[f32]) -> (Vec<f32>, Vec<f32>) {
    use fusion_core::models::health::{DEPTH_PROBES, RGB_PROBES};
    let w = RGB_PROBES + DEPTH_PROBES;
    let rgb = q.chunks(w).flat_map(|r| r[..RGB_PROBES].to_vec()).collect();
    let depth = q.chunks(w).flat_map(|r| r[RGB_PROBES..].to_vec()).collect();
    (rgb, depth)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn the_cross_sensor_signal_sees_a_swapped_pair_and_matches_its_scalar_form() {
    use fusion_core::models::health::{fit, CROSS_SIGNAL, N_SIGNALS};
    // Depth features that the embedding predicts (d = A e + small noise),
    // as two cameras on one scene: each sensor alone stays in distribution
    // when the pairs are swapped, the pair does not.
    let (n, de, dd) = (400, 64, 5);
    let mut rng = Rng::new(21);
    let e = flat(&randn(&mut rng, &[n, de], 1.0));
    let a = flat(&randn(&mut rng, &[dd, de], 0.3));
    let noise = flat(&randn(&mut rng, &[n, dd], 0.1));
    let d: Vec<f32> = (0..n * dd)
        .map(|i| {
            let (r, k) = (i / dd, i % dd);
            let p: f32 = (0..de).map(|j| a[k * de + j] * e[r * de + j]).sum();
            p + noise[i]
        })
        .collect();
    let (qv, q) = health_probes(&mut rng, n);
    let (rgb_q, depth_q) = split_probes(&qv);
    let rows: Vec<usize> = (0..n).collect();
    let f = fit(&e, de, &d, dd, &rgb_q, &depth_q, &rows).unwrap();
    let cfg = FusionConfig {
        mode: FusionMode::HealthConditional,
        cond_size: 3,
        ..Default::default()
    };
    let (vm, head) = build(3, |vb| FusionHead::new(&cfg, vb));
    head.set_health_fit(&vm, &f).unwrap();
    let dt = Tensor::from_slice(&d, (n, dd), &Device::Cpu).unwrap();
    // The head's health signals with these embeddings beside the depth rows.
    let health_with = |emb: &[f32]| {
        let et = Tensor::from_slice(emb, (n, de), &Device::Cpu).unwrap();
        let out = head.forward_with_probes(&dt, &et, Some(&q)).unwrap();
        flat(&out.health.unwrap())
    };
    let h = health_with(&e);
    // The head's candle path is the fit's f64 path, standardised.
    for r in [0, 17, n - 1] {
        let raw = f.raw_signals(
            &e[r * de..(r + 1) * de],
            &d[r * dd..(r + 1) * dd],
            &rgb_q[r * 97..(r + 1) * 97],
            &depth_q[r * 2..(r + 1) * 2],
        );
        for k in 0..N_SIGNALS {
            let want = (raw[k] as f32 - f.signals.mean[k]) / f.signals.std[k];
            let got = h[r * N_SIGNALS + k];
            assert!(
                (got - want).abs() < 1e-3 * want.abs().max(1.0),
                "row {r} signal {k}: {got} vs {want}"
            );
        }
    }
    // Each depth row paired with another row's embedding.
    let shifted: Vec<f32> = (0..n)
        .flat_map(|r| e[((r + 1) % n) * de..][..de].to_vec())
        .collect();
    let hs = health_with(&shifted);
    let col = |v: &[f32], k: usize| -> Vec<f32> { v.chunks(N_SIGNALS).map(|r| r[k]).collect() };
    let (clean, swapped) = (col(&h, CROSS_SIGNAL), col(&hs, CROSS_SIGNAL));
    let clean_max = clean.iter().copied().fold(f32::MIN, f32::max);
    let above = swapped.iter().filter(|&&v| v > clean_max).count();
    assert!(
        above * 10 >= n * 9,
        "only {above} of {n} swapped pairs above every clean one"
    );
    // The embedding's own signal cannot see the swap: the same rows, reordered.
    let mut own: Vec<f32> = col(&hs, 0);
    let mut own_clean: Vec<f32> = col(&h, 0);
    own.sort_by(f32::total_cmp);
    own_clean.sort_by(f32::total_cmp);
    for (x, y) in own.iter().zip(&own_clean) {
        assert!((x - y).abs() < 1e-4);
    }
}

#[test]
fn the_health_head_needs_probes_and_its_certainty_never_trains_the_steer() {
    use fusion_core::models::health::{fit, N_SIGNALS};
    let b = 6;
    let mut rng = Rng::new(8);
    let d = randn(&mut rng, &[b, 5], 1.0);
    let e = randn(&mut rng, &[b, 64], 1.0);
    let (qv, q) = health_probes(&mut rng, b);
    let cfg = FusionConfig {
        mode: FusionMode::HealthConditional,
        certainty: true,
        cond_size: 3,
        ..Default::default()
    };
    let (vm, head) = build(2, |vb| FusionHead::new(&cfg, vb));
    assert!(
        head.forward_with_aux(&d, &e).is_err(),
        "no probes, no health"
    );
    // The old three-column probes are refused, not misread.
    let narrow = q.narrow(1, 0, 3).unwrap();
    assert!(head.forward_with_probes(&d, &e, Some(&narrow)).is_err());
    // A fit on the batch itself: its own rows are near the mean.
    let rows: Vec<usize> = (0..b).collect();
    let (rgb_q, depth_q) = split_probes(&qv);
    let f = fit(&flat(&e), 64, &flat(&d), 5, &rgb_q, &depth_q, &rows).unwrap();
    head.set_health_fit(&vm, &f).unwrap();
    let out = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    assert_eq!(out.health.as_ref().unwrap().dims(), &[b, N_SIGNALS]);
    assert_eq!(out.conditional.as_ref().unwrap().dims(), &[b, 3]);
    let s = out.log_scale.as_ref().unwrap();
    let (lo, hi) = fusion::LOG_SCALE_RANGE;
    assert!(flat(s).iter().all(|&v| v >= lo as f32 && v <= hi as f32));
    // A far-out embedding raises the RGB Mahalanobis signal.
    let far = (e.clone() * 50.0).unwrap();
    let h_far = flat(
        &head
            .forward_with_probes(&d, &far, Some(&q))
            .unwrap()
            .health
            .unwrap(),
    );
    let h = flat(out.health.as_ref().unwrap());
    assert!(h_far[0] > h[0] + 1.0, "{} vs {}", h_far[0], h[0]);
    // Shifted appearance statistics raise the appearance signal (column 2)
    // and leave the embedding's alone.
    let shifted: Vec<f32> = qv
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if (1..97).contains(&(i % 99)) {
                v + 3.0
            } else {
                v
            }
        })
        .collect();
    let qs = Tensor::from_slice(&shifted, (b, 99), &Device::Cpu).unwrap();
    let h_app = flat(
        &head
            .forward_with_probes(&d, &e, Some(&qs))
            .unwrap()
            .health
            .unwrap(),
    );
    for r in 0..b {
        let k = r * N_SIGNALS;
        assert!(h_app[k + 2] > h[k + 2] + 1.0, "row {r}");
        assert_eq!(h_app[k], h[k], "row {r}");
    }
    // The Laplace NLL reaches the certainty net only.
    let y = randn(&mut rng, &[b, 1], 0.1);
    let nll = fusion_core::train::loss::laplace_nll(&out.steer.detach(), s, &y).unwrap();
    let grads = nll.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor());
        let moved = g.is_some_and(|g| flat(g).iter().any(|v| *v != 0.0));
        assert_eq!(moved, name.starts_with("certainty."), "{name}");
    }
}

/// Blank probes for a [`GateFit`]: entropy 2, appearance statistics 0.25.
fn blank_rgb_probes() -> Vec<f32> {
    let mut v = vec![0.25f32; fusion_core::models::health::RGB_PROBES];
    v[0] = 2.0;
    v
}

/// Whether each row's RGB is replaced by the gate: gated, and not trusted
/// by the double-failure rule (hand-computed from the margins).
fn rgb_replaced(margins: &[f32], gate: &fusion_core::models::health::GateFit) -> Vec<bool> {
    use fusion_core::models::health::{normalised_margin, trust_rgb_in_double_failure};
    margins
        .chunks(2)
        .map(|m| {
            let (gd, ge) = (m[0] > 0.0, m[1] > 0.0);
            // margin = score - threshold, so score = margin + threshold.
            let nd = normalised_margin(
                m[0] + gate.depth_threshold,
                gate.depth_threshold,
                gate.depth_median,
            );
            let ne = normalised_margin(
                m[1] + gate.rgb_threshold,
                gate.rgb_threshold,
                gate.rgb_median,
            );
            ge && !(gd && trust_rgb_in_double_failure(nd, ne))
        })
        .collect()
}

/// `b` random rows (depth, embedding, probes from `Rng::new(rows_seed)`)
/// and a health head of `cfg` (initialised from `seed`) with its health
/// constants fitted on them.
struct HealthCase {
    vm: VarMap,
    head: FusionHead,
    d: Tensor,
    e: Tensor,
    qv: Vec<f32>,
    q: Tensor,
    /// `[b, 2]` gate scores (depth, RGB), row-major.
    scores: Vec<f32>,
}

impl HealthCase {
    fn new(cfg: &FusionConfig, rows_seed: u64, b: usize, seed: u64) -> HealthCase {
        use fusion_core::models::health::fit;
        let mut rng = Rng::new(rows_seed);
        let d = randn(&mut rng, &[b, 5], 1.0);
        let e = randn(&mut rng, &[b, 64], 1.0);
        let (qv, q) = health_probes(&mut rng, b);
        let (vm, head) = build(seed, |vb| FusionHead::new(cfg, vb));
        let rows: Vec<usize> = (0..b).collect();
        let (rgb_q, depth_q) = split_probes(&qv);
        let f = fit(&flat(&e), 64, &flat(&d), 5, &rgb_q, &depth_q, &rows).unwrap();
        head.set_health_fit(&vm, &f).unwrap();
        let scores = flat(&head.gate_scores(&d, &e, &q).unwrap());
        HealthCase {
            vm,
            head,
            d,
            e,
            qv,
            q,
            scores,
        }
    }

    /// Column `c` of the gate scores (0 depth, 1 RGB), ascending.
    fn sorted(&self, c: usize) -> Vec<f32> {
        let mut v: Vec<f32> = self.scores.iter().skip(c).step_by(2).copied().collect();
        v.sort_by(f32::total_cmp);
        v
    }
}

#[test]
fn the_health_gate_feeds_a_gated_sensor_exactly_its_blank_input() {
    use fusion_core::models::health::{GateFit, RGB_PROBES};
    let b = 16;
    let w = RGB_PROBES + 2;
    let cfg = FusionConfig {
        mode: FusionMode::HealthConditional,
        certainty: true,
        cond_size: 2,
        gate_false_alarm: Some(0.1),
        gate_fallback: Some(fusion::GateFallback::Head),
        ..Default::default()
    };
    let case = HealthCase::new(&cfg, 9, b, 3);
    let columns = [case.sorted(0), case.sorted(1)];
    let sorted = |c: usize| columns[c].clone();
    let HealthCase {
        vm,
        head,
        d,
        e,
        qv,
        q,
        ..
    } = case;
    assert!(head.has_gate());
    assert!(!head.has_depth_net_fallback());
    // Unfitted, the gate never fires.
    let open = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    assert!(flat(open.gate.as_ref().unwrap()).iter().all(|&m| m < 0.0));
    // Thresholds at the median score: about half the rows of each sensor
    // gated; the medians at the smallest score.
    let blank_e: Vec<f32> = (0..64).map(|i| i as f32 * 0.01).collect();
    let blank_d = vec![0.5f32; 5];
    let gate = GateFit {
        depth_threshold: sorted(0)[b / 2],
        rgb_threshold: sorted(1)[b / 2],
        depth_median: sorted(0)[0],
        rgb_median: sorted(1)[0],
        // No row as far out as a dead sensor: every row steers by its inputs.
        depth_blank_score: f32::MAX,
        rgb_blank_score: f32::MAX,
        prior_steer: 0.25,
        blank_depth: blank_d.clone(),
        blank_depth_probes: vec![1.0, 0.0],
        blank_embedding: blank_e.clone(),
        blank_rgb_probes: blank_rgb_probes(),
    };
    head.set_gate(&vm, &gate).unwrap();
    let out = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    let margins = flat(out.gate.as_ref().unwrap());
    let replaced = rgb_replaced(&margins, &gate);
    let steer = flat(&out.steer);
    let (dv, ev) = (flat(&d), flat(&e));
    let mut gated = [0, 0];
    for i in 0..b {
        let (gd, ge) = (margins[2 * i] > 0.0, replaced[i]);
        gated[0] += usize::from(gd);
        gated[1] += usize::from(ge);
        // The same row with the gate's replacements done by hand: the same steer.
        let di = if gd {
            blank_d.clone()
        } else {
            dv[i * 5..(i + 1) * 5].to_vec()
        };
        let ei = if ge {
            blank_e.clone()
        } else {
            ev[i * 64..(i + 1) * 64].to_vec()
        };
        let mut qi = if ge {
            blank_rgb_probes()
        } else {
            qv[i * w..i * w + RGB_PROBES].to_vec()
        };
        qi.extend(if gd {
            vec![1.0, 0.0]
        } else {
            qv[i * w + RGB_PROBES..(i + 1) * w].to_vec()
        });
        let t = |v: &[f32], n: usize| Tensor::from_slice(v, (1, n), &Device::Cpu).unwrap();
        // Replaced inputs are far out and would gate again; a head without
        // the gate runs exactly the path the gated head ran.
        let one = ungated(&cfg, &vm)
            .forward_with_probes(&t(&di, 5), &t(&ei, 64), Some(&t(&qi, w)))
            .unwrap();
        let s1 = flat(&one.steer)[0];
        assert!(
            (s1 - steer[i]).abs() <= 1e-6 * (1.0 + s1.abs()),
            "row {i}: {s1} vs {}",
            steer[i]
        );
    }
    assert!(gated[0] > 0 && gated[0] < b, "{gated:?}");
    assert!(gated[1] > 0 && gated[1] < b, "{gated:?}");
    // The gate's constants are never trained.
    for name in [
        "health.gate.rgb.threshold",
        "health.gate.rgb.median",
        "health.gate.depth.blank_features",
    ] {
        assert!(!fusion::is_trained(name), "{name}");
    }
    // A head without gate_false_alarm has none.
    let plain = FusionConfig {
        gate_false_alarm: None,
        ..cfg
    };
    let (vm2, h2) = build(3, |vb| FusionHead::new(&plain, vb));
    assert!(!h2.has_gate());
    assert!(h2.set_gate(&vm2, &gate).is_err());
}

#[test]
fn the_path_blend_mixes_the_fused_and_rgb_paths_of_frames_the_gate_passes() {
    use fusion_core::models::health::{GateFit, RGB_PROBES};
    let b = 24;
    let w = RGB_PROBES + 2;
    let cfg = FusionConfig {
        mode: FusionMode::HealthConditional,
        certainty: true,
        cond_size: 2,
        gate_false_alarm: Some(0.1),
        path_blend: Some(fusion::PathBlend::Validation),
        ..Default::default()
    };
    let case = HealthCase::new(&cfg, 13, b, 6);
    let columns = [case.sorted(0), case.sorted(1)];
    let sorted = |c: usize| columns[c].clone();
    let HealthCase {
        vm,
        head,
        d,
        e,
        qv,
        q,
        ..
    } = case;
    assert!(head.has_path_blend());
    let blank_d = vec![0.5f32; 5];
    let blank_dq = vec![1.0f32, 0.0];
    let gate = GateFit {
        // A quarter of each sensor's rows gated.
        depth_threshold: sorted(0)[3 * b / 4],
        rgb_threshold: sorted(1)[3 * b / 4],
        depth_median: sorted(0)[0],
        rgb_median: sorted(1)[0],
        depth_blank_score: f32::MAX,
        rgb_blank_score: f32::MAX,
        prior_steer: 0.25,
        blank_depth: blank_d.clone(),
        blank_depth_probes: blank_dq.clone(),
        blank_embedding: vec![0.1; 64],
        blank_rgb_probes: blank_rgb_probes(),
    };
    head.set_gate(&vm, &gate).unwrap();
    // Fused weight 1 (as trained, before the fit): the fused path alone.
    let fused = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    // The RGB path by hand: the ungated twin on each frame with its depth
    // features and depth probes replaced by the gate's blank input.
    let dr = Tensor::from_slice(&blank_d.repeat(b), (b, 5), &Device::Cpu).unwrap();
    let qr: Vec<f32> = qv
        .chunks(w)
        .flat_map(|r| [&r[..RGB_PROBES], &blank_dq[..]].concat())
        .collect();
    let qr = Tensor::from_slice(&qr, (b, w), &Device::Cpu).unwrap();
    let rgb_path = ungated(&cfg, &vm)
        .forward_with_probes(&dr, &e, Some(&qr))
        .unwrap();
    let wf = 0.3f32;
    head.set_fused_weight(&vm, wf).unwrap();
    let out = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    let margins = flat(out.gate.as_ref().unwrap());
    let replaced = rgb_replaced(&margins, &gate);
    let (sf, sr, s) = (flat(&fused.steer), flat(&rgb_path.steer), flat(&out.steer));
    let ls = |o: &fusion::FusionOutput| flat(o.log_scale.as_ref().unwrap());
    let (lf, lr, l) = (ls(&fused), ls(&rgb_path), ls(&out));
    let mut cases = [0usize; 2];
    for i in 0..b {
        if margins[2 * i] > 0.0 || replaced[i] {
            // A sensor replaced: the fused path's output, to the bit.
            assert_eq!(s[i].to_bits(), sf[i].to_bits(), "row {i}: steer");
            assert_eq!(l[i].to_bits(), lf[i].to_bits(), "row {i}: log-scale");
            cases[0] += 1;
        } else {
            let want = wf * sf[i] + (1.0 - wf) * sr[i];
            assert!(
                (s[i] - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "row {i}: {} vs {want}",
                s[i]
            );
            let scale = wf * lf[i].exp() + (1.0 - wf) * lr[i].exp();
            assert!((l[i].exp() - scale).abs() <= 1e-5 * scale, "row {i}: scale");
            assert!((sf[i] - sr[i]).abs() > 1e-4, "row {i}: the two paths agree");
            cases[1] += 1;
        }
    }
    assert!(cases[0] > 0 && cases[1] > 0, "{cases:?}");
    // The fused step trains the fused path: it refuses a fitted blend.
    let target = vec![0f32; b];
    assert!(head.fused_step(&d, &e, Some(&q), &target, false).is_err());
    head.set_fused_weight(&vm, 1.0).unwrap();
    assert!(head
        .fused_step(&d, &e, Some(&q), &target, false)
        .unwrap()
        .is_some());
    assert!(head.set_fused_weight(&vm, 1.5).is_err());
    assert!(!fusion::is_trained("health.gate.fused_weight"));
    // Without path_blend a gated head has no weight to set.
    let plain = FusionConfig {
        path_blend: None,
        ..cfg
    };
    let (vm2, h2) = build(6, |vb| FusionHead::new(&plain, vb));
    assert!(!h2.has_path_blend());
    assert!(h2.set_fused_weight(&vm2, 0.5).is_err());
}

/// A head with `head`'s weights (from `vm`) and no gate.
fn ungated(cfg: &FusionConfig, vm: &VarMap) -> FusionHead {
    let plain = FusionConfig {
        gate_false_alarm: None,
        gate_fallback: None,
        path_blend: None,
        ..cfg.clone()
    };
    let tensors: std::collections::HashMap<String, Tensor> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(k, _)| !k.starts_with("health.gate."))
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    FusionHead::new(&plain, vb).unwrap()
}

#[test]
fn a_gated_rgb_row_steers_by_the_depth_net_and_every_other_row_by_the_head() {
    use fusion_core::models::health::{fit, GateFit};
    let b = 24;
    let mut rng = Rng::new(11);
    let d = randn(&mut rng, &[b, 5], 1.0);
    let e = randn(&mut rng, &[b, 64], 1.0);
    let (qv, q) = health_probes(&mut rng, b);
    let gated_cfg = |fallback| FusionConfig {
        mode: FusionMode::HealthConditional,
        certainty: true,
        cond_size: 2,
        gate_false_alarm: Some(0.1),
        gate_fallback: fallback,
        ..Default::default()
    };
    // Absent, the fallback is the depth net's; the same seed gives both heads
    // the same trained weights (the gate's constants are never initialised).
    let (vm, head) = build(4, |vb| FusionHead::new(&gated_cfg(None), vb));
    let (vm_h, twin) = build(4, |vb| {
        FusionHead::new(&gated_cfg(Some(fusion::GateFallback::Head)), vb)
    });
    assert!(head.has_depth_net_fallback() && !twin.has_depth_net_fallback());
    let (_, depth_net) = build(5, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let rows: Vec<usize> = (0..b).collect();
    let (rgb_q, depth_q) = split_probes(&qv);
    let f = fit(&flat(&e), 64, &flat(&d), 5, &rgb_q, &depth_q, &rows).unwrap();
    let scores = flat(&head.gate_scores(&d, &e, &q).unwrap());
    let sorted = |c: usize| {
        let mut v: Vec<f32> = scores.iter().skip(c).step_by(2).copied().collect();
        v.sort_by(f32::total_cmp);
        v
    };
    let gate = GateFit {
        depth_threshold: sorted(0)[b / 2],
        rgb_threshold: sorted(1)[b / 2],
        depth_median: sorted(0)[b / 4],
        rgb_median: sorted(1)[b / 4],
        // Between the threshold and the largest score: some doubly gated
        // rows have no sensor to trust.
        depth_blank_score: sorted(0)[7 * b / 8],
        rgb_blank_score: sorted(1)[7 * b / 8],
        prior_steer: 0.25,
        blank_depth: vec![0.5; 5],
        blank_depth_probes: vec![1.0, 0.0],
        blank_embedding: vec![0.1; 64],
        blank_rgb_probes: blank_rgb_probes(),
    };
    for (vm, h) in [(&vm, &head), (&vm_h, &twin)] {
        h.set_health_fit(vm, &f).unwrap();
        h.set_gate(vm, &gate).unwrap();
    }
    assert!(twin
        .set_gate_fallback(&vm_h, &depth_net.control_tensors())
        .is_err());
    head.set_gate_fallback(&vm, &depth_net.control_tensors())
        .unwrap();
    let out = head.forward_with_probes(&d, &e, Some(&q)).unwrap();
    let own = twin.forward_with_probes(&d, &e, Some(&q)).unwrap();
    let margins = flat(out.gate.as_ref().unwrap());
    let replaced = rgb_replaced(&margins, &gate);
    let (steer, head_steer) = (flat(&out.steer), flat(&own.steer));
    let depth_steer = flat(&depth_net.control(&d).unwrap());
    // [RGB replaced, head, prior], and of the rows with both gated:
    // [depth trusted, RGB trusted, neither].
    let (mut cases, mut double) = ([0usize; 3], [0usize; 3]);
    let prior_rows = flat(
        out.prior
            .as_ref()
            .expect("a gated head says which rows steered the prior"),
    );
    assert_eq!(prior_rows.len(), b);
    for i in 0..b {
        let (depth_gated, rgb_gated) = (margins[2 * i] > 0.0, margins[2 * i + 1] > 0.0);
        // The sensor the double-failure rule trusts, as far out as a dead one?
        let (score_d, score_e) = (
            margins[2 * i] + gate.depth_threshold,
            margins[2 * i + 1] + gate.rgb_threshold,
        );
        let dead = |s: f32, blank: f32| s >= blank - blank.abs() * 1e-5;
        let as_dead = if replaced[i] {
            dead(score_d, gate.depth_blank_score)
        } else {
            dead(score_e, gate.rgb_blank_score)
        };
        let untrusted = depth_gated && rgb_gated && as_dead;
        assert_eq!(
            prior_rows[i],
            f32::from(u8::from(untrusted)),
            "row {i}: the prior flag"
        );
        if depth_gated && rgb_gated {
            double[if untrusted {
                2
            } else {
                usize::from(!replaced[i])
            }] += 1;
        }
        if untrusted {
            cases[2] += 1;
            assert_eq!(steer[i], gate.prior_steer, "row {i}: the prior");
            assert_eq!(
                head_steer[i], gate.prior_steer,
                "row {i}: the prior, either fallback"
            );
        } else if replaced[i] {
            cases[0] += 1;
            assert_eq!(steer[i], depth_steer[i], "row {i}: the depth net's steer");
        } else {
            cases[1] += 1;
            assert_eq!(steer[i], head_steer[i], "row {i}: the head's steer");
        }
    }
    assert!(cases.iter().all(|&c| c > 0), "{cases:?}");
    assert!(double.iter().all(|&c| c > 0), "double failures {double:?}");
    // The fallback's constants are never trained.
    assert!(!fusion::is_trained("health.gate.fallback.fc1.weight"));
}

// ---------------------------------------------------------------- names

#[test]
fn depth_net_tensor_names() {
    let (vm, _) = build(1, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let want = literal(&[
        ("control.fc1.bias", &[10]),
        ("control.fc1.weight", &[10, 5]),
        ("control.fc2.bias", &[1]),
        ("control.fc2.weight", &[1, 10]),
        ("perception.conv1.bias", &[5]),
        ("perception.conv1.weight", &[5, 1, 5, 5]),
        ("perception.conv2.bias", &[5]),
        ("perception.conv2.weight", &[5, 5, 5, 5]),
        ("perception.conv3.bias", &[5]),
        ("perception.conv3.weight", &[5, 5, 5, 5]),
    ]);
    assert_eq!(names(&vm), want);
}

#[test]
fn seg_net_tensor_names() {
    let (vm, _) = build(1, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let want = literal(&[
        ("decoder.deconv1.bias", &[64]),
        ("decoder.deconv1.weight", &[128, 64, 4, 4]),
        ("decoder.deconv2.bias", &[32]),
        ("decoder.deconv2.weight", &[64, 32, 4, 4]),
        ("decoder.deconv3.bias", &[16]),
        ("decoder.deconv3.weight", &[32, 16, 4, 4]),
        ("decoder.deconv4.bias", &[8]),
        ("decoder.deconv4.weight", &[16, 8, 4, 4]),
        ("decoder.fc.bias", &[8192]),
        ("decoder.fc.weight", &[8192, 64]),
        ("encoder.conv1.bias", &[16]),
        ("encoder.conv1.weight", &[16, 3, 4, 4]),
        ("encoder.conv2.bias", &[32]),
        ("encoder.conv2.weight", &[32, 16, 4, 4]),
        ("encoder.conv3.bias", &[64]),
        ("encoder.conv3.weight", &[64, 32, 4, 4]),
        ("encoder.conv4.bias", &[128]),
        ("encoder.conv4.weight", &[128, 64, 4, 4]),
        ("encoder.fc.bias", &[64]),
        ("encoder.fc.weight", &[64, 8192]),
    ]);
    assert_eq!(names(&vm), want);
}

#[test]
fn fusion_head_tensor_names() {
    let control69: [(&str, &[usize]); 4] = [
        ("control.fc1.bias", &[10]),
        ("control.fc1.weight", &[10, 69]),
        ("control.fc2.bias", &[1]),
        ("control.fc2.weight", &[1, 10]),
    ];
    let cases: Vec<(FusionMode, NameList)> = vec![
        (
            FusionMode::Conditional,
            literal(&[
                ("conditional.fc1.bias", &[10]),
                ("conditional.fc1.weight", &[10, 69]),
                ("conditional.fc2.bias", &[1]),
                ("conditional.fc2.weight", &[1, 10]),
                ("control.fc1.bias", &[10]),
                ("control.fc1.weight", &[10, 70]),
                ("control.fc2.bias", &[1]),
                ("control.fc2.weight", &[1, 10]),
            ]),
        ),
        (
            FusionMode::Multiplier,
            literal(
                &[
                    &control69[..],
                    &[
                        ("multiplier.depth.bias", &[1]),
                        ("multiplier.depth.weight", &[1, 5]),
                        ("multiplier.embedding.bias", &[1]),
                        ("multiplier.embedding.weight", &[1, 64]),
                    ],
                ]
                .concat(),
            ),
        ),
        (FusionMode::Naive, literal(&control69)),
        (
            FusionMode::RgbOnly,
            literal(&[
                ("control.fc1.bias", &[10]),
                ("control.fc1.weight", &[10, 64]),
                ("control.fc2.bias", &[1]),
                ("control.fc2.weight", &[1, 10]),
            ]),
        ),
        (
            FusionMode::WeightedSum,
            literal(&[
                ("control.fc1.bias", &[10]),
                ("control.fc1.weight", &[10, 16]),
                ("control.fc2.bias", &[1]),
                ("control.fc2.weight", &[1, 10]),
                ("gate.bias", &[2]),
                ("gate.weight", &[2, 32]),
                ("project.depth.bias", &[16]),
                ("project.depth.weight", &[16, 5]),
                ("project.embedding.bias", &[16]),
                ("project.embedding.weight", &[16, 64]),
            ]),
        ),
    ];
    let stats: [(&str, &[usize]); 4] = [
        ("standardise.depth.mean", &[5]),
        ("standardise.depth.std", &[5]),
        ("standardise.embedding.mean", &[64]),
        ("standardise.embedding.std", &[64]),
    ];
    for (mode, want) in cases {
        let plain = FusionConfig {
            standardise: false,
            ..fusion_cfg(mode)
        };
        let (vm, _) = build(1, |vb| FusionHead::new(&plain, vb));
        assert_eq!(names(&vm), want, "{mode:?}");
        let (vm, _) = build(1, |vb| FusionHead::new(&fusion_cfg(mode), vb));
        let mut want = [want, literal(&stats)].concat();
        want.sort();
        assert_eq!(names(&vm), want, "{mode:?} standardised");
    }
}

#[test]
fn standardised_head_is_the_plain_head_on_standardised_inputs_and_its_statistics_stay_fixed() {
    let mut rng = Rng::new(60);
    let b = 16;
    // Inputs far from unit scale, as the seg embedding is.
    let d = (randn(&mut rng, &[b, 5], 0.4) + 0.8).unwrap();
    let e = (randn(&mut rng, &[b, 64], 12.0) - 7.0).unwrap();
    let stats = InputStats {
        depth_mean: (0..5).map(|i| 0.1 * i as f32).collect(),
        depth_std: (0..5).map(|i| 0.3 + 0.1 * i as f32).collect(),
        embedding_mean: (0..64).map(|i| i as f32 - 30.0).collect(),
        embedding_std: (0..64).map(|i| 5.0 + 0.2 * i as f32).collect(),
    };
    let vec = |v: &[f32]| Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap();
    let ds = d
        .broadcast_sub(&vec(&stats.depth_mean))
        .unwrap()
        .broadcast_div(&vec(&stats.depth_std))
        .unwrap();
    let es = e
        .broadcast_sub(&vec(&stats.embedding_mean))
        .unwrap()
        .broadcast_div(&vec(&stats.embedding_std))
        .unwrap();
    let y = uniform(&mut rng, &[b, 1], -0.3, 0.3);
    for mode in ALL_MODES {
        let (vm, head) = build(61, |vb| FusionHead::new(&fusion_cfg(mode), vb));
        let plain_cfg = FusionConfig {
            standardise: false,
            ..fusion_cfg(mode)
        };
        let (_, plain) = build(61, |vb| FusionHead::new(&plain_cfg, vb));
        head.set_input_stats(&vm, &stats).unwrap();
        let got = head.forward(&d, &e).unwrap().to_vec2::<f32>().unwrap();
        let want = plain.forward(&ds, &es).unwrap().to_vec2::<f32>().unwrap();
        for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "{mode:?}: {g} vs {w}"
            );
        }
        // Trained as the stage trains it: the statistics are not variables
        // of the optimiser, so neither steps nor weight decay move them.
        let fixed = |vm: &VarMap| {
            values(vm)
                .into_iter()
                .filter(|(k, _)| !fusion::is_trained(k))
                .collect::<Vec<_>>()
        };
        let before = fixed(&vm);
        assert_eq!(before.len(), 4);
        let cfg = AdamWConfig {
            lr: 1e-2,
            weight_decay: 0.5,
            ..Default::default()
        };
        let mut opt = AdamW::from_varmap_where(&vm, cfg, fusion::is_trained).unwrap();
        assert!(opt.names().iter().all(|n| fusion::is_trained(n)));
        for _ in 0..5 {
            let loss = huber(&head.forward(&d, &e).unwrap(), &y).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        assert_eq!(fixed(&vm), before, "{mode:?}");
    }
    // Bad statistics are refused.
    let (vm, head) = build(62, |vb| FusionHead::new(&FusionConfig::default(), vb));
    let mut bad = stats.clone();
    bad.depth_std[2] = 0.0;
    assert!(head.set_input_stats(&vm, &bad).is_err());
    bad = stats.clone();
    bad.embedding_mean.pop();
    assert!(head.set_input_stats(&vm, &bad).is_err());
}

// ---------------------------------------------------------------- configs and init

#[test]
fn configs_parse_from_toml_strictly_with_paper_defaults() {
    let d: DepthNetConfig = toml::from_str("").unwrap();
    assert_eq!(d, DepthNetConfig::default());
    assert_eq!(d.feature_dim().unwrap(), 5);
    assert!(toml::from_str::<DepthNetConfig>("filters = [5, 5, 5]\nfiltres = 3").is_err());
    let s: SegNetConfig = toml::from_str("n_classes = 13").unwrap();
    assert_eq!((s.n_classes, s.embedding_dim), (13, 64));
    assert!(toml::from_str::<SegNetConfig>("latent = 64").is_err());
    let f: FusionConfig = toml::from_str("mode = \"weighted-sum\"\nprojection_dim = 8").unwrap();
    assert_eq!(
        (f.mode, f.projection_dim, f.cond_size),
        (FusionMode::WeightedSum, 8, 1)
    );
    assert!(toml::from_str::<FusionConfig>("mode = \"concat\"").is_err());
    assert!(toml::from_str::<FusionConfig>("size = 1").is_err());
    // Round trip.
    let text = toml::to_string(&FusionConfig::default()).unwrap();
    assert_eq!(
        toml::from_str::<FusionConfig>(&text).unwrap(),
        FusionConfig::default()
    );
    // Impossible sizes are errors at construction.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let bad = SegNetConfig {
        image_size: 100,
        ..Default::default()
    };
    assert!(SegNet::new(&bad, vb.clone()).is_err());
    let bad = DepthNetConfig {
        image_size: 16,
        ..Default::default()
    };
    assert!(DepthNet::new(&bad, vb).is_err());
}

#[test]
fn init_is_seeded_and_has_pytorch_bounds() {
    let (a, _) = build(9, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let (b, _) = build(9, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let (c, _) = build(10, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    assert_eq!(values(&a), values(&b));
    assert_ne!(values(&a), values(&c));
    // conv1: fan_in = 1 * 5 * 5 = 25 -> bound 0.2.
    let data = a.data().lock().unwrap();
    let w = &data["perception.conv1.weight"];
    let max = scalar(&w.abs().unwrap().max_all().unwrap());
    assert!(max <= 0.2 && max > 0.15, "{max}");
}

// ---------------------------------------------------------------- training

/// Noise images whose brightness sets the target, so the task is learnable.
fn depth_batch(seed: u64, b: usize) -> (Tensor, Tensor) {
    let mut rng = Rng::new(seed);
    let level = uniform(&mut rng, &[b, 1, 1, 1], 0.1, 1.0);
    let x = uniform(&mut rng, &[b, 1, 128, 128], 0.0, 1.0)
        .broadcast_mul(&level)
        .unwrap();
    let y = ((level.reshape((b, 1)).unwrap() * 2.0).unwrap() - 1.1).unwrap();
    (x, y)
}

/// Sets output unit `unit` of layer `prefix` to all-negative weights and
/// bias: on non-negative inputs its ReLU is 0 everywhere (a dead filter).
fn kill_unit(vm: &VarMap, prefix: &str, unit: usize) {
    let data = vm.data().lock().unwrap();
    for (name, scale) in [("weight", -1.0f32), ("bias", -1.0)] {
        let var = &data[&format!("{prefix}.{name}")];
        let dims = var.dims().to_vec();
        let row: usize = dims[1..].iter().product();
        let mut v = var.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[unit * row..(unit + 1) * row].fill(scale);
        var.set(&Tensor::from_vec(v, dims.as_slice(), &Device::Cpu).unwrap())
            .unwrap();
    }
}

#[test]
fn recycling_dead_filters_keeps_the_function_and_revives_them() {
    let (vm, net) = build(23, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let (x, _) = depth_batch(24, 8);
    kill_unit(&vm, "perception.conv2", 1);
    kill_unit(&vm, "perception.conv3", 3);
    let dead = net.dead_filters(&x).unwrap();
    assert!(dead[1].contains(&1) && dead[2].contains(&3), "{dead:?}");
    // Depth feature 3 is 0 for every input.
    let f = net.features(&x).unwrap().to_vec2::<f32>().unwrap();
    assert!(f.iter().all(|row| row[3] == 0.0));
    let before = net.forward(&x).unwrap().to_vec2::<f32>().unwrap();
    let counts = recycle_dead_filters(&net, &vm, &x, &mut Rng::new(25)).unwrap();
    assert_eq!(
        counts,
        [dead[0].len(), dead[1].len(), dead[2].len()],
        "every dead filter is recycled"
    );
    // The readers of a recycled filter are zeroed: same steering.
    let after = net.forward(&x).unwrap().to_vec2::<f32>().unwrap();
    for (a, b) in after.iter().flatten().zip(before.iter().flatten()) {
        assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
    }
    let fc1 = net_weight(&vm, "control.fc1.weight");
    assert!(
        fc1.iter().all(|row| row[3] == 0.0),
        "control.fc1 reads feature 3"
    );
    // ... and the filters respond again.
    let dead = net.dead_filters(&x).unwrap();
    assert!(!dead[1].contains(&1) && !dead[2].contains(&3), "{dead:?}");
    let f = net.features(&x).unwrap().to_vec2::<f32>().unwrap();
    assert!(f.iter().any(|row| row[3] > 0.0));
}

fn net_weight(vm: &VarMap, name: &str) -> Vec<Vec<f32>> {
    let data = vm.data().lock().unwrap();
    data[name].as_tensor().to_vec2::<f32>().unwrap()
}

#[test]
fn adamw_reduces_the_depth_net_loss() {
    let (vm, net) = build(21, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let (x, y) = depth_batch(22, 8);
    let mut opt = AdamW::from_varmap(
        &vm,
        AdamWConfig {
            lr: 1e-2,
            ..Default::default()
        },
    )
    .unwrap();
    let first = scalar(&huber(&net.forward(&x).unwrap(), &y).unwrap());
    for _ in 0..30 {
        let loss = huber(&net.forward(&x).unwrap(), &y).unwrap();
        opt.backward_step(&loss).unwrap();
    }
    let last = scalar(&huber(&net.forward(&x).unwrap(), &y).unwrap());
    assert!(last < 0.5 * first, "{first} -> {last}");
}

#[test]
fn adamw_reduces_every_fusion_head_loss() {
    let mut rng = Rng::new(30);
    let b = 32;
    let d = randn(&mut rng, &[b, 5], 1.0);
    let e = randn(&mut rng, &[b, 64], 1.0);
    let y = uniform(&mut rng, &[b, 1], -1.0, 1.0);
    for mode in ALL_MODES {
        let (vm, head) = build(31, |vb| FusionHead::new(&fusion_cfg(mode), vb));
        let mut opt = AdamW::from_varmap(
            &vm,
            AdamWConfig {
                lr: 1e-2,
                ..Default::default()
            },
        )
        .unwrap();
        let first = scalar(&huber(&head.forward(&d, &e).unwrap(), &y).unwrap());
        for _ in 0..30 {
            let loss = huber(&head.forward(&d, &e).unwrap(), &y).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let last = scalar(&huber(&head.forward(&d, &e).unwrap(), &y).unwrap());
        assert!(last < 0.7 * first, "{mode:?}: {first} -> {last}");
    }
}

#[test]
fn adamw_reduces_the_seg_net_cross_entropy() {
    let (vm, net) = build(40, |vb| SegNet::new(&SegNetConfig::default(), vb));
    let mut rng = Rng::new(41);
    let x = uniform(&mut rng, &[2, 3, 128, 128], 0.0, 1.0);
    // Targets: class by image quadrant, so the task is learnable.
    let t: Vec<u8> = (0..2 * 128 * 128)
        .map(|i| {
            let (r, c) = ((i / 128) % 128, i % 128);
            (2 * (r / 64) + c / 64) as u8
        })
        .collect();
    let t = Tensor::from_vec(t, (2, 128, 128), &Device::Cpu).unwrap();
    let mut opt = AdamW::from_varmap(&vm, AdamWConfig::default()).unwrap();
    let first = scalar(&pixel_cross_entropy(&net.forward(&x).unwrap(), &t, None).unwrap());
    for _ in 0..8 {
        let loss = pixel_cross_entropy(&net.forward(&x).unwrap(), &t, None).unwrap();
        opt.backward_step(&loss).unwrap();
    }
    let last = scalar(&pixel_cross_entropy(&net.forward(&x).unwrap(), &t, None).unwrap());
    assert!(last < first, "{first} -> {last}");
}

#[test]
fn frozen_producer_is_untouched_when_the_head_trains() {
    let (depth_vm, depth) = build(50, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let (head_vm, head) = build(51, |vb| FusionHead::new(&FusionConfig::default(), vb));
    let before = values(&depth_vm);
    let (x, y) = depth_batch(52, 4);
    let e = randn(&mut Rng::new(53), &[4, 64], 1.0);
    let mut opt = AdamW::from_varmap(&head_vm, AdamWConfig::default()).unwrap();
    let head_before = values(&head_vm);
    for _ in 0..3 {
        let f = depth.features(&x).unwrap().detach(); // frozen: no graph into the producer
        let loss = huber(&head.forward(&f, &e).unwrap(), &y).unwrap();
        let grads = loss.backward().unwrap();
        for var in depth_vm.all_vars() {
            assert!(grads.get(&var).is_none());
        }
        opt.step(&grads).unwrap();
    }
    assert_eq!(values(&depth_vm), before);
    assert_ne!(values(&head_vm), head_before);
}

/// One "epoch" of a toy run: seeded shuffle of 8 samples, batches of 4.
fn train_epoch(net: &DepthNet, opt: &mut AdamW, rng: &mut Rng, x: &Tensor, y: &Tensor) {
    let mut idx: Vec<u32> = (0..8).collect();
    rng.shuffle(&mut idx);
    for chunk in idx.chunks(4) {
        let i = Tensor::new(chunk, &Device::Cpu).unwrap();
        let xb = x.index_select(&i, 0).unwrap();
        let yb = y.index_select(&i, 0).unwrap();
        let loss = huber(&net.forward(&xb).unwrap(), &yb).unwrap();
        opt.backward_step(&loss).unwrap();
    }
}

#[test]
fn resume_from_checkpoint_is_bit_identical_to_not_stopping() {
    let (x, y) = depth_batch(60, 8);
    let cfg = AdamWConfig {
        lr: 5e-3,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint.safetensors");

    // Uninterrupted: 4 epochs.
    let (vm_a, net_a) = build(61, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let mut opt_a = AdamW::from_varmap(&vm_a, cfg.clone()).unwrap();
    let mut rng_a = Rng::new(62);
    for _ in 0..4 {
        train_epoch(&net_a, &mut opt_a, &mut rng_a, &x, &y);
    }

    // Interrupted after 2 epochs, resumed into a differently initialised model.
    let (vm_b, net_b) = build(61, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let mut opt_b = AdamW::from_varmap(&vm_b, cfg.clone()).unwrap();
    let mut rng_b = Rng::new(62);
    for _ in 0..2 {
        train_epoch(&net_b, &mut opt_b, &mut rng_b, &x, &y);
    }
    let state = TrainingState {
        epoch: 2,
        best_val_loss: Some(0.123_456_789_012_345_67),
        rng_state: rng_b.state(),
        metadata: serde_json::json!({"stage": "depth", "seed": 62}),
    };
    save_checkpoint(&ckpt, &vm_b, &opt_b, &state).unwrap();
    drop((vm_b, net_b, opt_b));

    let (vm_c, net_c) = build(999, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let mut opt_c = AdamW::from_varmap(&vm_c, AdamWConfig::default()).unwrap();
    let loaded = load_checkpoint(&ckpt, &Device::Cpu).unwrap();
    assert_eq!(loaded.state, state);
    loaded.restore(&vm_c, &mut opt_c).unwrap();
    assert_eq!(opt_c.config(), &cfg);
    assert_eq!(opt_c.step_count(), 4);
    let mut rng_c = loaded.rng();
    for _ in loaded.state.epoch..4 {
        train_epoch(&net_c, &mut opt_c, &mut rng_c, &x, &y);
    }
    assert_eq!(values(&vm_a), values(&vm_c));
    assert_eq!(rng_a.state(), rng_c.state());
    // No temp file is left behind.
    let files: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(files.len(), 1);
}

#[test]
fn weight_files_load_strictly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("depth.safetensors");
    let (vm, _) = build(70, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    save_weights(
        &path,
        &vm,
        [("stage".to_string(), "depth".to_string())].into(),
    )
    .unwrap();
    let (vm2, _) = build(71, |vb| DepthNet::new(&DepthNetConfig::default(), vb));
    let meta = load_weights_strict(&path, &vm2).unwrap();
    assert_eq!(meta["stage"], "depth");
    assert_eq!(values(&vm), values(&vm2));
    // The file reads with candle's own loader under the same names.
    let st = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    assert!(st.contains_key("perception.conv1.weight"));
    // Weights of another model are refused, naming the file and the tensors.
    let (vm3, _) = build(72, |vb| FusionHead::new(&FusionConfig::default(), vb));
    let err = load_weights_strict(&path, &vm3).unwrap_err().to_string();
    assert!(
        err.contains("depth.safetensors") && err.contains("missing"),
        "{err}"
    );
    // A checkpoint is not a weight file and vice versa.
    assert!(load_checkpoint(&path, &Device::Cpu).is_err());
    // Garbage is an error.
    std::fs::write(&path, b"not safetensors").unwrap();
    assert!(load_weights_strict(&path, &vm2).is_err());
}

/// `bench --export-dir`'s gated health head (the PyTorch twin's numeric
/// check, scripts/bench/torch_bench.py --check) is a file that reproduces
/// its exported outputs: its constants were set in the VarMap, and the file
/// the twin loads carries them. The export itself refuses a batch that
/// misses a gate path.
#[test]
fn the_exported_health_head_reproduces_its_exported_outputs() {
    let dir = tempfile::tempdir().unwrap();
    for seed in [1, 2, 3] {
        fusion_core::bench::export::export(dir.path(), seed).unwrap();
    }
    let dev = Device::Cpu;
    let weights =
        candle_core::safetensors::load(dir.path().join("health.safetensors"), &dev).unwrap();
    let io = candle_core::safetensors::load(dir.path().join("io.safetensors"), &dev).unwrap();
    let vb = VarBuilder::from_tensors(weights, DType::F32, &dev);
    let head = FusionHead::new(&fusion_core::bench::workloads::health_config(), vb).unwrap();
    let q = &io["health_probes"];
    assert_eq!(q.dims(), [16, 99]);
    let out = head
        .forward_with_probes(
            &io["health_depth_features"],
            &io["health_embedding"],
            Some(q),
        )
        .unwrap();
    let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(bits(&out.steer), bits(&io["health_steer"]));
    assert_eq!(
        bits(out.gate.as_ref().unwrap()),
        bits(&io["health_gate_margin"])
    );
    // Some frames gated, some not, on each sensor.
    let m = bits(&io["health_gate_margin"]);
    for col in 0..2 {
        let gated = m.iter().skip(col).step_by(2).filter(|&&v| v > 0.0).count();
        assert!(gated > 0 && gated < 16, "sensor {col}: {gated} of 16 gated");
    }
}
