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
            // A cause whose text the message already shows (an io::Error
            // inside "path: No such file ...") is not repeated.
            let mut line = String::new();
            for cause in err.chain() {
                let text = cause.to_string();
                if line.contains(&text) {
                    continue;
                }
                if !line.is_empty() {
                    line.push_str(": ");
                }
                line.push_str(&text);
            }
            eprintln!("error: {}", fusion_core::error::one_line(&line));
            ExitCode::FAILURE
        }
    }
}
