//! Renderer speed and a fingerprint of its pixels, for before/after comparisons.
//!
//! `cargo run --release -p fusion-sim --example render_bench -- [FRAMES] [DRIVES]`
//! drives the expert for FRAMES frames (default 200) in each of DRIVES drives
//! (default 14) per world, the staircase and the town with the quick
//! profile's road users; drive `d` runs in `Weather::ALL[d % 14]`. It prints
//! one FNV-1a hash per drive over every frame's RGB bytes, depth bits and
//! classes (two builds render the same pixels only if every hash matches)
//! and the seconds spent in `Simulator::observe` (the renderer) per frame.

use std::time::{Duration, Instant};

use fusion_sim::expert::ExpertKind;
use fusion_sim::traffic::TrafficConfig;
use fusion_sim::{Frame, Scenario, SimConfig, Simulator, Weather, WorldKind};

struct Fnv(u64);

impl Fnv {
    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }

    fn frame(&mut self, f: &Frame) {
        self.bytes(&f.rgb);
        for d in &f.depth_m {
            self.bytes(&d.to_bits().to_le_bytes());
        }
        for c in &f.class {
            self.bytes(&[*c as u8]);
        }
    }
}

fn config(world: WorldKind) -> SimConfig {
    let mut cfg = SimConfig {
        world,
        ..SimConfig::default()
    };
    cfg.expert.kind = ExpertKind::Autopilot;
    if world == WorldKind::Town {
        // configs/quick/datagen.toml's road users.
        cfg.traffic = TrafficConfig::shipped_town();
    }
    cfg.validate().expect("a valid simulator config");
    cfg
}

fn main() {
    let mut args = std::env::args().skip(1).map(|a| {
        a.parse::<u64>()
            .unwrap_or_else(|_| panic!("expected a count, got {a:?}"))
    });
    let frames = args.next().unwrap_or(200);
    let drives = args.next().unwrap_or(14);
    let mut total = Duration::ZERO;
    let mut rendered = 0u64;
    let mut all = Fnv(0xcbf2_9ce4_8422_2325);
    for world in [WorldKind::Staircase, WorldKind::Town] {
        let cfg = config(world);
        for d in 0..drives {
            let weather = Weather::ALL[d as usize % Weather::ALL.len()];
            let scenario = Scenario {
                world_seed: 1000 + d,
                track_length_m: 400.0 + frames as f64,
                start_s: 10.0,
                start_offset_m: 0.0,
                start_speed: cfg.vehicle.cruise_speed,
            };
            let mut sim = Simulator::new(cfg.clone(), weather, scenario);
            let mut hash = Fnv(0xcbf2_9ce4_8422_2325);
            for _ in 0..frames {
                let t = Instant::now();
                let frame = sim.observe();
                total += t.elapsed();
                rendered += 1;
                hash.frame(frame);
                let steer = sim.expert_steer();
                if sim.step(steer).end_of_road {
                    sim.reset(scenario);
                }
            }
            all.bytes(&hash.0.to_le_bytes());
            println!("{world:?} drive {d} {}: {:016x}", weather.name(), hash.0);
        }
    }
    println!("all drives: {:016x}", all.0);
    println!(
        "render: {rendered} frames, {:.3} ms/frame (wall, in observe)",
        total.as_secs_f64() * 1e3 / rendered as f64
    );
}
