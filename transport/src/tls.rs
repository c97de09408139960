//! TLS for zenoh runs: a certificate authority made for one run, which
//! issues one certificate per process (its common name names the process,
//! for zenoh's access control). Every session trusts that authority alone
//! and requires a certificate from its peers (mutual TLS), so a process
//! without the run's credentials can neither connect nor read.

use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair, KeyUsagePurpose, SanType};
use wire::auth::TlsCredentials;

/// A TLS setup failed (certificate generation).
#[derive(Debug, thiserror::Error)]
#[error("TLS: {0}")]
pub struct TlsError(String);

fn err(e: impl std::fmt::Display) -> TlsError {
    TlsError(e.to_string())
}

/// The run's certificate authority. Its key lives in the orchestrator
/// only and is dropped with it.
pub struct RunCa {
    cert: rcgen::Certificate,
    key: KeyPair,
}

impl RunCa {
    /// A fresh authority (ECDSA P-256), valid for the run.
    pub fn generate(run_id: u64) -> Result<RunCa, TlsError> {
        let key = KeyPair::generate().map_err(err)?;
        let mut params = CertificateParams::new(Vec::<String>::new()).map_err(err)?;
        params
            .distinguished_name
            .push(DnType::CommonName, format!("v2x run {run_id:016x} authority"));
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        let cert = params.self_signed(&key).map_err(err)?;
        Ok(RunCa { cert, key })
    }

    /// Credentials for the peer `common_name` (e.g. `v2x-channel`), usable
    /// both to listen and to connect; names: localhost and 127.0.0.1 (peers
    /// of a run do not check names: the authority is the run's own).
    pub fn issue(&self, common_name: &str) -> Result<TlsCredentials, TlsError> {
        let key = KeyPair::generate().map_err(err)?;
        let mut params = CertificateParams::new(vec!["localhost".to_string()]).map_err(err)?;
        params
            .subject_alt_names
            .push(SanType::IpAddress(std::net::IpAddr::from([127, 0, 0, 1])));
        params.distinguished_name.push(DnType::CommonName, common_name);
        params.extended_key_usages = vec![
            rcgen::ExtendedKeyUsagePurpose::ServerAuth,
            rcgen::ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let cert = params.signed_by(&key, &self.cert, &self.key).map_err(err)?;
        Ok(TlsCredentials {
            ca_pem: self.cert.pem(),
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        })
    }
}

/// The common name of an observer's certificate (`v2x run --observer`),
/// which zenoh's access control keeps from publishing.
pub const OBSERVER_NAME: &str = "v2x-observer";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_authority_issues_distinct_pem_credentials() {
        let ca = RunCa::generate(7).unwrap();
        let a = ca.issue("v2x-channel").unwrap();
        let b = ca.issue("v2x-fusion").unwrap();
        assert!(a.ca_pem.starts_with("-----BEGIN CERTIFICATE-----"));
        assert_eq!(a.ca_pem, b.ca_pem, "one authority per run");
        assert_ne!(a.cert_pem, b.cert_pem);
        assert!(a.key_pem.contains("PRIVATE KEY"));
        assert!(!format!("{a:?}").contains("PRIVATE"), "keys never print");
        assert_ne!(RunCa::generate(7).unwrap().issue("x").unwrap().ca_pem, a.ca_pem);
    }
}
