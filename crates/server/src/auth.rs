//! Bearer-token authentication with roles, checked for every call before it reaches a service.
//!
//! A call sends `authorization: Bearer <token>` metadata. The service knows tokens only by their
//! SHA-256 digests, read from a tokens file (one `NAME ROLE DIGEST` line per token, see
//! [`Tokens::parse`]), so the file gives nobody a token. Each method needs a role
//! ([`access`]): `read` for `Get*`, `List*` and `Watch*`, `write` for uploads, jobs and
//! evaluations and for deleting or cancelling one's own work, `admin` for everyone's; each role
//! includes the ones before it. Health is open, reflection open unless protected. A call
//! without a known token is `UNAUTHENTICATED`, one whose role is too low `PERMISSION_DENIED`,
//! both saying which role the method needs. The principal of an admitted call travels to the
//! handler in the request's extensions ([`caller`]), which records it on what the call creates.
//!
//! Without tokens the layer lets every call through and nothing records a principal.

use std::{
    fmt,
    path::{Path, PathBuf},
    sync::Arc,
    task::{Context, Poll},
};

use futures::future::{Either, Ready};
use sha2::{Digest, Sha256};
use tonic::{codegen::http, Request, Status};

/// What a principal may do; each role includes the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    /// `Get*`, `List*`, `Watch*`.
    Read,
    /// Uploads, training jobs, evaluations; deleting and cancelling one's own work.
    Write,
    /// Deleting and cancelling anyone's work.
    Admin,
}

impl Role {
    /// The name used in the tokens file and in messages.
    pub fn name(self) -> &'static str {
        match self {
            Role::Read => "read",
            Role::Write => "write",
            Role::Admin => "admin",
        }
    }

    /// The role of a name in the tokens file.
    pub fn from_name(name: &str) -> Option<Role> {
        [Role::Read, Role::Write, Role::Admin].into_iter().find(|r| r.name() == name)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Who made a call: the name of its token's entry and that token's role.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// The name in the tokens file; recorded as `created_by`.
    pub name: String,
    /// What the token may do.
    pub role: Role,
}

impl Principal {
    /// Whose work alone this principal may delete or cancel: its own, unless it is an admin.
    pub(crate) fn only_own(&self) -> Option<&str> {
        (self.role < Role::Admin).then_some(self.name.as_str())
    }
}

/// The principal of an admitted call; `None` when the service runs without authentication.
pub(crate) fn caller<T>(request: &Request<T>) -> Option<Principal> {
    request.extensions().get::<Principal>().cloned()
}

/// Whose work alone the caller of `request` may delete or cancel (`None`: anyone's).
pub(crate) fn only_own<T>(request: &Request<T>) -> Option<String> {
    request.extensions().get::<Principal>().and_then(|p| p.only_own().map(str::to_string))
}

/// Why a tokens file cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TokensError {
    /// The file could not be read.
    #[error("reading tokens file {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A line is not `NAME ROLE DIGEST`.
    #[error("tokens file {origin}, line {line}: {message}")]
    Line {
        /// Where the text came from.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// The file names no token: authentication would refuse every call.
    #[error("tokens file {origin} has no tokens")]
    Empty {
        /// Where the text came from.
        origin: String,
    },
}

/// The tokens the service accepts, each as the SHA-256 digest of the token and its principal.
#[derive(Clone)]
pub struct Tokens {
    entries: Vec<([u8; 32], Principal)>,
}

impl fmt::Debug for Tokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<String> = self.entries.iter().map(|(_, p)| format!("{}:{}", p.name, p.role)).collect();
        f.debug_struct("Tokens").field("principals", &names).finish()
    }
}

/// The SHA-256 digest of `token`, as the tokens file spells it (64 lowercase hex digits).
pub fn token_digest(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// A new random token: 32 bytes from the operating system's generator, as 64 hex digits.
pub fn generate_token() -> String {
    hex::encode(rand::random::<[u8; 32]>())
}

fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || "._@-".contains(c))
}

impl Tokens {
    /// Parses a tokens file: one `NAME ROLE DIGEST` line per token, separated by whitespace, where
    /// NAME is the principal (letters, digits, `.`, `_`, `@`, `-`), ROLE is `read`, `write` or
    /// `admin` and DIGEST the token's SHA-256 in hex ([`token_digest`]); `#` starts a comment.
    /// One principal may have several tokens (to rotate them); a digest may appear only once.
    pub fn parse(text: &str, origin: &str) -> Result<Tokens, TokensError> {
        let mut entries: Vec<([u8; 32], Principal)> = Vec::new();
        for (index, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or_default().trim();
            if line.is_empty() {
                continue;
            }
            let fail = |message: String| TokensError::Line { origin: origin.to_string(), line: index + 1, message };
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [name, role, digest] = fields[..] else {
                return Err(fail(format!("expected NAME ROLE SHA256-DIGEST, found {} fields", fields.len())));
            };
            if !valid_name(name) {
                return Err(fail(format!("principal {name:?} may hold only letters, digits, '.', '_', '@', '-'")));
            }
            let role =
                Role::from_name(role).ok_or_else(|| fail(format!("role {role:?} is not one of read, write, admin")))?;
            let mut bytes = [0u8; 32];
            hex::decode_to_slice(digest, &mut bytes).map_err(|_| {
                fail("the digest must be 64 hex digits, the SHA-256 of the token (bridge-ope token prints it)".into())
            })?;
            if let Some((_, other)) = entries.iter().find(|(d, _)| *d == bytes) {
                return Err(fail(format!("the same token digest is already given to {:?}", other.name)));
            }
            entries.push((bytes, Principal { name: name.to_string(), role }));
        }
        if entries.is_empty() {
            return Err(TokensError::Empty { origin: origin.to_string() });
        }
        Ok(Tokens { entries })
    }

    /// Reads and parses a tokens file ([`Tokens::parse`]).
    pub fn load(path: &Path) -> Result<Tokens, TokensError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| TokensError::Read { path: path.to_path_buf(), source })?;
        Tokens::parse(&text, &path.display().to_string())
    }

    /// The principal of `token`, if it is known. Every entry is compared, in constant time, so
    /// the time taken says nothing about which digest (or how much of one) matched.
    pub fn authenticate(&self, token: &str) -> Option<&Principal> {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found = None;
        for (known, principal) in &self.entries {
            if constant_time_eq::constant_time_eq_32(known, &digest) {
                found = Some(principal);
            }
        }
        found
    }
}

/// What a method needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Anyone, without a token.
    Open,
    /// A token with at least this role.
    Needs(Role),
}

/// The role each method of the API needs. A method missing here needs admin, so that a new RPC
/// is closed until it is classified (a test checks that every method of the API is listed).
pub const METHOD_ROLES: &[(&str, Role)] = &[
    ("/ope.v1.DatasetService/UploadDataset", Role::Write),
    ("/ope.v1.DatasetService/GetDataset", Role::Read),
    ("/ope.v1.DatasetService/ListDatasets", Role::Read),
    // Deleting someone else's dataset further needs admin; the handler checks ownership.
    ("/ope.v1.DatasetService/DeleteDataset", Role::Write),
    ("/ope.v1.TrainingService/CreateTrainingJob", Role::Write),
    ("/ope.v1.TrainingService/GetJob", Role::Read),
    ("/ope.v1.TrainingService/ListJobs", Role::Read),
    ("/ope.v1.TrainingService/WatchJob", Role::Read),
    ("/ope.v1.TrainingService/CancelJob", Role::Write),
    ("/ope.v1.TrainingService/GetModel", Role::Read),
    ("/ope.v1.TrainingService/ListModels", Role::Read),
    ("/ope.v1.EvaluationService/EvaluatePolicy", Role::Write),
    ("/ope.v1.EvaluationService/EvaluateRemotePolicy", Role::Write),
    ("/ope.v1.EvaluationService/EvaluatePolicySet", Role::Write),
    ("/ope.v1.EvaluationService/GetEvaluation", Role::Read),
    ("/ope.v1.EvaluationService/ListEvaluations", Role::Read),
    ("/ope.v1.EvaluationService/WatchEvaluation", Role::Read),
    ("/ope.v1.EvaluationService/CancelEvaluation", Role::Write),
];

/// What a call to `path` (`/package.Service/Method`) needs.
pub fn access(path: &str, protect_reflection: bool) -> Access {
    if path.starts_with("/grpc.health.v1.Health/") {
        return Access::Open;
    }
    if path.starts_with("/grpc.reflection.v1.ServerReflection/")
        || path.starts_with("/grpc.reflection.v1alpha.ServerReflection/")
    {
        return if protect_reflection { Access::Needs(Role::Read) } else { Access::Open };
    }
    match METHOD_ROLES.iter().find(|(method, _)| *method == path) {
        Some(&(_, role)) => Access::Needs(role),
        None => Access::Needs(Role::Admin),
    }
}

/// Who may call: the tokens, and whether reflection needs one too.
#[derive(Debug, Clone)]
pub struct Authentication {
    /// The accepted tokens.
    pub tokens: Tokens,
    /// Whether reflection needs the read role (otherwise it is open, like health).
    pub protect_reflection: bool,
}

impl Authentication {
    /// The principal a call to `path` with `headers` runs as, `None` for an open method, or the
    /// status that refuses it.
    fn admit(&self, path: &str, headers: &http::HeaderMap) -> Result<Option<Principal>, Status> {
        let needed = match access(path, self.protect_reflection) {
            Access::Open => return Ok(None),
            Access::Needs(role) => role,
        };
        let token = bearer_token(headers).map_err(|why| {
            Status::unauthenticated(format!(
                "{why}: send metadata `authorization: Bearer <token>`; {path} needs the {needed} role"
            ))
        })?;
        let principal = self.tokens.authenticate(token).ok_or_else(|| {
            Status::unauthenticated(format!("the bearer token is not known; {path} needs the {needed} role"))
        })?;
        if principal.role < needed {
            return Err(Status::permission_denied(format!(
                "principal {:?} has the {} role; {path} needs the {needed} role",
                principal.name, principal.role
            )));
        }
        Ok(Some(principal.clone()))
    }
}

/// The token of an `authorization: Bearer <token>` header, or why there is none.
fn bearer_token(headers: &http::HeaderMap) -> Result<&str, &'static str> {
    let value = headers.get(http::header::AUTHORIZATION).ok_or("no authorization metadata")?;
    let value = value.to_str().map_err(|_| "the authorization metadata is not text")?;
    let (scheme, token) = value.split_once(' ').ok_or("the authorization metadata is not `Bearer <token>`")?;
    if !scheme.eq_ignore_ascii_case("bearer") || token.trim().is_empty() {
        return Err("the authorization metadata is not `Bearer <token>`");
    }
    Ok(token.trim())
}

/// The tower layer that admits calls: with [`Authentication`] it checks every call, without it
/// lets every call through.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    authentication: Option<Arc<Authentication>>,
}

impl AuthLayer {
    /// A layer that checks calls against `authentication`, or none.
    pub fn new(authentication: Option<Authentication>) -> Self {
        AuthLayer { authentication: authentication.map(Arc::new) }
    }
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = Authenticated<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Authenticated { inner, authentication: self.authentication.clone() }
    }
}

/// A service behind [`AuthLayer`].
#[derive(Debug, Clone)]
pub struct Authenticated<S> {
    inner: S,
    authentication: Option<Arc<Authentication>>,
}

impl<S, B, R> tonic::codegen::Service<http::Request<B>> for Authenticated<S>
where
    S: tonic::codegen::Service<http::Request<B>, Response = http::Response<R>>,
    R: Default,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Either<S::Future, Ready<Result<S::Response, S::Error>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        let Some(authentication) = &self.authentication else {
            return Either::Left(self.inner.call(request));
        };
        match authentication.admit(request.uri().path(), request.headers()) {
            Ok(principal) => {
                if let Some(principal) = principal {
                    request.extensions_mut().insert(principal);
                }
                Either::Left(self.inner.call(request))
            }
            Err(status) => {
                tracing::debug!(path = request.uri().path(), code = ?status.code(), "call refused");
                Either::Right(futures::future::ready(Ok(status.into_http())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use prost::Message;
    use tonic::Code;

    use super::*;

    fn tokens() -> Tokens {
        let text = format!(
            "# principals of the tests\n\n{} read {}\nbob write {}   # a comment\nroot admin {}\n",
            "ann",
            token_digest("ann-token"),
            token_digest("bob-token"),
            token_digest("root-token")
        );
        Tokens::parse(&text, "test").unwrap()
    }

    fn headers(authorization: Option<&str>) -> http::HeaderMap {
        let mut map = http::HeaderMap::new();
        if let Some(value) = authorization {
            map.insert(http::header::AUTHORIZATION, value.parse().unwrap());
        }
        map
    }

    #[test]
    fn tokens_authenticate_by_digest_only() {
        let tokens = tokens();
        assert_eq!(tokens.authenticate("bob-token"), Some(&Principal { name: "bob".into(), role: Role::Write }));
        assert_eq!(tokens.authenticate("root-token").map(|p| p.role), Some(Role::Admin));
        assert_eq!(tokens.authenticate("bob-token "), None);
        assert_eq!(tokens.authenticate(&token_digest("bob-token")), None, "the digest itself is no token");
        assert!(!format!("{tokens:?}").contains(&token_digest("bob-token")));
        assert_eq!(token_digest("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
        let (a, b) = (generate_token(), generate_token());
        assert!(a != b && a.len() == 64 && a.chars().all(|c| c.is_ascii_hexdigit()));
    }

    #[test]
    fn a_bad_tokens_file_says_which_line_and_why() {
        let digest = token_digest("t");
        for (text, line, needle) in [
            (format!("ann read {digest}\nbob write"), 2, "found 2 fields"),
            (format!("ann reader {digest}"), 1, "not one of read, write, admin"),
            ("ann read 1234".to_string(), 1, "64 hex digits"),
            (format!("an n read {digest}"), 1, "found 4 fields"),
            (format!("a/b read {digest}"), 1, "may hold only"),
            (format!("ann read {digest}\n\nbob admin {digest}"), 3, "already given to \"ann\""),
        ] {
            match Tokens::parse(&text, "f.tokens") {
                Err(TokensError::Line { line: l, message, .. }) => {
                    assert_eq!(l, line, "{text}: {message}");
                    assert!(message.contains(needle), "{text}: {message}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        assert!(matches!(Tokens::parse("# nobody\n", "f"), Err(TokensError::Empty { .. })));
        let missing = Tokens::load(Path::new("/no/such/tokens")).unwrap_err();
        assert!(missing.to_string().contains("/no/such/tokens"), "{missing}");
    }

    /// Every method of the API, from the descriptors the server registers for reflection.
    fn api_methods() -> Vec<String> {
        let set = prost_types::FileDescriptorSet::decode(ope_proto::FILE_DESCRIPTOR_SET).unwrap();
        let mut methods = Vec::new();
        for file in set.file.iter().filter(|f| f.package() == "ope.v1") {
            for service in &file.service {
                for method in &service.method {
                    methods.push(format!("/ope.v1.{}/{}", service.name(), method.name()));
                }
            }
        }
        methods
    }

    #[test]
    fn every_method_of_the_api_has_a_role_and_reads_only_read() {
        let methods = api_methods();
        assert_eq!(methods.len(), METHOD_ROLES.len(), "classify every RPC in METHOD_ROLES: {methods:?}");
        for method in &methods {
            let role = METHOD_ROLES.iter().find(|(m, _)| m == method).map(|&(_, r)| r);
            let name = method.rsplit('/').next().unwrap();
            let reads = ["Get", "List", "Watch"].iter().any(|p| name.starts_with(p));
            assert_eq!(role, Some(if reads { Role::Read } else { Role::Write }), "{method}");
        }
    }

    #[test]
    fn health_is_open_reflection_as_configured_and_unknown_methods_need_admin() {
        assert_eq!(access("/grpc.health.v1.Health/Check", true), Access::Open);
        let reflection = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo";
        assert_eq!(access(reflection, false), Access::Open);
        assert_eq!(access(reflection, true), Access::Needs(Role::Read));
        assert_eq!(
            access("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", true),
            Access::Needs(Role::Read)
        );
        assert_eq!(access("/ope.v1.DatasetService/Nothing", false), Access::Needs(Role::Admin));
        assert_eq!(access("/ope.v1.DatasetService/GetDataset/", false), Access::Needs(Role::Admin));
    }

    #[test]
    fn admission_codes_and_messages() {
        let auth = Authentication { tokens: tokens(), protect_reflection: false };
        let delete = "/ope.v1.DatasetService/DeleteDataset";
        let refused = |authorization: Option<&str>| auth.admit(delete, &headers(authorization)).unwrap_err();
        for (authorization, code, needle) in [
            (None, Code::Unauthenticated, "no authorization metadata"),
            (Some("Basic Ym9iOng="), Code::Unauthenticated, "not `Bearer <token>`"),
            (Some("Bearer"), Code::Unauthenticated, "not `Bearer <token>`"),
            (Some("Bearer nope"), Code::Unauthenticated, "not known"),
            (Some("Bearer ann-token"), Code::PermissionDenied, "principal \"ann\" has the read role"),
        ] {
            let status = refused(authorization);
            assert_eq!(status.code(), code, "{authorization:?}: {}", status.message());
            assert!(status.message().contains(needle), "{}", status.message());
            assert!(status.message().contains("DeleteDataset needs the write role"), "{}", status.message());
        }
        let bob = auth.admit(delete, &headers(Some("bearer bob-token"))).unwrap();
        assert_eq!(bob.as_ref().and_then(Principal::only_own), Some("bob"));
        let root = auth.admit(delete, &headers(Some("Bearer root-token"))).unwrap().unwrap();
        assert_eq!(root.only_own(), None, "an admin may change anyone's work");
        assert_eq!(auth.admit("/grpc.health.v1.Health/Check", &headers(None)).unwrap(), None);
    }
}
