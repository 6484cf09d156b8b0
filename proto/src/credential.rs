//! Per-rank credentials: the coordinator issues each worker a random secret at registration,
//! and every later call that worker makes carries it, so that a process holding only the
//! run's shared token cannot speak for a rank.

use std::fmt;

use rand::RngCore;
use tonic::metadata::{Ascii, MetadataMap, MetadataValue};

/// The metadata entry carrying the credential.
pub const CREDENTIAL_HEADER: &str = "x-monodist-credential";

/// Random bytes in a credential: as many as a SHA-256, beyond guessing.
const CREDENTIAL_BYTES: usize = 32;

/// A credential received in a `RegisterReply` is not one the coordinator issues.
#[derive(Debug, thiserror::Error)]
#[error(
    "the coordinator sent no valid credential ({CREDENTIAL_BYTES} bytes as hex): does it run the same monodist release?"
)]
pub struct MalformedCredential;

/// One rank's secret, 64 hex digits. Its `Debug` output never shows the secret.
#[derive(Clone, PartialEq, Eq)]
pub struct Credential(MetadataValue<Ascii>);

impl fmt::Debug for Credential {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Credential(..)")
    }
}

impl Credential {
    /// A fresh credential from the operating system's random source.
    pub fn generate() -> Self {
        let mut bytes = [0u8; CREDENTIAL_BYTES];
        rand::rng().fill_bytes(&mut bytes);
        let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        Credential(hex.parse().expect("hex is visible ASCII"))
    }

    /// The credential as a `RegisterReply` carries it.
    pub fn parse(text: &str) -> Result<Self, MalformedCredential> {
        let well_formed =
            text.len() == 2 * CREDENTIAL_BYTES && text.bytes().all(|b| b.is_ascii_hexdigit());
        if !well_formed {
            return Err(MalformedCredential);
        }
        Ok(Credential(text.parse().map_err(|_| MalformedCredential)?))
    }

    /// The secret, for the `RegisterReply` that hands it out.
    pub fn secret(&self) -> &str {
        self.0.to_str().expect("built from hex")
    }

    /// Adds the credential to the metadata of one call.
    pub fn attach_to(&self, metadata: &mut MetadataMap) {
        metadata.insert(CREDENTIAL_HEADER, self.0.clone());
    }

    /// Whether `given` (a call's credential entry) is this credential, compared without an
    /// early exit so that the time taken does not reveal a matching prefix.
    pub fn matches(&self, given: &MetadataValue<Ascii>) -> bool {
        crate::auth::constant_time_eq(given.as_bytes(), self.0.as_bytes())
    }

    /// The credential entry of a call, if it has one.
    pub fn of(metadata: &MetadataMap) -> Option<&MetadataValue<Ascii>> {
        metadata.get(CREDENTIAL_HEADER)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credentials_are_random_hex_and_match_only_themselves() {
        let (a, b) = (Credential::generate(), Credential::generate());
        assert_ne!(a, b);
        assert_eq!(a.secret().len(), 64);
        assert_eq!(Credential::parse(a.secret()).unwrap(), a);
        let mut metadata = MetadataMap::new();
        assert!(Credential::of(&metadata).is_none());
        a.attach_to(&mut metadata);
        let given = Credential::of(&metadata).unwrap();
        assert!(a.matches(given));
        assert!(!b.matches(given));
        assert_eq!(format!("{a:?}"), "Credential(..)");
        for bad in ["", "abc", &"g".repeat(64), &"a".repeat(65)] {
            assert!(Credential::parse(bad).is_err(), "{bad}");
        }
    }
}
