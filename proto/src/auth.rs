//! The run's shared secret: loaded from a file or the `MONODIST_TOKEN` environment variable,
//! attached to every call by clients and checked on every call by servers.

use std::fmt;
use std::path::Path;

use rand::Rng;
use tonic::metadata::{Ascii, MetadataMap, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The metadata entry carrying the token.
const AUTHORIZATION: &str = "authorization";

/// Environment variable holding the token when no token file is given.
pub const TOKEN_ENV: &str = "MONODIST_TOKEN";

/// Why no token could be loaded or parsed.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The token file cannot be read.
    #[error("cannot read the token file {path}")]
    Read {
        /// The file, as displayed.
        path: String,
        /// The read error.
        #[source]
        source: std::io::Error,
    },
    /// The token is empty once surrounding whitespace is trimmed; holds where it came from.
    #[error("the token {0} is empty")]
    Empty(String),
    /// The token holds a character other than visible ASCII, so it cannot travel as metadata; holds
    /// where it came from.
    #[error("the token {0} holds characters other than visible ASCII")]
    NotAscii(String),
    /// Neither a token file nor `$MONODIST_TOKEN` was given.
    #[error("no token: pass --token-file FILE or set {TOKEN_ENV}")]
    Missing,
}

/// A shared secret. Its `Debug` output never shows the secret.
#[derive(Clone)]
pub struct Token {
    header: MetadataValue<Ascii>,
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(..)")
    }
}

impl Token {
    /// Parses a token; surrounding whitespace (a file's final newline) is ignored.
    pub fn new(secret: &str, origin: &str) -> Result<Self, AuthError> {
        let secret = secret.trim();
        if secret.is_empty() {
            return Err(AuthError::Empty(origin.to_string()));
        }
        if !secret.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(AuthError::NotAscii(origin.to_string()));
        }
        let header = format!("Bearer {secret}")
            .parse()
            .map_err(|_| AuthError::NotAscii(origin.to_string()))?;
        Ok(Token { header })
    }

    /// The token in `file` if given, else the one in `$MONODIST_TOKEN`.
    pub fn load(file: Option<&Path>) -> Result<Self, AuthError> {
        match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| AuthError::Read {
                    path: path.display().to_string(),
                    source,
                })?;
                Token::new(&text, &format!("in {}", path.display()))
            }
            None => match std::env::var(TOKEN_ENV) {
                Ok(text) => Token::new(&text, &format!("in ${TOKEN_ENV}")),
                Err(_) => Err(AuthError::Missing),
            },
        }
    }

    /// A fresh random token (128 bits, hex) for runs whose processes are all started here.
    pub fn generate() -> Self {
        let bits: u128 = rand::rng().random();
        Token::new(&format!("{bits:032x}"), "generated").expect("hex is visible ASCII")
    }

    /// The secret itself, to hand to processes this one starts.
    pub fn secret(&self) -> &str {
        let header = self.header.to_str().expect("built from ASCII");
        header
            .strip_prefix("Bearer ")
            .expect("built with the prefix")
    }

    /// Adds the token to the metadata of one call (what [`Token::attach`] does to every call).
    pub fn attach_to(&self, metadata: &mut MetadataMap) {
        metadata.insert(AUTHORIZATION, self.header.clone());
    }

    /// The client side: adds the token to every call.
    pub fn attach(&self) -> AttachToken {
        AttachToken(self.clone())
    }

    /// The server side: refuses every call without this token.
    pub fn check(&self) -> CheckToken {
        CheckToken(self.header.clone())
    }
}

/// Adds `authorization: Bearer <token>` to every outgoing call.
#[derive(Clone)]
pub struct AttachToken(Token);

impl Interceptor for AttachToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        self.0.attach_to(request.metadata_mut());
        Ok(request)
    }
}

/// Refuses incoming calls whose `authorization` entry is not this token.
#[derive(Clone)]
pub struct CheckToken(MetadataValue<Ascii>);

impl Interceptor for CheckToken {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        match request.metadata().get(AUTHORIZATION) {
            Some(given) if constant_time_eq(given.as_bytes(), self.0.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated(
                "wrong token: every process of a run must use the same --token-file or $MONODIST_TOKEN",
            )),
            None => Err(Status::unauthenticated(
                "no token: pass --token-file FILE or set $MONODIST_TOKEN",
            )),
        }
    }
}

/// Compares without an early exit, so the time taken does not reveal the matching prefix.
pub(crate) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call_with(header: Option<&str>) -> Result<Request<()>, Status> {
        let mut request = Request::new(());
        if let Some(h) = header {
            request
                .metadata_mut()
                .insert("authorization", h.parse().unwrap());
        }
        Token::new("s3cret", "test").unwrap().check().call(request)
    }

    #[test]
    fn only_the_same_token_passes() {
        let attached = Token::new("s3cret\n", "test")
            .unwrap()
            .attach()
            .call(Request::new(()))
            .unwrap();
        let header = attached.metadata().get("authorization").unwrap();
        assert_eq!(header.to_str().unwrap(), "Bearer s3cret");
        assert!(call_with(Some("Bearer s3cret")).is_ok());
        let wrong = call_with(Some("Bearer s3cres")).unwrap_err();
        assert_eq!(wrong.code(), tonic::Code::Unauthenticated);
        assert!(wrong.message().contains("wrong token"));
        assert!(call_with(None).unwrap_err().message().contains("no token"));
    }

    #[test]
    fn tokens_are_validated() {
        assert!(matches!(Token::new(" \n", "x"), Err(AuthError::Empty(_))));
        assert!(matches!(
            Token::new("a b", "x"),
            Err(AuthError::NotAscii(_))
        ));
        let generated = Token::generate();
        assert_eq!(generated.secret().len(), 32);
        assert_ne!(generated.secret(), Token::generate().secret());
        assert_eq!(format!("{generated:?}"), "Token(..)");
    }
}
