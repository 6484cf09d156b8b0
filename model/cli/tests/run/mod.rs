//! The `monodist` binary as the tests run it.
#![allow(dead_code)] // each test binary uses its own part of it

use std::path::Path;
use std::process::{Command, Output};

/// `monodist ARGS`, its output captured.
pub fn monodist(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_monodist"))
        .args(args)
        .output()
        .unwrap()
}

/// `monodist ARGS`, which must succeed; its stdout.
pub fn monodist_ok(args: &[&str]) -> String {
    let out = monodist(args);
    assert!(
        out.status.success(),
        "monodist {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> String {
    p.display().to_string()
}
