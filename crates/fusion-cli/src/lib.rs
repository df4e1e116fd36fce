//! Shared plumbing of the stage binaries: each `main` parses its arguments,
//! calls one `fusion_core::stages` function, and hands the result to
//! [`finish`], which prints an error as one line and picks the exit code.

use std::process::ExitCode;

/// Prints `error: <cause>: <cause>...` on one line for an error and returns
/// a non-zero exit code; success returns 0.
pub fn finish(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            let chain: Vec<String> = err.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", chain.join(": "));
            ExitCode::FAILURE
        }
    }
}
