//! The roofline of the training steps: this machine's FP32 FMA peak, measured
//! with a register-resident loop ([`crate::ops::peak`]) on one thread and on
//! every thread of a run, and each step's FLOPs counted from its layer shapes,
//! so that `bench` can print each step's achieved GFLOP/s as a fraction of
//! the peak (docs/performance.md, "Roofline").

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::models::{DepthNetConfig, SegNetConfig};

/// The measured FMA peak at one thread count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// f32 lanes per FMA instruction (16: AVX-512, 8: AVX2).
    pub lanes: usize,
    /// One thread alone, GFLOP/s (an FMA counts as 2 flops).
    pub one_thread_gflops: f64,
    /// `threads` threads at once, GFLOP/s in all.
    pub all_threads_gflops: f64,
    pub threads: usize,
}

/// Rounds of the FMA loop per timing: 2 * 12 * 16 * 4M = 1.5 GFLOP with
/// AVX-512, about 10 ms at this machine's single-core peak.
const ITERS: u64 = 4 << 20;
/// Timings per figure; the best is kept (a peak is what the core can do
/// when nothing else runs on it; on a loaded machine the best run is the
/// closest to that).
const REPEATS: usize = 7;

/// The peak on one thread and on `threads` threads at once (each on a
/// thread of its own), or `None` on a CPU without FMA. Takes about a second.
pub fn measure_peak(threads: usize) -> Option<Peak> {
    let lanes = crate::ops::peak::fma_lanes()?;
    let flops = 2.0 * (ITERS as usize * crate::ops::peak::ACCUMULATORS * lanes) as f64;
    let best = |threads: usize| -> f64 {
        let mut best_s = f64::INFINITY;
        for _ in 0..REPEATS {
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(|| std::hint::black_box(crate::ops::peak::fma_loop(ITERS)));
                }
            });
            best_s = best_s.min(t.elapsed().as_secs_f64());
        }
        flops * threads as f64 / best_s / 1e9
    };
    Some(Peak {
        lanes,
        one_thread_gflops: best(1),
        all_threads_gflops: best(threads.max(1)),
        threads,
    })
}

/// Multiply-adds of one conv-like layer (conv or transposed conv) on one
/// sample: every output (conv) or input (transposed conv) pixel of `pixels`
/// meets `c_in * c_out * k^2` weights.
fn conv_macs(c_in: usize, c_out: usize, k: usize, pixels: usize) -> f64 {
    (c_in * c_out * k * k * pixels) as f64
}

/// FLOPs of one training sample (forward, backward, no optimiser),
/// counting the GEMM work only: 2 per multiply-add, the forward once, the
/// backward twice (weight gradient and input gradient), less the input
/// gradient of a first layer fed with data. The element-wise passes (ReLU,
/// pools, loss, AdamW) are left out: they are memory-bound, not FMA-bound.
/// This one for the seg net (docs/models.md: convs
/// k4 s2 p1 halving the side, two dense layers, mirrored transposed convs).
pub fn seg_flops(cfg: &SegNetConfig) -> f64 {
    use crate::models::seg_net::{KERNEL, STRIDE};
    let mut side = cfg.image_size;
    let mut c_in = cfg.in_channels;
    let mut fwd = 0.0;
    let mut first = 0.0; // the first conv's forward: no input gradient
    let mut deconvs = Vec::new();
    for (i, &c_out) in cfg.channels.iter().enumerate() {
        side /= STRIDE;
        let macs = conv_macs(c_in, c_out, KERNEL, side * side);
        if i == 0 {
            first = macs;
        }
        fwd += macs;
        // The mirrored transposed conv reads this conv's output size.
        let back_out = if i == 0 { cfg.n_classes } else { c_in };
        deconvs.push(conv_macs(c_out, back_out, KERNEL, side * side));
        c_in = c_out;
    }
    let flat = c_in * side * side;
    fwd += 2.0 * (flat * cfg.embedding_dim) as f64; // enc_fc and dec_fc
    fwd += deconvs.iter().sum::<f64>();
    2.0 * (3.0 * fwd - first)
}

/// One sample's FLOPs as [`seg_flops`] counts them, for the depth net (docs/models.md:
/// three convs, no padding, each followed by a max-pool; two dense layers).
/// `None` when the sizes do not fit.
pub fn depth_flops(cfg: &DepthNetConfig) -> Option<f64> {
    let sides = cfg.spatial_sizes().ok()?; // [in, conv1, pool1, conv2, pool2, ...]
    let k = cfg.kernel_size;
    let mut c_in = 1;
    let mut fwd = 0.0;
    let mut first = 0.0;
    for (i, &c_out) in cfg.filters.iter().enumerate() {
        let out = sides[1 + 2 * i];
        let macs = conv_macs(c_in, c_out, k, out * out);
        if i == 0 {
            first = macs;
        }
        fwd += macs;
        c_in = c_out;
    }
    let features = cfg.feature_dim().ok()?;
    fwd += (features * cfg.hidden + cfg.hidden) as f64; // fc1, fc2
    Some(2.0 * (3.0 * fwd - first))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_flops_follow_the_layer_shapes() {
        // The seg net by hand: convs 3-16-32-64-128 at sides 64, 32, 16, 8;
        // dense 8192 <-> 64; transposed convs 128-64-32-16-8 from sides 8..64.
        let convs = [
            3 * 16 * 64 * 64,
            16 * 32 * 32 * 32,
            32 * 64 * 16 * 16,
            64 * 128 * 8 * 8,
        ];
        let deconvs = [
            128 * 64 * 8 * 8,
            64 * 32 * 16 * 16,
            32 * 16 * 32 * 32,
            16 * 8 * 64 * 64,
        ];
        let macs: usize =
            convs.iter().chain(&deconvs).map(|m| m * 16).sum::<usize>() + 2 * 8192 * 64;
        let cfg = SegNetConfig {
            n_classes: 8,
            ..Default::default()
        };
        let want = 2.0 * (3.0 * macs as f64 - (convs[0] * 16) as f64);
        assert_eq!(seg_flops(&cfg), want);
        // The depth net: 1-5 k5 at 62x62, 5-5 at 14x14 and at 2x2; 5-10-1.
        let macs = 25 * (5 * 62 * 62 + 25 * 14 * 14 + 25 * 2 * 2) + 5 * 10 + 10;
        let want = 2.0 * (3.0 * macs as f64 - (25 * 5 * 62 * 62) as f64);
        assert_eq!(depth_flops(&DepthNetConfig::default()), Some(want));
    }

    #[test]
    fn the_peak_is_positive_where_there_is_fma() {
        if let Some(p) = measure_peak(2) {
            assert!(p.one_thread_gflops > 0.0 && p.all_threads_gflops > 0.0);
            assert_eq!((p.lanes % 8, p.threads), (0, 2));
        }
    }
}
