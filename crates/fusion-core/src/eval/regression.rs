//! Comparing a fresh `report.json` with a committed expected one (CI's
//! regression check on the fixtures).
//!
//! Integers, booleans and strings must be equal, except fields that name
//! where a file lies (`path`, `config_file`) and the sha256 of weight files;
//! floats must agree within a relative tolerance. Training on the fixtures
//! gives the same bits at any thread count and on any x86-64 CPU with AVX2
//! and FMA (docs/performance.md, "Same bits on every CPU"); the hashes are
//! left out and the tolerance kept for other platforms (another architecture,
//! another libm), where the last bits may differ. It is not a margin for
//! chaotic outputs: the closed loop's lateral errors moved by up to 4.6 %
//! when the bits did (session 9), so bits that move show here.

use serde_json::Value;

/// Fields that say where things are, or hash bits the tolerance allows to move.
const LOCATION_FIELDS: [&str; 3] = ["path", "config_file", "sha256"];

/// Relative tolerance of float fields (absolute below 1e-9).
pub const FLOAT_TOLERANCE: f64 = 1e-4;

/// Every difference between `expected` and `actual`, as `json.path: what`.
pub fn diff(expected: &Value, actual: &Value) -> Vec<String> {
    let mut out = Vec::new();
    walk("$", expected, actual, &mut out);
    out
}

fn walk(at: &str, e: &Value, a: &Value, out: &mut Vec<String>) {
    match (e, a) {
        (Value::Object(eo), Value::Object(ao)) => {
            for (k, ev) in eo {
                if LOCATION_FIELDS.contains(&k.as_str()) {
                    continue;
                }
                match ao.get(k) {
                    Some(av) => walk(&format!("{at}.{k}"), ev, av, out),
                    None => out.push(format!("{at}.{k}: missing")),
                }
            }
            for k in ao.keys().filter(|k| !eo.contains_key(*k)) {
                out.push(format!("{at}.{k}: not expected"));
            }
        }
        (Value::Array(ea), Value::Array(aa)) => {
            if ea.len() != aa.len() {
                out.push(format!("{at}: {} entries, expected {}", aa.len(), ea.len()));
            }
            for (i, (ev, av)) in ea.iter().zip(aa).enumerate() {
                walk(&format!("{at}[{i}]"), ev, av, out);
            }
        }
        (Value::Number(en), Value::Number(an)) if en.is_f64() || an.is_f64() => {
            let (x, y) = (
                en.as_f64().unwrap_or(f64::NAN),
                an.as_f64().unwrap_or(f64::NAN),
            );
            let scale = x.abs().max(y.abs());
            if (x - y).abs() > FLOAT_TOLERANCE * scale && (x - y).abs() > 1e-9 {
                out.push(format!(
                    "{at}: {y}, expected {x} (tolerance {FLOAT_TOLERANCE} relative)"
                ));
            }
        }
        _ if e != a => out.push(format!("{at}: {a}, expected {e}")),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn equal_reports_and_moved_files_pass() {
        let e = json!({"huber": {"cells": [{"huber_e3": 1.25, "samples": 24}]}, "path": "a/b"});
        let a =
            json!({"huber": {"cells": [{"huber_e3": 1.25000001, "samples": 24}]}, "path": "c/d"});
        assert!(diff(&e, &a).is_empty());
    }

    #[test]
    fn a_changed_loss_or_count_fails_but_a_hash_alone_does_not() {
        let e = json!({"huber_e3": 1.25, "successes": 2, "sha256": "ab", "cells": [1, 2]});
        let a = json!({"huber_e3": 1.3, "successes": 1, "sha256": "cd", "cells": [1]});
        let d = diff(&e, &a);
        assert_eq!(d.len(), 3, "{d:?}");
        assert!(d
            .iter()
            .any(|m| m.starts_with("$.huber_e3: 1.3, expected 1.25")));
        assert!(d.iter().any(|m| m.starts_with("$.cells: 1 entries")));
    }
}
