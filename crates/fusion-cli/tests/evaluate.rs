//! `evaluate` through its binary, on heads trained from the committed
//! fixtures: the report recomputes from predictions.csv, is deterministic,
//! and bad inputs are refused with one line and no report left behind.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

use common::ci_runs::{copy_dir, eval_with_models, run_in_repo, CiRuns};
use common::repo_root as root;

/// A CSV file read strictly (every row as wide as the header, quoting as
/// RFC 4180): the header and the rows.
fn read_csv_strictly(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::ReaderBuilder::new()
        .flexible(false)
        .from_path(path)
        .unwrap();
    let header = r.headers().unwrap().iter().map(str::to_string).collect();
    let rows = r
        .records()
        .map(|rec| {
            rec.unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                .iter()
                .map(str::to_string)
                .collect()
        })
        .collect();
    (header, rows)
}

fn one_line_error(out: &Output) -> String {
    assert!(!out.status.success(), "expected failure");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    err
}

/// The ci profile's producers and three heads, trained once for all tests.
fn trained() -> &'static CiRuns {
    static TRAINED: OnceLock<CiRuns> = OnceLock::new();
    TRAINED.get_or_init(|| CiRuns::with_heads(&["conditional", "multiplier", "health"]))
}

fn evaluate(config: &Path) -> Output {
    run_in_repo(
        env!("CARGO_BIN_EXE_evaluate"),
        &["--config", config.to_str().unwrap()],
    )
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Two heads and a short closed loop keep the test fast; the report goes
/// to `<runs>/<out>`.
fn eval_config(t: &CiRuns, out: &str, extra: impl Fn(String) -> String) -> PathBuf {
    t.config("eval.toml", |s| {
        let s = eval_with_models(&s, &["conditional", "multiplier", "health"], 30);
        extra(s.replace("/eval\"", &format!("/{out}\"")))
    })
}

#[test]
fn report_recomputes_from_predictions_and_is_deterministic() {
    let t = trained();
    let (a, b) = (
        eval_config(t, "eval-a", |s| s),
        eval_config(t, "eval-b", |s| s),
    );
    ok(evaluate(&a));
    ok(evaluate(&b));
    let (ra, rb) = (t.runs().join("eval-a"), t.runs().join("eval-b"));
    let json_a = std::fs::read_to_string(ra.join("report.json")).unwrap();
    let json_b = std::fs::read_to_string(rb.join("report.json")).unwrap();
    // The config file name differs between the two runs; nothing else may.
    let strip = |s: &str| {
        s.lines()
            .filter(|l| !l.contains("\"config_file\""))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(
        strip(&json_a),
        strip(&json_b),
        "two runs of one evaluation differ"
    );
    for f in [
        "report.md",
        "predictions.csv",
        "reconstruction.png",
        "multipliers.png",
        "multipliers.csv",
        "trajectories-1.png",
    ] {
        assert!(ra.join(f).is_file(), "missing {f}");
    }

    // The Huber table, recomputed independently from predictions.csv.
    let report: serde_json::Value = serde_json::from_str(&json_a).unwrap();
    let (header, rows) = read_csv_strictly(&ra.join("predictions.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let main = report["huber"]["model"].as_str().unwrap();
    let cells = report["huber"]["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 6);
    for cell in cells {
        let (weather, sensors) = (
            cell["weather"].as_str().unwrap(),
            cell["sensors"].as_str().unwrap(),
        );
        let (mut sum, mut n) = (0.0f64, 0usize);
        for f in &rows {
            if f[col("model")] == main
                && f[col("weather")] == weather
                && f[col("sensors")] == sensors
            {
                let e = (f[col("prediction")].parse::<f64>().unwrap()
                    - f[col("target")].parse::<f64>().unwrap())
                .abs();
                sum += if e <= 1.0 { 0.5 * e * e } else { e - 0.5 };
                n += 1;
            }
        }
        assert_eq!(n as u64, cell["samples"].as_u64().unwrap());
        let recomputed = sum / n as f64 * 1e3;
        let reported = cell["huber_e3"].as_f64().unwrap();
        assert!(
            (recomputed - reported).abs() <= 1e-6 * reported.abs().max(1.0),
            "{weather} {sensors}: {recomputed} vs {reported}"
        );
        assert!(cell["paper_e3"].as_f64().is_some());
    }
    // Multiplier heads carry their multipliers into the CSV.
    assert!(rows
        .iter()
        .any(|f| f[col("model")] == "multiplier" && !f[col("m_d")].is_empty()));
    let (header, rows) = read_csv_strictly(&ra.join("multipliers.csv"));
    assert_eq!(header, ["weather", "sensors", "frame", "m_d", "m_e"]);
    assert!(!rows.is_empty());
    // Nine closed-loop cases, as the paper's nine videos.
    assert_eq!(report["closed_loop"].as_array().unwrap().len(), 9);

    // The failure catalogue: every head against every failure, beside the
    // best single-sensor model, and one AUROC per signal in [0, 1].
    assert!(ra.join("catalogue.png").is_file());
    let cat = &report["catalogue"];
    let rows = cat["rows"].as_array().unwrap();
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["failure"].as_str().unwrap())
        .collect();
    for want in [
        "none",
        "depth: blank",
        "depth: noise",
        "depth: holes",
        "depth: frozen frame",
        "depth: saturated",
        "RGB: blank",
        "RGB: swapped",
        "RGB: MidRainSunset",
        "RGB: fog",
        "RGB: night",
        "RGB: noise",
        "RGB: blur",
        "RGB: over-exposure",
        "RGB: lens-occlusion",
    ] {
        assert!(names.contains(&want), "{want} not in {names:?}");
    }
    for r in rows {
        assert_eq!(r["cells"].as_array().unwrap().len(), 3, "{r}");
        if r["failure"].as_str().unwrap().starts_with("RGB") {
            assert_eq!(r["reference"], "depth net");
        }
    }
    // With no failure the catalogue's row is the ablation's "both" cell.
    let both = report["ablation"][0]["cells"][0]["mean_e3"]
        .as_f64()
        .unwrap();
    let none = rows[0]["cells"][0]["mean_e3"].as_f64().unwrap();
    assert!(
        (both - none).abs() <= 1e-9 * both.abs().max(1.0),
        "{both} {none}"
    );
    let signals: Vec<&str> = cat["signals"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    for want in [
        "multiplier: M_D",
        "multiplier: M_E",
        "conditional: C",
        "health: rgb_mahalanobis",
        "health: scale",
        // The cross-sensor signal, for every head.
        "multiplier: disagreement",
        "conditional: disagreement",
        "health: disagreement",
    ] {
        assert!(signals.contains(&want), "{want} not in {signals:?}");
    }
    for d in cat["detection"].as_array().unwrap() {
        for a in d["auroc"].as_array().unwrap() {
            let a = a.as_f64().unwrap();
            assert!((0.0..=1.0).contains(&a), "{d}");
        }
    }
    // A blank RGB image is told from a true one by the health head's entropy.
    let blank = cat["detection"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["failure"] == "RGB: blank")
        .unwrap();
    let k = signals
        .iter()
        .position(|s| *s == "health: seg_entropy")
        .unwrap();
    assert_eq!(blank["auroc"][k].as_f64(), Some(1.0), "{blank}");
    let cal = cat["calibration"].as_array().unwrap();
    assert!(cal
        .iter()
        .all(|c| (0.0..=1.0).contains(&c["coverage_90"].as_f64().unwrap())));
    assert!(cal
        .iter()
        .any(|c| c["weather"] == "MidRainSunset" && c["condition"] == "both"));
}

#[test]
fn a_gated_heads_ablation_cells_say_what_its_gate_did() {
    // The paper's table and the traces need their heads beside it.
    let t = CiRuns::with_heads(&["conditional", "multiplier", "health-gate"]);
    let cfg = t.config("eval.toml", |s| {
        eval_with_models(&s, &["conditional", "multiplier", "health, gated"], 30)
            .replace("enabled = true", "enabled = false")
            .replace("/eval\"", "/eval-gate\"")
    });
    ok(evaluate(&cfg));
    let out = t.runs().join("eval-gate");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let mut cells = 0;
    for row in report["ablation"].as_array().unwrap() {
        let gated = row["model"] == "health, gated";
        for c in row["cells"].as_array().unwrap() {
            let Some(g) = c.get("gate") else {
                assert!(!gated, "a gated head's cell without its gate: {c}");
                continue;
            };
            assert!(gated, "{} has no gate: {c}", row["model"]);
            cells += 1;
            let share = |k: &str| g[k].as_f64().unwrap();
            for k in ["depth", "rgb", "prior"] {
                assert!((0.0..=1.0).contains(&share(k)), "{k}: {c}");
            }
            // A blanked sensor scores its blank input: always gated.
            match c["sensors"].as_str().unwrap() {
                "depth-only" => assert_eq!(share("rgb"), 1.0, "{c}"),
                "rgb-only" => assert_eq!(share("depth"), 1.0, "{c}"),
                _ => {}
            }
            // The prior needs both sensors gated.
            assert!(share("prior") <= share("depth").min(share("rgb")), "{c}");
        }
    }
    // Every weather under every sensor configuration.
    let sets = report["inputs"]["test_sets"].as_array().unwrap().len();
    assert_eq!(cells, sets * 3);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Health gate on the test sets"), "{md}");
    // configs/ci's gated head blends its paths: a file without the blend's
    // weight is refused, naming the file and the tensor.
    let head = t
        .runs()
        .join("fusion-health-gate/seed-1/fusion.safetensors");
    let cut = t.runs().join("no-blend.safetensors");
    without_tensor(&head, "health.gate.fused_weight", &cut);
    let cfg = t.config("eval.toml", |s| {
        eval_with_models(&s, &["conditional", "multiplier", "health, gated"], 30)
            .replace("enabled = true", "enabled = false")
            .replace("/eval\"", "/eval-no-blend\"")
            .replace(head.to_str().unwrap(), cut.to_str().unwrap())
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(
        err.contains("no-blend.safetensors") && err.contains("health.gate.fused_weight"),
        "{err}"
    );
    assert!(!t.runs().join("eval-no-blend").exists());
}

/// Writes `head` without its tensor `name` (which it must have) to `out`,
/// metadata kept.
fn without_tensor(head: &std::path::Path, name: &str, out: &std::path::Path) {
    let bytes = std::fs::read(head).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != name)
        .collect();
    assert_eq!(kept.len() + 1, st.len(), "{} has no {name}", head.display());
    safetensors::serialize_to_file(kept, meta.metadata().clone(), out).unwrap();
}

#[test]
fn a_health_head_without_its_fit_is_refused() {
    let t = trained();
    let head = t.runs().join("fusion-health/seed-1/fusion.safetensors");
    let cut = t.runs().join("cut.safetensors");
    without_tensor(&head, "health.embedding.precision", &cut);
    let cfg = eval_config(t, "eval-cut", |s| {
        s.replace(head.to_str().unwrap(), cut.to_str().unwrap())
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(
        err.contains("cut.safetensors") && err.contains("health.embedding.precision"),
        "{err}"
    );
    assert!(!t.runs().join("eval-cut").exists());
}

#[test]
fn a_head_of_the_wrong_mode_is_refused() {
    let t = trained();
    let cfg = eval_config(t, "eval-wrong-mode", |s| {
        s.replacen("mode = \"conditional\"", "mode = \"naive\"", 1)
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(
        err.contains("models[0].mode") && err.contains("Conditional"),
        "{err}"
    );
    assert!(!t.runs().join("eval-wrong-mode").exists());
}

#[test]
fn a_missing_test_set_is_refused() {
    let t = trained();
    let cfg = eval_config(t, "eval-missing", |s| {
        s.replace("fixtures/ci/test-MidRainSunset", "fixtures/ci/test-Nowhere")
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(err.contains("test-Nowhere"), "{err}");
    assert!(!t.runs().join("eval-missing").exists());
}

#[test]
fn a_test_set_with_another_camera_is_refused() {
    let t = trained();
    let copy = t.path().join("test-other-camera");
    copy_dir(&root().join("fixtures/ci/test-MidRainSunset"), &copy);
    let info = copy.join("dataset.json");
    let text = std::fs::read_to_string(&info)
        .unwrap()
        .replace("\"fov_deg\": 90.0", "\"fov_deg\": 100.0");
    std::fs::write(&info, text).unwrap();
    let cfg = eval_config(t, "eval-camera", |s| {
        s.replace("fixtures/ci/test-MidRainSunset", copy.to_str().unwrap())
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(
        err.contains("test-other-camera/dataset.json") && err.contains("camera"),
        "{err}"
    );
    assert!(!t.runs().join("eval-camera").exists());
}

#[test]
fn an_unknown_sensor_configuration_is_refused() {
    let t = trained();
    let cfg = eval_config(t, "eval-sensors", |s| {
        s.replace("\"rgb-only\"]", "\"lidar-only\"]")
    });
    let err = one_line_error(&evaluate(&cfg));
    assert!(
        err.contains("field \"sensors[2]\"") && err.contains("lidar-only"),
        "{err}"
    );
    assert!(!t.runs().join("eval-sensors").exists());
}
