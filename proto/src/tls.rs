//! Optional TLS (rustls, through tonic's `tls-ring` feature): every process of a run gets the
//! same CA, and each its own certificate and key, which it serves with and presents as a
//! client. Mutual TLS is a server's option: given a client CA, it takes only callers whose
//! certificate that CA signed.

use std::path::{Path, PathBuf};

use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Why the TLS setting is unusable.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be read.
    #[error("cannot read {what} {}", path.display())]
    Read {
        /// Which file: certificate, private key or CA certificate.
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// The read error.
        #[source]
        source: std::io::Error,
    },
    /// Some but not all of the three files were given (or `--tls-client-ca` without them);
    /// holds the missing options.
    #[error("TLS needs --tls-cert, --tls-key and --tls-ca together; missing: {0}")]
    Incomplete(String),
}

/// PEM files of one process: its own certificate and key (for the service it serves, and its
/// identity where a service it calls asks for one), the CA that signed every certificate of
/// the run (to verify the services it calls) and, for mutual TLS, the CA its own service
/// requires its callers' certificates to be signed by.
#[derive(Clone, Debug)]
pub struct TlsFiles {
    /// This process's certificate (PEM).
    pub cert: PathBuf,
    /// This process's private key (PEM).
    pub key: PathBuf,
    /// The run's CA certificate (PEM).
    pub ca: PathBuf,
    /// The CA certificate (PEM) that must have signed every caller's certificate; `None`
    /// serves any caller that completes the handshake (the token still gates every call).
    pub client_ca: Option<PathBuf>,
    /// Name to verify servers' certificates against instead of the host dialled (useful when
    /// peers are dialled by IP address and the certificates name the run).
    pub domain: Option<String>,
}

/// The TLS flags every daemon takes, for `#[command(flatten)]` (the worker adds
/// `--tls-domain`). [`TlsFiles::flags`] hands them on to a spawned worker.
#[cfg(feature = "clap")]
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TlsArgs {
    /// PEM certificate of this process: the one its service serves with, and its identity
    /// where a service it calls asks for one (--tls-client-ca). TLS needs --tls-cert,
    /// --tls-key and --tls-ca.
    #[arg(long = flag::CERT, help_heading = "Security")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long = flag::KEY, help_heading = "Security")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate that signed every certificate of the run.
    #[arg(long = flag::CA, help_heading = "Security")]
    pub tls_ca: Option<PathBuf>,
    /// Mutual TLS: this process's service takes only callers whose certificate this PEM CA
    /// signed; others fail the handshake [default: any caller that completes TLS, the token
    /// still gating every call].
    #[arg(long = flag::CLIENT_CA, help_heading = "Security")]
    pub tls_client_ca: Option<PathBuf>,
}

#[cfg(feature = "clap")]
impl TlsArgs {
    /// The files given, checked as [`TlsFiles::from_options`] checks them.
    pub fn files(&self, domain: Option<String>) -> Result<Option<TlsFiles>, TlsError> {
        TlsFiles::from_options(
            self.tls_cert.clone(),
            self.tls_key.clone(),
            self.tls_ca.clone(),
            self.tls_client_ca.clone(),
            domain,
        )
    }
}

/// The TLS flags' names, one definition for the daemons' parsers and for the command lines
/// a coordinator gives the workers it starts.
pub mod flag {
    /// This process's certificate.
    pub const CERT: &str = "tls-cert";
    /// Its private key.
    pub const KEY: &str = "tls-key";
    /// The run's CA.
    pub const CA: &str = "tls-ca";
    /// Mutual TLS's client CA.
    pub const CLIENT_CA: &str = "tls-client-ca";
}

impl TlsFiles {
    /// The flags that give a process these files (not the domain, a client's own choice),
    /// as `(--flag, path)` pairs.
    pub fn flags(&self) -> Vec<(String, PathBuf)> {
        let given = [
            (flag::CERT, Some(&self.cert)),
            (flag::KEY, Some(&self.key)),
            (flag::CA, Some(&self.ca)),
            (flag::CLIENT_CA, self.client_ca.as_ref()),
        ];
        given
            .into_iter()
            .filter_map(|(name, path)| Some((format!("--{name}"), path?.clone())))
            .collect()
    }

    /// TLS when all three files are given, plain text when none is (nor `client_ca`); an
    /// error otherwise.
    pub fn from_options(
        cert: Option<PathBuf>,
        key: Option<PathBuf>,
        ca: Option<PathBuf>,
        client_ca: Option<PathBuf>,
        domain: Option<String>,
    ) -> Result<Option<Self>, TlsError> {
        match (cert, key, ca) {
            (None, None, None) if client_ca.is_none() => Ok(None),
            (Some(cert), Some(key), Some(ca)) => Ok(Some(TlsFiles {
                cert,
                key,
                ca,
                client_ca,
                domain,
            })),
            (cert, key, ca) => {
                let missing: Vec<String> = [
                    (cert.is_none(), flag::CERT),
                    (key.is_none(), flag::KEY),
                    (ca.is_none(), flag::CA),
                ]
                .into_iter()
                .filter(|(absent, _)| *absent)
                .map(|(_, name)| format!("--{name}"))
                .collect();
                Err(TlsError::Incomplete(missing.join(", ")))
            }
        }
    }

    /// The server side: this process's certificate and key, and the client CA when set;
    /// reads those files.
    pub fn server(&self) -> Result<ServerTlsConfig, TlsError> {
        let config = ServerTlsConfig::new().identity(self.identity()?);
        Ok(match &self.client_ca {
            Some(path) => {
                config.client_ca_root(Certificate::from_pem(read(path, "client CA certificate")?))
            }
            None => config,
        })
    }

    /// The client side: the run's CA, this process's identity for servers that ask for one,
    /// and the name to verify if [`domain`](Self::domain) is set; reads those files.
    pub fn client(&self) -> Result<ClientTlsConfig, TlsError> {
        let ca = Certificate::from_pem(read(&self.ca, "CA certificate")?);
        let config = ClientTlsConfig::new()
            .ca_certificate(ca)
            .identity(self.identity()?);
        Ok(match &self.domain {
            Some(domain) => config.domain_name(domain.clone()),
            None => config,
        })
    }

    /// This process's certificate and key, as a server serves them and a client presents them.
    fn identity(&self) -> Result<Identity, TlsError> {
        Ok(Identity::from_pem(
            read(&self.cert, "certificate")?,
            read(&self.key, "private key")?,
        ))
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
            TlsFiles::from_options(None, None, None, None, None)
                .unwrap()
                .is_none()
        );
        let partial = TlsFiles::from_options(Some("c.pem".into()), None, None, None, None);
        assert_eq!(
            partial.unwrap_err().to_string(),
            "TLS needs --tls-cert, --tls-key and --tls-ca together; missing: --tls-key, --tls-ca"
        );
        let client_ca_alone = TlsFiles::from_options(None, None, None, Some("ca.pem".into()), None);
        assert!(
            client_ca_alone
                .unwrap_err()
                .to_string()
                .ends_with("missing: --tls-cert, --tls-key, --tls-ca")
        );
        let missing = TlsFiles::from_options(
            Some("/nonexistent/c.pem".into()),
            Some("k.pem".into()),
            Some("ca.pem".into()),
            None,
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
