//! Mutual TLS end to end: a run whose coordinator and workers take only callers with a
//! certificate the run's CA signed trains, each worker presenting its certificate to the
//! coordinator and to its ring successor. (Callers without one are refused in the
//! handshake: `proto`'s transport tests.)

use std::path::{Path, PathBuf};

use integration::*;

/// A CA, and a certificate for 127.0.0.1 it signed, as PEM files in `dir`: `[cert, key, ca]`.
fn certificates(dir: &Path) -> [PathBuf; 3] {
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let key = rcgen::KeyPair::generate().unwrap();
    let params = rcgen::CertificateParams::new(vec!["127.0.0.1".to_string()]).unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let files = [dir.join("run.pem"), dir.join("run.key"), dir.join("ca.pem")];
    for (path, pem) in files
        .iter()
        .zip([cert.pem(), key.serialize_pem(), ca.pem()])
    {
        std::fs::write(path, pem).unwrap();
    }
    files
}

#[test]
fn a_run_with_mutual_tls_trains() {
    let _one_at_a_time = serial();
    let out = scratch();
    let [cert, key, ca] = certificates(out.path());
    let path = |p: &PathBuf| p.to_str().unwrap().to_string();
    let (cert, key, ca) = (path(&cert), path(&key), path(&ca));
    let tls = [
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-ca",
        &ca,
        "--tls-client-ca",
        &ca,
    ];
    let run = out.path().join("run");
    let flags = ["--workers", "2", "--batch-size", "1", "--epochs", "1"];
    let output = train(&run, &[&flags[..], &tls[..]].concat());
    let log = String::from_utf8_lossy(&output.stderr);
    assert!(log.contains("serving on https://"), "{log}");
    assert_eq!(step_lines(&run).len(), 2 * 2, "2 workers x 2 steps");
    assert!(checkpoint(&run, 0).join("weights.safetensors").is_file());
}
