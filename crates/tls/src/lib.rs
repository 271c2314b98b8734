//! Transport security of bridge-ope: PEM files read and checked into rustls settings, for the
//! server ([`server_config`]: its certificate and key, and optionally the CA whose client
//! certificates it requires, which is mutual TLS) and for clients ([`client_config`]: the CA to
//! trust, optionally a client certificate and a server-name override).
//!
//! The server's certificate follows its files: when the certificate or key file changes (a
//! renewal), the next handshake after at most [`RELOAD_CHECK_INTERVAL`] presents the new pair,
//! without a restart and without dropping open connections. A pair that does not load (half
//! written, or a key that does not match) is logged and the last good one kept.
//!
//! tonic only checks PEM files when the first connection is made, and then says little; here
//! every file is read and parsed up front, and an error names the file, what it was meant to
//! hold and what is wrong with it (missing, unreadable, not PEM, not a certificate, a key that
//! does not belong to its certificate).
//!
//! ```no_run
//! # fn run() -> Result<(), ope_tls::TlsError> {
//! use ope_tls::{IdentityFiles, ServerTlsFiles};
//! let files = ServerTlsFiles {
//!     identity: IdentityFiles { cert: "server.pem".into(), key: "server.key".into() },
//!     client_ca: None,
//! };
//! let config = ope_tls::server_config(&files)?;
//! # let _ = config; Ok(()) }
//! ```
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use rustls::ServerConfig;
use rustls::{
    pki_types::{pem::PemObject, CertificateDer, PrivateKeyDer},
    server::{ClientHello, ResolvesServerCert, WebPkiClientVerifier},
    sign::CertifiedKey,
    RootCertStore,
};
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

/// The server settings [`server_config`] makes (rustls's), for the server to run its acceptor with.
pub use rustls::ServerConfig as ServerTlsConfig;

/// How often, at most, a handshake looks at the server's certificate and key files for a change.
pub const RELOAD_CHECK_INTERVAL: Duration = Duration::from_secs(1);

/// A certificate chain (leaf first) and its private key, both PEM files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdentityFiles {
    /// The certificate chain.
    pub cert: PathBuf,
    /// The private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

/// The server's TLS files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTlsFiles {
    /// The server's certificate and key.
    pub identity: IdentityFiles,
    /// With a CA, every client must present a certificate that this CA issued (mutual TLS).
    pub client_ca: Option<PathBuf>,
}

/// A client's TLS settings.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTlsFiles {
    /// The CA certificates to trust; `None`: the system's trusted roots.
    pub ca: Option<PathBuf>,
    /// The client's certificate and key, for a server that requires them.
    pub identity: Option<IdentityFiles>,
    /// The name to check the server's certificate against, instead of the URL's host.
    pub domain: Option<String>,
}

/// Why the TLS files cannot be used; each names the file and what it should hold.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TlsError {
    /// The file is missing or cannot be read.
    #[error("reading the {what} {}: {source}", path.display())]
    Read {
        /// What the file should hold ("server certificate", "client CA" …).
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file holds no PEM block of the expected kind, or a broken one.
    #[error("the {what} {} is not PEM ({expected} expected): {reason}", path.display())]
    NotPem {
        /// What the file should hold.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The PEM blocks that would do.
        expected: &'static str,
        /// What the parser found instead.
        reason: String,
    },
    /// The PEM block does not hold a certificate or key that TLS can use.
    #[error("the {what} {} cannot be used: {reason}", path.display())]
    Unusable {
        /// What the file should hold.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why not.
        reason: String,
    },
    /// The private key is not the key of the certificate.
    #[error("the private key {} does not belong to the certificate {} (their public keys differ)", key.display(), cert.display())]
    KeyMismatch {
        /// The key file.
        key: PathBuf,
        /// The certificate file.
        cert: PathBuf,
    },
}

const CERTIFICATE_BLOCK: &str = "-----BEGIN CERTIFICATE-----";
const KEY_BLOCK: &str = "-----BEGIN PRIVATE KEY----- (or RSA PRIVATE KEY, EC PRIVATE KEY)";

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read { what, path: path.to_path_buf(), source })
}

/// Reads a PEM file of one or more certificates.
fn certificates(what: &'static str, path: &Path) -> Result<(Vec<u8>, Vec<CertificateDer<'static>>), TlsError> {
    let pem = read(what, path)?;
    let not_pem =
        |reason: String| TlsError::NotPem { what, path: path.to_path_buf(), expected: CERTIFICATE_BLOCK, reason };
    let certs =
        CertificateDer::pem_slice_iter(&pem).collect::<Result<Vec<_>, _>>().map_err(|e| not_pem(e.to_string()))?;
    if certs.is_empty() {
        return Err(not_pem("no certificate in it".into()));
    }
    Ok((pem, certs))
}

/// Reads CA certificates and checks that each can be a trust anchor.
fn trust_anchors(what: &'static str, path: &Path) -> Result<(Vec<u8>, RootCertStore), TlsError> {
    let (pem, certs) = certificates(what, path)?;
    let mut roots = RootCertStore::empty();
    for cert in certs {
        roots.add(cert).map_err(|e| TlsError::Unusable { what, path: path.to_path_buf(), reason: e.to_string() })?;
    }
    Ok((pem, roots))
}

/// A certificate and key read from their files and checked to belong together, with the PEM text.
struct LoadedIdentity {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    key: CertifiedKey,
}

/// Reads a certificate and its key and checks that they belong together.
fn identity(
    files: &IdentityFiles,
    cert_what: &'static str,
    key_what: &'static str,
) -> Result<LoadedIdentity, TlsError> {
    let (cert_pem, chain) = certificates(cert_what, &files.cert)?;
    let key_pem = read(key_what, &files.key)?;
    let key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| TlsError::NotPem {
        what: key_what,
        path: files.key.clone(),
        expected: KEY_BLOCK,
        reason: e.to_string(),
    })?;
    let unusable = |what, path: &Path, reason: String| TlsError::Unusable { what, path: path.to_path_buf(), reason };
    let signer = rustls::crypto::ring::sign::any_supported_type(&key)
        .map_err(|e| unusable(key_what, &files.key, e.to_string()))?;
    let key = CertifiedKey::new(chain, signer);
    match key.keys_match() {
        Ok(()) => Ok(LoadedIdentity { cert_pem, key_pem, key }),
        Err(rustls::Error::InconsistentKeys(_)) => {
            Err(TlsError::KeyMismatch { key: files.key.clone(), cert: files.cert.clone() })
        }
        Err(e) => Err(unusable(cert_what, &files.cert, e.to_string())),
    }
}

/// What identifies a version of the two files: their modification times and lengths.
type FileStamp = [Option<(SystemTime, u64)>; 2];

fn stamp(files: &IdentityFiles) -> FileStamp {
    [&files.cert, &files.key].map(|path| std::fs::metadata(path).ok().and_then(|m| Some((m.modified().ok()?, m.len()))))
}

/// The server's certificate, re-read from its files when they change (see the crate docs).
#[derive(Debug)]
struct ReloadingIdentity {
    files: IdentityFiles,
    state: Mutex<ReloadState>,
}

#[derive(Debug)]
struct ReloadState {
    current: Arc<CertifiedKey>,
    /// The files' stamp when last read, whether that read succeeded or not.
    seen: FileStamp,
    checked: Instant,
}

impl ReloadingIdentity {
    fn new(files: &IdentityFiles) -> Result<Self, TlsError> {
        let seen = stamp(files);
        let key = identity(files, "server certificate", "server private key")?.key;
        let state = ReloadState { current: Arc::new(key), seen, checked: Instant::now() };
        Ok(ReloadingIdentity { files: files.clone(), state: Mutex::new(state) })
    }
}

impl ReloadingIdentity {
    /// The pair to present now, re-read first if the files changed since the last look.
    fn current(&self) -> Arc<CertifiedKey> {
        // A poisoned lock only means a panic elsewhere mid-check; the state is still whole.
        let mut state = self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if state.checked.elapsed() >= RELOAD_CHECK_INTERVAL {
            state.checked = Instant::now();
            let now = stamp(&self.files);
            if now != state.seen {
                state.seen = now;
                match identity(&self.files, "server certificate", "server private key") {
                    Ok(loaded) => {
                        state.current = Arc::new(loaded.key);
                        tracing::info!(cert = %self.files.cert.display(), "server certificate reloaded");
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "the changed certificate files do not load; keeping the last good pair")
                    }
                }
            }
        }
        state.current.clone()
    }
}

impl ResolvesServerCert for ReloadingIdentity {
    fn resolve(&self, _: ClientHello<'_>) -> Option<Arc<CertifiedKey>> {
        Some(self.current())
    }
}

/// The server's TLS settings from its files, every file checked: HTTP/2 over TLS 1.2 or 1.3,
/// the certificate re-read when its files change, and with a client CA, client certificates
/// required (mutual TLS).
pub fn server_config(files: &ServerTlsFiles) -> Result<Arc<ServerConfig>, TlsError> {
    // ring, as tonic's `tls-ring` uses (the workspace builds no aws-lc); rustls deprecates it
    // only for lacking post-quantum key exchange.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .expect("ring supports the default protocol versions");
    let builder = match &files.client_ca {
        Some(ca) => {
            let (_, roots) = trust_anchors("client CA", ca)?;
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| TlsError::Unusable { what: "client CA", path: ca.clone(), reason: e.to_string() })?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let mut config = builder.with_cert_resolver(Arc::new(ReloadingIdentity::new(&files.identity)?));
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(Arc::new(config))
}

/// A client's TLS settings from its files, every file checked.
pub fn client_config(files: &ClientTlsFiles) -> Result<ClientTlsConfig, TlsError> {
    let mut config = match &files.ca {
        // Only the given CA: a server whose certificate it did not issue is refused.
        Some(ca) => {
            ClientTlsConfig::new().ca_certificate(Certificate::from_pem(trust_anchors("CA certificate", ca)?.0))
        }
        None => ClientTlsConfig::new().with_native_roots(),
    };
    if let Some(identity_files) = &files.identity {
        let loaded = identity(identity_files, "client certificate", "client private key")?;
        config = config.identity(Identity::from_pem(loaded.cert_pem, loaded.key_pem));
    }
    if let Some(domain) = &files.domain {
        config = config.domain_name(domain.clone());
    }
    Ok(config)
}

#[cfg(test)]
mod tests {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};

    use super::*;

    /// A CA, a server certificate it issued and a stray key, as files in a temporary folder.
    struct Files {
        dir: tempfile::TempDir,
    }

    impl Files {
        fn new() -> Files {
            let dir = tempfile::tempdir().unwrap();
            let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
            ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
            let server_key = KeyPair::generate().unwrap();
            let server =
                CertificateParams::new(vec!["localhost".to_string()]).unwrap().signed_by(&server_key, &*ca).unwrap();
            let write = |name: &str, text: String| std::fs::write(dir.path().join(name), text).unwrap();
            write("ca.pem", ca.pem());
            write("server.pem", server.pem());
            write("server.key", server_key.serialize_pem());
            write("other.key", KeyPair::generate().unwrap().serialize_pem());
            write("garbage.pem", "not a certificate\n".into());
            write("broken.pem", format!("{CERTIFICATE_BLOCK}\nAAAA\n-----END CERTIFICATE-----\n"));
            Files { dir }
        }

        fn path(&self, name: &str) -> PathBuf {
            self.dir.path().join(name)
        }

        fn server(&self, cert: &str, key: &str, client_ca: Option<&str>) -> Result<Arc<ServerConfig>, TlsError> {
            let identity = IdentityFiles { cert: self.path(cert), key: self.path(key) };
            server_config(&ServerTlsFiles { identity, client_ca: client_ca.map(|ca| self.path(ca)) })
        }
    }

    /// A renewed pair is presented after the check interval; a half-written renewal (a key that
    /// does not match) keeps the last good pair until the files are whole again.
    #[test]
    fn the_server_certificate_follows_its_files() {
        let files = Files::new();
        let identity = IdentityFiles { cert: files.path("server.pem"), key: files.path("server.key") };
        let reloading = ReloadingIdentity::new(&identity).unwrap();
        let first = reloading.current().cert[0].clone();

        let renewed_key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        params.serial_number = Some(rcgen::SerialNumber::from(vec![7]));
        let renewed = params.self_signed(&renewed_key).unwrap();
        // The certificate lands first: until the key follows, the pair does not match.
        std::fs::write(&identity.cert, renewed.pem()).unwrap();
        std::thread::sleep(RELOAD_CHECK_INTERVAL + Duration::from_millis(50));
        assert_eq!(reloading.current().cert[0], first, "a mismatched pair must not replace a good one");
        std::fs::write(&identity.key, renewed_key.serialize_pem()).unwrap();
        std::thread::sleep(RELOAD_CHECK_INTERVAL + Duration::from_millis(50));
        let now = reloading.current();
        assert_eq!(now.cert[0], *renewed.der(), "the renewed certificate is presented");
        assert!(now.keys_match().is_ok());
    }

    #[test]
    fn good_files_load_for_the_server_and_the_client() {
        let files = Files::new();
        files.server("server.pem", "server.key", Some("ca.pem")).expect("server with client CA");
        let identity = Some(IdentityFiles { cert: files.path("server.pem"), key: files.path("server.key") });
        let client = ClientTlsFiles { ca: Some(files.path("ca.pem")), identity, domain: Some("localhost".into()) };
        client_config(&client).expect("client");
    }

    #[test]
    fn each_bad_file_is_named_with_what_is_wrong() {
        let files = Files::new();
        let message = |result: Result<Arc<ServerConfig>, TlsError>| result.expect_err("refused").to_string();

        let missing = message(files.server("missing.pem", "server.key", None));
        assert!(missing.starts_with("reading the server certificate") && missing.contains("missing.pem"), "{missing}");
        let no_key = message(files.server("server.pem", "missing.key", None));
        assert!(no_key.starts_with("reading the server private key") && no_key.contains("missing.key"), "{no_key}");

        let garbage = message(files.server("garbage.pem", "server.key", None));
        assert!(garbage.contains("server certificate") && garbage.contains("garbage.pem"), "{garbage}");
        assert!(garbage.contains("is not PEM") && garbage.contains(CERTIFICATE_BLOCK), "{garbage}");
        let key_not_pem = message(files.server("server.pem", "garbage.pem", None));
        assert!(key_not_pem.contains("server private key") && key_not_pem.contains("is not PEM"), "{key_not_pem}");
        // A certificate file given as the key: PEM, but no key in it.
        let cert_as_key = message(files.server("server.pem", "server.pem", None));
        assert!(cert_as_key.contains("server private key") && cert_as_key.contains("is not PEM"), "{cert_as_key}");

        let broken = message(files.server("broken.pem", "server.key", None));
        assert!(broken.contains("broken.pem") && broken.contains("cannot be used"), "{broken}");
        let broken_ca = message(files.server("server.pem", "server.key", Some("broken.pem")));
        assert!(broken_ca.starts_with("the client CA") && broken_ca.contains("cannot be used"), "{broken_ca}");

        let mismatch = files.server("server.pem", "other.key", None).expect_err("refused");
        assert!(matches!(mismatch, TlsError::KeyMismatch { .. }), "{mismatch}");
        let mismatch = mismatch.to_string();
        assert!(
            mismatch.contains("other.key") && mismatch.contains("does not belong to the certificate"),
            "{mismatch}"
        );
    }
}
