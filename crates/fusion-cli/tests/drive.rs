//! The policy server `drive` through its binary, on heads trained from the
//! committed fixtures: it answers evaluate's steer for every test frame,
//! refuses bad frames and keeps serving, outlives clients that vanish
//! mid-frame, and the built-in simulator's closed loop drives through it.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;

use fusion_core::data::codec::{decode_png, ImageKind};
use fusion_core::data::Dataset;
use fusion_core::data::Images;
use fusion_core::eval::closed_loop::{drive, summarise, DriveConfig};
use fusion_core::eval::policy::{Blank, Policy, PolicyFiles};
use fusion_core::serve::client::Client;
use fusion_core::serve::Address;
use serde_json::{json, Value};

use common::ci_runs::{eval_with_models, run_in_repo as run, run_ok, CiRuns};
use common::repo_root as root;

/// The ci profile's producers, the conditional and multiplier heads and an
/// evaluation of both, trained once into a temp folder for all tests.
struct Trained {
    ci: CiRuns,
    /// The eval config the evaluation ran with.
    eval: PathBuf,
}

impl Trained {
    fn path(&self) -> &Path {
        self.ci.path()
    }

    fn runs(&self) -> PathBuf {
        self.ci.runs()
    }

    fn eval_dir(&self) -> PathBuf {
        self.runs().join("eval")
    }

    /// configs/ci/drive.toml serving `head` (a fusion-<head> run).
    fn drive_config(&self, head: &str) -> PathBuf {
        self.ci.config("drive.toml", |s| {
            s.replace("fusion-conditional/", &format!("fusion-{head}/"))
                .replace("mode = \"conditional\"", &format!("mode = \"{head}\""))
        })
    }
}

fn trained() -> &'static Trained {
    static TRAINED: OnceLock<Trained> = OnceLock::new();
    TRAINED.get_or_init(|| {
        let ci = CiRuns::with_heads(&["conditional", "multiplier"]);
        // Only the two served heads, one closed-loop episode.
        let eval = ci.config("eval.toml", |s| {
            eval_with_models(&s, &["conditional", "multiplier"], 40)
        });
        run_ok(env!("CARGO_BIN_EXE_evaluate"), &eval, &[]);
        Trained { ci, eval }
    })
}

/// A running `drive`; killed when dropped. Its stderr goes to a file.
struct Server {
    child: Child,
    addr: Address,
    log: PathBuf,
}

impl Server {
    fn start(config: &Path, listen: &str) -> Server {
        let log = config.with_extension("log");
        let mut child = Command::new(env!("CARGO_BIN_EXE_drive"))
            .args(["--config", config.to_str().unwrap(), "--listen", listen])
            .current_dir(root())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .strip_prefix("drive: listening on ")
            .and_then(|rest| rest.split(' ').next())
            .unwrap_or_else(|| {
                panic!(
                    "no listening line: {line:?}; stderr: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            });
        Server {
            addr: Address::parse(addr).unwrap(),
            child,
            log,
        }
    }

    fn client(&self) -> Client {
        Client::connect(&self.addr).unwrap()
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// RGB bytes and the depth PNG's bytes (the 24-bit code) of every sample.
fn frames(ds: &Dataset) -> Vec<(String, u32, Vec<u8>, Vec<u8>)> {
    let c = ds.camera();
    ds.samples()
        .map(|s| {
            let png = |kind| {
                let path = ds.image_path(kind, s.episode, s.index).unwrap();
                decode_png(&std::fs::read(&path).unwrap(), c.width, c.height, &path).unwrap()
            };
            (
                ds.episode(s.episode).id().to_string(),
                ds.measurement(s).unwrap().frame,
                png(ImageKind::Rgb),
                png(ImageKind::Depth),
            )
        })
        .collect()
}

fn steer_header(width: u32, sensors: &str) -> Value {
    json!({
        "width": width,
        "height": width,
        "channels": 3,
        "blank_rgb": sensors == "depth-only",
        "blank_depth": sensors == "rgb-only",
    })
}

/// predictions.csv rows of `model`: (weather, sensors, episode, frame) -> (prediction, m_d, m_e).
type Predictions =
    std::collections::HashMap<(String, String, String, u32), (f64, Option<f64>, Option<f64>)>;

fn predictions(t: &Trained, model: &str) -> Predictions {
    let csv = std::fs::read_to_string(t.eval_dir().join("predictions.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[col("model")] == model)
        .map(|f| {
            let num = |c: &str| f[col(c)].parse::<f64>().ok();
            (
                (
                    f[col("weather")].to_string(),
                    f[col("sensors")].to_string(),
                    f[col("episode")].to_string(),
                    f[col("frame")].parse().unwrap(),
                ),
                (num("prediction").unwrap(), num("m_d"), num("m_e")),
            )
        })
        .collect()
}

#[test]
fn the_server_answers_evaluates_steer_for_every_test_frame() {
    let t = trained();
    for (head, model) in [("conditional", "conditional"), ("multiplier", "multiplier")] {
        let server = Server::start(&t.drive_config(head), "127.0.0.1:0");
        let mut client = server.client();
        let info = client.info().unwrap();
        assert_eq!(info["mode"], head, "{info}");
        let want = predictions(t, model);
        let mut compared = 0;
        for set in ["test-ClearNoon", "test-MidRainSunset"] {
            let ds = Dataset::open(root().join("fixtures/ci").join(set)).unwrap();
            let weather = ds.info().spec.weather.name().to_string();
            for (episode, frame, rgb, depth) in frames(&ds) {
                for sensors in ["both", "depth-only", "rgb-only"] {
                    let reply = client
                        .request(&steer_header(ds.camera().width, sensors), &rgb, &depth)
                        .unwrap();
                    assert_eq!(reply["ok"], true, "{reply}");
                    let key = (weather.clone(), sensors.to_string(), episode.clone(), frame);
                    let (pred, m_d, m_e) = want[&key];
                    let raw = reply["steer_raw"].as_f64().unwrap();
                    assert!(
                        (raw - pred).abs() <= 1e-6,
                        "{head} {key:?}: server {raw}, evaluate {pred}"
                    );
                    assert_eq!(reply["steer"].as_f64().unwrap(), raw.clamp(-1.0, 1.0));
                    match head {
                        "multiplier" => {
                            let m = &reply["multipliers"];
                            for (got, want) in [(&m["depth"], m_d), (&m["rgb"], m_e)] {
                                assert!((got.as_f64().unwrap() - want.unwrap()).abs() <= 1e-6);
                            }
                        }
                        _ => {
                            assert_eq!(reply["conditional"].as_array().unwrap().len(), 1);
                            assert!(reply["multipliers"].is_null());
                        }
                    }
                    compared += 1;
                }
            }
        }
        assert_eq!(compared, want.len(), "every prediction of {model} compared");
    }
}

#[test]
fn bad_frames_are_refused_and_the_connection_goes_on() {
    let t = trained();
    let mut server = Server::start(&t.drive_config("conditional"), "127.0.0.1:0");
    let mut client = server.client();
    let (rgb, depth) = (vec![90u8; 128 * 128 * 3], vec![0u8; 128 * 128 * 3]);
    let good = |c: &mut Client| {
        let r = c.request(&steer_header(128, "both"), &rgb, &depth).unwrap();
        assert_eq!(r["ok"], true, "{r}");
        r["steer"].as_f64().unwrap()
    };
    let first = good(&mut client);
    let refused = |c: &mut Client, header: Value, rgb: &[u8], depth: &[u8], words: &[&str]| {
        let r = c.request(&header, rgb, depth).unwrap();
        assert_eq!(r["ok"], false, "{r}");
        let e = r["error"].as_str().unwrap();
        for w in words {
            assert!(e.contains(w), "{w:?} not in {e:?}");
        }
        assert_eq!(e.lines().count(), 1);
    };
    let small = vec![0u8; 64 * 64 * 3];
    refused(
        &mut client,
        json!({"width": 64, "height": 64, "channels": 3}),
        &small,
        &small,
        &["64x64", "128x128"],
    );
    refused(
        &mut client,
        json!({"width": 128, "height": 128, "channels": 1}),
        &depth[..128 * 128],
        &depth[..128 * 128],
        &["channels 1", "expected 3", "4"],
    );
    refused(
        &mut client,
        steer_header(128, "both"),
        &rgb[..1000],
        &depth,
        &["rgb: 1000 bytes", "49152", "truncated"],
    );
    refused(
        &mut client,
        json!({"width": 128, "height": 128, "channels": 4}),
        &rgb,
        &depth,
        &["65536"],
    );
    refused(
        &mut client,
        json!({"width": 128, "heigth": 128}),
        &[],
        &[],
        &["heigth"],
    );
    // The same connection still answers, with the same steer as before.
    assert_eq!(good(&mut client), first);
    assert!(server.alive());
    let log = std::fs::read_to_string(&server.log).unwrap();
    assert!(log.contains("refused a request: frame is 64x64"), "{log}");
}

#[test]
fn a_client_gone_mid_frame_does_not_stop_the_server() {
    let t = trained();
    let mut server = Server::start(&t.drive_config("conditional"), "127.0.0.1:0");
    let mut bytes = Vec::new();
    fusion_core::serve::protocol::write_request(
        &mut bytes,
        &steer_header(128, "both"),
        &vec![7u8; 128 * 128 * 3],
        &vec![0u8; 128 * 128 * 3],
    )
    .unwrap();
    // Gone without a word, in the middle of the RGB image.
    {
        let mut c = server.client();
        c.stream().write_all(&bytes[..bytes.len() / 3]).unwrap();
    }
    // Half-closed in the middle of the depth image: told why.
    let mut c = server.client();
    c.stream().write_all(&bytes[..bytes.len() * 5 / 6]).unwrap();
    c.stream().shutdown_write().unwrap();
    let reply = fusion_core::serve::protocol::read_message(c.stream()).unwrap();
    assert_eq!(reply["ok"], false);
    let e = reply["error"].as_str().unwrap();
    assert!(e.contains("truncated") && e.contains("depth image"), "{e}");
    // A new client is served.
    let mut c = server.client();
    let r = c
        .request(
            &steer_header(128, "both"),
            &[7u8; 128 * 128 * 3],
            &[0u8; 128 * 128 * 3],
        )
        .unwrap();
    assert_eq!(r["ok"], true, "{r}");
    assert!(server.alive());
    let log = std::fs::read_to_string(&server.log).unwrap();
    assert!(log.contains("connection dropped"), "{log}");
}

#[test]
fn the_simulators_closed_loop_drives_through_the_server() {
    let t = trained();
    let config = t.drive_config("conditional");
    let server = Server::start(&config, "127.0.0.1:0");
    let mut client = server.client();
    let runs = t.runs();
    let policy = Policy::load(&PolicyFiles {
        config: &config,
        seg: &runs.join("seg/seg.safetensors"),
        depth: &runs.join("depth/depth.safetensors"),
        head: &runs.join("fusion-conditional/seed-1/fusion.safetensors"),
        mode: None,
    })
    .unwrap();
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(t.eval_dir().join("report.json")).unwrap())
            .unwrap();
    let eval_cfg: Value = toml_to_json(&t.eval);
    let drive_cfg: DriveConfig =
        serde_json::from_value(eval_cfg["closed_loop"]["drive"].clone()).unwrap();
    // Video 1: the main model, ClearNoon, both sensors, the first test episode.
    let ds = Dataset::open(root().join("fixtures/ci/test-ClearNoon")).unwrap();
    let sim: fusion_sim::SimConfig =
        serde_json::from_value(ds.info().spec.generator.as_ref().unwrap()["config"]["sim"].clone())
            .unwrap();
    let scenario = ds.info().episodes[0].scenario.clone().unwrap();
    let mut max_diff = 0f64;
    let result = drive(
        &sim,
        ds.info().spec.weather,
        &scenario,
        &drive_cfg,
        |frame| {
            let reply = client.steer_frame(frame, Blank::default()).unwrap();
            assert_eq!(reply["ok"], true, "{reply}");
            let steer = reply["steer"].as_f64().unwrap();
            let direct = policy
                .infer(
                    &Images::from_frame(frame, policy.max_depth_m),
                    Blank::default(),
                )
                .unwrap()
                .steer;
            max_diff = max_diff.max((steer - direct).abs());
            steer
        },
    );
    assert!(result.steps > 10, "{result:?}");
    // Both see depth through the 24-bit code a recorded frame carries
    // (Images::from_frame), so the nets compute the same f32 steer; what is
    // left is the f64 rounding of the reply's arithmetic (~1e-17).
    assert!(
        max_diff < 1e-12,
        "server and in-process steer differ by {max_diff}"
    );
    let case = report["closed_loop"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["video"] == 1)
        .unwrap();
    let served = serde_json::to_value(summarise(&[result])).unwrap();
    // The same steer every step, so the same drive: every count equal, the
    // lateral errors to f64 rounding.
    let (served, want) = (served.as_object().unwrap(), &case["summary"]);
    for (key, value) in served {
        match value.as_u64() {
            // Counts, and the route mode (a string).
            Some(_) => assert_eq!(value, &want[key], "{key}: {served:?} vs {case}"),
            None if !value.is_f64() => {
                assert_eq!(value, &want[key], "{key}: {served:?} vs {case}")
            }
            None => {
                let (a, b) = (value.as_f64().unwrap(), want[key].as_f64().unwrap());
                assert!(
                    (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                    "{key}: {a} vs {b}"
                );
            }
        }
    }
}

fn toml_to_json(path: &Path) -> Value {
    let v: toml::Value = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    serde_json::to_value(v).unwrap()
}

#[test]
fn a_unix_socket_serves_and_bad_configs_are_refused_in_one_line() {
    let t = trained();
    let sock = t.path().join("drive.sock");
    let listen = format!("unix:{}", sock.display());
    let server = Server::start(&t.drive_config("multiplier"), &listen);
    let info = server.client().info().unwrap();
    assert_eq!(info["signals"], json!(["multipliers"]), "{info}");
    assert_eq!(
        (info["width"].as_u64(), info["protocol"].as_u64()),
        (Some(128), Some(1))
    );
    drop(server);

    let bin = env!("CARGO_BIN_EXE_drive");
    let file_name = |p: &Path| p.file_name().unwrap().to_str().unwrap().to_string();
    let one_line = |out: Output, words: &[&str]| {
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        for w in words {
            assert!(err.contains(w), "{w:?} not in {err}");
        }
    };
    let open = t.ci.config("drive.toml", |s| {
        s.replace("127.0.0.1:7871", "0.0.0.0:7871")
    });
    one_line(
        run(bin, &["--config", open.to_str().unwrap()]),
        &[&file_name(&open), "field \"listen\"", "not a loopback"],
    );
    let swapped = t.ci.config("drive.toml", |s| {
        s.replace("seg/seg.safetensors", "depth/depth.safetensors")
    });
    one_line(
        run(bin, &["--config", swapped.to_str().unwrap()]),
        &["depth.safetensors", "not a seg-train output"],
    );
    let wrong_mode = t.ci.config("drive.toml", |s| {
        s.replace("mode = \"conditional\"", "mode = \"naive\"")
    });
    one_line(
        run(bin, &["--config", wrong_mode.to_str().unwrap()]),
        &[&file_name(&wrong_mode), "field \"mode\"", "Conditional"],
    );
}
