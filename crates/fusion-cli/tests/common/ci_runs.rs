//! The ci profile's configs pointed into a temp folder, for tests that train
//! producers and heads once (from the committed fixtures) and then evaluate
//! or serve them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

use super::repo_root;

/// A temp folder that receives the ci profile's runs and edited configs.
pub struct CiRuns {
    dir: tempfile::TempDir,
}

impl CiRuns {
    pub fn new() -> CiRuns {
        CiRuns {
            dir: tempfile::tempdir().expect("temp folder"),
        }
    }

    /// A new folder with the ci profile's producers (seg-train, depth-train)
    /// and the fusion heads `fusion-<mode>.toml` of `modes` (seed 1) trained in it.
    pub fn with_heads(modes: &[&str]) -> CiRuns {
        let ci = CiRuns::new();
        let seg = ci.config("seg.toml", |s| s);
        run_ok(env!("CARGO_BIN_EXE_seg-train"), &seg, &[]);
        let depth = ci.config("depth.toml", |s| s);
        run_ok(env!("CARGO_BIN_EXE_depth-train"), &depth, &[]);
        for mode in modes {
            let cfg = ci.config(&format!("fusion-{mode}.toml"), |s| s);
            run_ok(env!("CARGO_BIN_EXE_fusion-train"), &cfg, &["--seed", "1"]);
        }
        ci
    }

    /// The temp folder.
    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Where the redirected `runs/ci` lies.
    pub fn runs(&self) -> PathBuf {
        self.dir.path().join("runs")
    }

    /// configs/ci/<name> with `runs/ci` redirected into the temp folder and
    /// then `edit`ed, in a file of its own per call: tests run in parallel,
    /// and none may rewrite a config (or the log beside it) another reads.
    pub fn config(&self, name: &str, edit: impl FnOnce(String) -> String) -> PathBuf {
        static CALLS: AtomicUsize = AtomicUsize::new(0);
        let n = CALLS.fetch_add(1, Ordering::Relaxed);
        let text = std::fs::read_to_string(repo_root().join("configs/ci").join(name))
            .unwrap_or_else(|e| panic!("configs/ci/{name}: {e}"));
        let path = self.dir.path().join(format!("{n:03}-{name}"));
        let runs = self.runs();
        std::fs::write(&path, edit(text.replace("runs/ci", runs.to_str().unwrap())))
            .expect("write config");
        path
    }
}

/// Runs a stage binary from the repository root, with the committed
/// fixtures' decoded caches under target/ rather than in fixtures/ (which
/// another test walks).
pub fn run_in_repo(bin: &str, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .current_dir(repo_root())
        .env("FUSION_CACHE_DIR", repo_root().join("target/test-cache"))
        .output()
        .expect("run the stage binary")
}

/// `bin --config <config> [args]`, which must succeed.
pub fn run_ok(bin: &str, config: &Path, args: &[&str]) -> Output {
    let mut all = vec!["--config", config.to_str().expect("UTF-8 path")];
    all.extend_from_slice(args);
    let out = run_in_repo(bin, &all);
    assert!(
        out.status.success(),
        "{bin}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// An eval.toml that keeps only the `[[models]]` blocks named in `keep`
/// (and the `[closed_loop]` tables a dropped block may carry after it), with
/// a closed loop of one episode of `max_steps` steps: fast enough for a test.
pub fn eval_with_models(text: &str, keep: &[&str], max_steps: u32) -> String {
    let mut blocks = text.split("[[models]]");
    let mut out = blocks.next().unwrap_or_default().to_string();
    for block in blocks {
        let named = |want: &str| {
            block
                .lines()
                .any(|l| l.split('#').next().unwrap_or("").trim() == format!("name = \"{want}\""))
        };
        if keep.iter().any(|k| named(k)) {
            out.push_str("[[models]]");
            out.push_str(block);
        } else if let Some(i) = block.find("[closed_loop]") {
            out.push_str(&block[i..]);
        }
    }
    out.replace("episodes = 2", "episodes = 1")
        .replace("max_steps = 120", &format!("max_steps = {max_steps}"))
}

/// Copies the folder `from` to `to`, leaving out decoded caches (`.cache`).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read folder") {
        let e = e.expect("folder entry");
        if e.file_name() == ".cache" {
            continue;
        }
        let dst = to.join(e.file_name());
        if e.file_type().expect("file type").is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), &dst).expect("copy");
        }
    }
}
