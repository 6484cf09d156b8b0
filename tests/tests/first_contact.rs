//! What a worker says when its `--coordinator` address is wrong: at once that it is trying
//! and retrying, and what answered when something other than a coordinator did; and at once
//! when a second worker on a machine takes the first one's `--listen` port.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use integration::binaries;

/// A worker of `coordinator` serving its ring on any free port.
fn worker(coordinator: &str) -> Command {
    worker_listening(coordinator, "127.0.0.1:0")
}

fn worker_listening(coordinator: &str, listen: &str) -> Command {
    let mut command = Command::new(&binaries().worker);
    command
        .args(["--coordinator", coordinator, "--listen", listen])
        .env("MONODIST_TOKEN", "first-contact")
        .stderr(Stdio::piped())
        .stdout(Stdio::null());
    command
}

/// A port bound but never listened on: connections to it are refused, and, unlike a port
/// bound and released, no other test can be handed it while this socket lives.
fn refusing_port() -> tokio::net::TcpSocket {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind("127.0.0.1:0".parse().unwrap()).unwrap();
    socket
}

#[test]
fn a_worker_says_at_once_that_it_is_retrying_an_unreachable_coordinator() {
    let port = refusing_port();
    let address = format!("http://{}", port.local_addr().unwrap());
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
    drop(port);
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
    std::thread::spawn(move || {
        // Serves until the test process ends: however often the worker redials, something
        // answers.
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
            let _ = stream.read(&mut [0; 1024]);
            let _ = stream.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n");
        }
    });
    let output = worker(&address).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("is --coordinator the coordinator's --listen address?"),
        "{stderr}"
    );
}

#[test]
fn a_worker_whose_listen_port_is_taken_says_so_at_once() {
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let listen = taken.local_addr().unwrap().to_string();
    let started = Instant::now();
    let output = worker_listening("http://127.0.0.1:1", &listen)
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(started.elapsed() < Duration::from_secs(10));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&format!("cannot listen on {listen}: the port is taken"))
            && stderr.contains("--listen"),
        "{stderr}"
    );
}
