//! Who may speak for which rank: each worker's credential, issued at its registration and
//! checked on every later call, so that holding the run's shared token is not enough to act
//! as a rank (report its steps, end its epochs, stop the run in its name, upload weights).

use proto::credential::Credential;
use tonic::metadata::MetadataMap;

use crate::state::StateError;

/// The credentials issued so far; the index is the rank.
#[derive(Debug, Default)]
pub struct Credentials {
    issued: Vec<Credential>,
}

impl Credentials {
    /// A fresh credential for the next rank.
    pub fn issue(&mut self) -> Credential {
        let credential = Credential::generate();
        self.issued.push(credential.clone());
        credential
    }

    /// A fresh credential for `rank`, taken over by a worker that replaces a lost one: the
    /// lost one's is no longer valid.
    pub fn reissue(&mut self, rank: usize) -> Credential {
        let credential = Credential::generate();
        self.issued[rank] = credential.clone();
        credential
    }

    /// Refuses a call for `rank` whose `metadata` does not carry that rank's credential.
    pub fn check(&self, metadata: &MetadataMap, rank: usize) -> Result<(), StateError> {
        let named = Some(rank as u32);
        let given = Credential::of(metadata).ok_or(StateError::NoCredential(named))?;
        match self.issued.get(rank) {
            Some(credential) if credential.matches(given) => Ok(()),
            _ => Err(StateError::WrongCredential(named)),
        }
    }

    /// The rank whose credential a call that names no rank (a blob transfer) carries.
    pub fn holder(&self, metadata: &MetadataMap) -> Result<usize, StateError> {
        let given = Credential::of(metadata).ok_or(StateError::NoCredential(None))?;
        // Every credential is compared, so that the time taken does not tell whose matched.
        let matches: Vec<bool> = self.issued.iter().map(|c| c.matches(given)).collect();
        matches
            .iter()
            .position(|m| *m)
            .ok_or(StateError::WrongCredential(None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn carrying(credential: Option<&Credential>) -> MetadataMap {
        let mut metadata = MetadataMap::new();
        if let Some(credential) = credential {
            credential.attach_to(&mut metadata);
        }
        metadata
    }

    #[test]
    fn a_call_passes_only_with_the_credential_of_the_rank_it_names() {
        let mut credentials = Credentials::default();
        let (zero, one) = (credentials.issue(), credentials.issue());
        assert_eq!(credentials.check(&carrying(Some(&one)), 1), Ok(()));
        assert_eq!(
            credentials.check(&carrying(Some(&zero)), 1),
            Err(StateError::WrongCredential(Some(1)))
        );
        assert_eq!(
            credentials.check(&carrying(None), 1),
            Err(StateError::NoCredential(Some(1)))
        );
        assert_eq!(
            credentials.check(&carrying(Some(&one)), 2),
            Err(StateError::WrongCredential(Some(2)))
        );
        assert_eq!(credentials.holder(&carrying(Some(&one))), Ok(1));
        let stranger = Credential::generate();
        assert_eq!(
            credentials.holder(&carrying(Some(&stranger))),
            Err(StateError::WrongCredential(None))
        );
        assert_eq!(
            credentials.holder(&carrying(None)),
            Err(StateError::NoCredential(None))
        );
    }
}
