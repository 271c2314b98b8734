//! Certificates made at test time with rcgen, never checked in: a CA, a server certificate it
//! issued for `localhost` and 127.0.0.1, and a client certificate it issued, as PEM files in a
//! temporary folder (the files go through the same loading as `bridge-ope serve`'s flags).

use std::path::PathBuf;

use ope_client::tls::{ClientTlsFiles, IdentityFiles, ServerTlsFiles};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};
use std::sync::Arc;

use ope_service::tls::ServerTlsConfig;
use tonic::transport::ClientTlsConfig;

/// One CA and the certificates it issued.
pub struct TestPki {
    dir: tempfile::TempDir,
}

impl TestPki {
    /// A new CA named `name`, with a server and a client certificate.
    pub fn new(name: &str) -> TestPki {
        let dir = tempfile::tempdir().expect("temporary folder");
        let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca_params.distinguished_name.push(DnType::CommonName, name);
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
        std::fs::write(dir.path().join("ca.pem"), ca.pem()).unwrap();

        let leaf = |file: &str, names: Vec<String>, usage: ExtendedKeyUsagePurpose| {
            let mut params = CertificateParams::new(names).unwrap();
            params.distinguished_name.push(DnType::CommonName, format!("{name} {file}"));
            params.extended_key_usages = vec![usage];
            let key = KeyPair::generate().unwrap();
            let cert = params.signed_by(&key, &*ca).unwrap();
            std::fs::write(dir.path().join(format!("{file}.pem")), cert.pem()).unwrap();
            std::fs::write(dir.path().join(format!("{file}.key")), key.serialize_pem()).unwrap();
        };
        leaf("server", vec!["localhost".into(), "127.0.0.1".into()], ExtendedKeyUsagePurpose::ServerAuth);
        leaf("client", vec!["test-client".into()], ExtendedKeyUsagePurpose::ClientAuth);
        TestPki { dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// The CA certificate.
    pub fn ca(&self) -> PathBuf {
        self.path("ca.pem")
    }

    fn identity(&self, name: &str) -> IdentityFiles {
        IdentityFiles { cert: self.path(&format!("{name}.pem")), key: self.path(&format!("{name}.key")) }
    }

    /// Overwrites this CA's server certificate and key with `other`'s, as a renewal would (the
    /// certificate first, then the key).
    pub fn renew_server_identity_from(&self, other: &TestPki) {
        for file in ["server.pem", "server.key"] {
            std::fs::copy(other.path(file), self.path(file)).expect("copy the renewed file");
        }
    }

    /// The client certificate and key.
    pub fn client_identity(&self) -> IdentityFiles {
        self.identity("client")
    }

    /// The server's TLS with this CA's server certificate; with `client_ca`, clients must show
    /// a certificate that CA issued.
    pub fn server_tls(&self, client_ca: Option<&TestPki>) -> Arc<ServerTlsConfig> {
        let files = ServerTlsFiles { identity: self.identity("server"), client_ca: client_ca.map(TestPki::ca) };
        ope_service::tls::server_config(&files).expect("server TLS files")
    }

    /// A client trusting this CA, showing `identity` if given.
    pub fn client_tls(&self, identity: Option<IdentityFiles>) -> ClientTlsConfig {
        let files = ClientTlsFiles { ca: Some(self.ca()), identity, domain: None };
        ope_client::tls::client_config(&files).expect("client TLS files")
    }
}
