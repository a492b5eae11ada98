//! Running the `stylecity` binary from command-line tests.

use std::process::Command;

/// Runs `stylecity ARGS`, asserts that it succeeded (with its stderr if not), and returns its
/// stdout.
pub fn stdout_of(args: &[&str]) -> String {
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(args)
        .output()
        .expect("run stylecity");
    assert!(
        run.status.success(),
        "stylecity {args:?}: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    String::from_utf8_lossy(&run.stdout).into_owned()
}
