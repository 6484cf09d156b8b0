//! Optional TLS (rustls, through tonic's `tls-ring` feature): every process of a run gets the
//! same CA, and each server its own certificate and key.

use std::path::{Path, PathBuf};

use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Why the TLS setting is unusable.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be read.
    #[error("cannot read {what} {}: {source}", path.display())]
    Read {
        /// Which file: certificate, private key or CA certificate.
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// The read error.
        #[source]
        source: std::io::Error,
    },
    /// Some but not all of the three files were given; holds the missing options.
    #[error("TLS needs --tls-cert, --tls-key and --tls-ca together; missing: {0}")]
    Incomplete(String),
}

/// PEM files of one process: its own certificate and key (for the service it serves) and the
/// CA that signed every certificate of the run (to verify the services it calls).
#[derive(Clone, Debug)]
pub struct TlsFiles {
    /// This process's certificate (PEM).
    pub cert: PathBuf,
    /// This process's private key (PEM).
    pub key: PathBuf,
    /// The run's CA certificate (PEM).
    pub ca: PathBuf,
    /// Name to verify servers' certificates against instead of the host dialled (useful when
    /// peers are dialled by IP address and the certificates name the run).
    pub domain: Option<String>,
}

impl TlsFiles {
    /// TLS when all three files are given, plain text when none is; an error otherwise.
    pub fn from_options(
        cert: Option<PathBuf>,
        key: Option<PathBuf>,
        ca: Option<PathBuf>,
        domain: Option<String>,
    ) -> Result<Option<Self>, TlsError> {
        match (cert, key, ca) {
            (None, None, None) => Ok(None),
            (Some(cert), Some(key), Some(ca)) => Ok(Some(TlsFiles {
                cert,
                key,
                ca,
                domain,
            })),
            (cert, key, ca) => {
                let missing: Vec<&str> = [
                    (cert.is_none(), "--tls-cert"),
                    (key.is_none(), "--tls-key"),
                    (ca.is_none(), "--tls-ca"),
                ]
                .into_iter()
                .filter_map(|(absent, name)| absent.then_some(name))
                .collect();
                Err(TlsError::Incomplete(missing.join(", ")))
            }
        }
    }

    /// The server side: this process's certificate and key; reads both files.
    pub fn server(&self) -> Result<ServerTlsConfig, TlsError> {
        let identity = Identity::from_pem(
            read(&self.cert, "certificate")?,
            read(&self.key, "private key")?,
        );
        Ok(ServerTlsConfig::new().identity(identity))
    }

    /// The client side: the run's CA, and the name to verify if [`domain`](Self::domain) is set;
    /// reads the CA file.
    pub fn client(&self) -> Result<ClientTlsConfig, TlsError> {
        let ca = Certificate::from_pem(read(&self.ca, "CA certificate")?);
        let config = ClientTlsConfig::new().ca_certificate(ca);
        Ok(match &self.domain {
            Some(domain) => config.domain_name(domain.clone()),
            None => config,
        })
    }
}

/// The URL scheme for dialling a service with or without TLS.
pub fn scheme(tls: Option<&TlsFiles>) -> &'static str {
    if tls.is_some() { "https" } else { "http" }
}

fn read(path: &Path, what: &'static str) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_or_none() {
        assert!(
            TlsFiles::from_options(None, None, None, None)
                .unwrap()
                .is_none()
        );
        let partial = TlsFiles::from_options(Some("c.pem".into()), None, None, None);
        assert_eq!(
            partial.unwrap_err().to_string(),
            "TLS needs --tls-cert, --tls-key and --tls-ca together; missing: --tls-key, --tls-ca"
        );
        let missing = TlsFiles::from_options(
            Some("/nonexistent/c.pem".into()),
            Some("k.pem".into()),
            Some("ca.pem".into()),
            None,
        )
        .unwrap()
        .unwrap();
        assert!(
            missing
                .server()
                .unwrap_err()
                .to_string()
                .contains("/nonexistent/c.pem")
        );
    }
}
