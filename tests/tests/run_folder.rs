//! What a start does to `--out` when it fails before training: nothing.

use std::net::TcpListener;
use std::process::Command;

use integration::{binaries, dataset, scratch};

#[test]
fn a_start_that_cannot_serve_leaves_out_as_it_found_it() {
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let listen = taken.local_addr().unwrap().to_string();
    let dir = scratch();
    let out = dir.path().join("out");
    let failed = Command::new(&binaries().coordinator)
        .args([
            "--spawn-local",
            "--split",
            "synth",
            "--listen",
            &listen,
            "--data",
        ])
        .arg(dataset())
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!failed.status.success());
    let stderr = String::from_utf8_lossy(&failed.stderr);
    assert!(
        stderr.contains(&format!("cannot listen on {listen}: the port is taken")),
        "{stderr}"
    );
    assert!(
        !out.exists(),
        "{:?}",
        std::fs::read_dir(&out).map(|e| e.count())
    );
}
