//! What a worker says when its `--coordinator` address is wrong: at once that it is trying
//! and retrying, and what answered when something other than a coordinator did.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use integration::binaries;

fn worker(address: &str) -> Command {
    let mut command = Command::new(&binaries().worker);
    command
        .args(["--coordinator", address])
        .env("MONODIST_TOKEN", "first-contact")
        .stderr(Stdio::piped())
        .stdout(Stdio::null());
    command
}

/// A port nothing listens on: bound, then released.
fn closed_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn a_worker_says_at_once_that_it_is_retrying_an_unreachable_coordinator() {
    let address = format!("http://127.0.0.1:{}", closed_port());
    let mut child = worker(&address).spawn().unwrap();
    let started = Instant::now();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let said = lines.find_map(|line| {
        let line = line.ok()?;
        line.contains("retrying").then_some(line)
    });
    let waited = started.elapsed();
    child.kill().unwrap();
    child.wait().unwrap();
    let said = said.expect("the worker said it is retrying");
    assert!(
        said.contains(&address) && said.contains("up to 60 s"),
        "{said}"
    );
    assert!(waited < Duration::from_secs(10), "said after {waited:?}");
}

#[test]
fn a_worker_names_a_server_that_is_not_a_coordinator() {
    // An HTTP/1.1 server where a gRPC coordinator should be.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = format!("http://{}", listener.local_addr().unwrap());
    let server = std::thread::spawn(move || {
        for stream in listener.incoming().take(4) {
            let Ok(mut stream) = stream else { continue };
            let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
            let _ = stream.read(&mut [0; 1024]);
            let _ = stream.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n");
        }
    });
    let output = worker(&address).output().unwrap();
    drop(server);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("is --coordinator the coordinator's --listen address?"),
        "{stderr}"
    );
}
