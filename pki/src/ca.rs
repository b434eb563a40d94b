//! The certificate authority and the leaves it issues.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use time::OffsetDateTime;

use crate::{common_name, validate_name, PkiError, Role};

/// Validity of a CA made by [`Ca::generate`] when not told otherwise: ten years.
pub const DEFAULT_CA_DAYS: u32 = 3650;
/// Validity of a leaf when not told otherwise (what browsers accept at most; short-lived leaves
/// are the revocation Zenoh has: it has no CRL or OCSP).
pub const DEFAULT_LEAF_DAYS: u32 = 825;

/// The CA of a router and its cells: its certificate (PEM) and its signing key.
pub struct Ca {
    cert_pem: String,
    key_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

/// A certificate issued by a [`Ca`], with its private key (PKCS#8 PEM).
#[derive(Debug, Clone)]
pub struct Leaf {
    /// `<cell>.<role>.<id>`.
    pub common_name: String,
    /// The certificate, PEM.
    pub cert_pem: String,
    /// Its private key, PEM.
    pub key_pem: String,
}

fn validity(now: SystemTime, days: u32) -> Result<(OffsetDateTime, OffsetDateTime), PkiError> {
    let start = OffsetDateTime::from(now) - time::Duration::hours(1);
    let end = start
        .checked_add(time::Duration::days(i64::from(days)))
        .ok_or(PkiError::BadValidity(days))?;
    if days == 0 {
        return Err(PkiError::BadValidity(days));
    }
    Ok((start, end))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PkiError + '_ {
    move |source| PkiError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `text` to `path`; private keys readable by their owner only.
fn write_file(path: &Path, text: &str, private: bool) -> Result<(), PkiError> {
    use std::io::Write;
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(if private { 0o600 } else { 0o644 });
    }
    #[cfg(not(unix))]
    let _ = private;
    let mut f = opts.open(path).map_err(io(path))?;
    f.write_all(text.as_bytes()).map_err(io(path))
}

impl Ca {
    /// A new CA whose certificate names `cell` (the first cell of its router), valid `days` from
    /// `now` (an hour earlier, for clocks that lag).
    pub fn generate(cell: &str, days: u32, now: SystemTime) -> Result<Self, PkiError> {
        validate_name("cell", cell)?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params
            .distinguished_name
            .push(DnType::CommonName, format!("urs {cell} CA"));
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        (params.not_before, params.not_after) = validity(now, days)?;
        let key = KeyPair::generate()?;
        let cert = params.self_signed(&key)?;
        Ok(Self {
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
            issuer: Issuer::new(params, key),
        })
    }

    /// A CA from its certificate and key (PEM), as [`Ca::write`] saved them.
    pub fn from_pem(cert_pem: &str, key_pem: &str) -> Result<Self, PkiError> {
        let key = KeyPair::from_pem(key_pem)?;
        let issuer = Issuer::from_ca_cert_pem(cert_pem, key)?;
        Ok(Self {
            cert_pem: cert_pem.to_string(),
            key_pem: key_pem.to_string(),
            issuer,
        })
    }

    /// The CA certificate (PEM): what every node and the router trust.
    pub fn cert_pem(&self) -> &str {
        &self.cert_pem
    }

    /// `<dir>/ca.pem`.
    pub fn cert_path(dir: &Path) -> PathBuf {
        dir.join("ca.pem")
    }

    /// `<dir>/ca-key.pem`.
    pub fn key_path(dir: &Path) -> PathBuf {
        dir.join("ca-key.pem")
    }

    /// Saves `ca.pem` and `ca-key.pem` (mode 0600) in `dir`, which is created if needed.
    pub fn write(&self, dir: &Path) -> Result<(), PkiError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        write_file(&Self::cert_path(dir), &self.cert_pem, false)?;
        write_file(&Self::key_path(dir), &self.key_pem, true)
    }

    /// Reads the CA that [`Ca::write`] saved in `dir`.
    pub fn load(dir: &Path) -> Result<Self, PkiError> {
        let read = |p: PathBuf| std::fs::read_to_string(&p).map_err(io(&p));
        Self::from_pem(&read(Self::cert_path(dir))?, &read(Self::key_path(dir))?)
    }

    /// Issues the certificate of `id` in `role` of `cell`, valid `days` from `now`. `sans` are
    /// its subject alternative names (host names, or IP addresses): the router's must hold every
    /// name or address nodes connect to (clients verify it); a node's may stay empty.
    pub fn issue(
        &self,
        cell: &str,
        role: Role,
        id: &str,
        sans: &[String],
        days: u32,
        now: SystemTime,
    ) -> Result<Leaf, PkiError> {
        let cn = common_name(cell, role, id)?;
        self.issue_cn(&cn, sans, days, now)
    }

    /// Issues a certificate with any common name (the tests make intruders with it).
    pub fn issue_cn(
        &self,
        cn: &str,
        sans: &[String],
        days: u32,
        now: SystemTime,
    ) -> Result<Leaf, PkiError> {
        let mut params = CertificateParams::new(sans.to_vec())?;
        params.distinguished_name.push(DnType::CommonName, cn);
        params.use_authority_key_identifier_extension = true;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        // Zenoh's TLS links use one certificate both ways (a router also connects out).
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        (params.not_before, params.not_after) = validity(now, days)?;
        let key = KeyPair::generate()?;
        let cert = params.signed_by(&key, &self.issuer)?;
        Ok(Leaf {
            common_name: cn.to_string(),
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        })
    }
}

impl Leaf {
    /// `<dir>/<common name>.pem`.
    pub fn cert_path(dir: &Path, common_name: &str) -> PathBuf {
        dir.join(format!("{common_name}.pem"))
    }

    /// `<dir>/<common name>-key.pem`.
    pub fn key_path(dir: &Path, common_name: &str) -> PathBuf {
        dir.join(format!("{common_name}-key.pem"))
    }

    /// Saves the certificate and its key (mode 0600) in `dir`; returns their paths.
    pub fn write(&self, dir: &Path) -> Result<(PathBuf, PathBuf), PkiError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let (cert, key) = (
            Self::cert_path(dir, &self.common_name),
            Self::key_path(dir, &self.common_name),
        );
        write_file(&cert, &self.cert_pem, false)?;
        write_file(&key, &self.key_pem, true)?;
        Ok((cert, key))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_ca_issues_again() {
        let dir = tempfile::tempdir().unwrap();
        let now = SystemTime::now();
        let ca = Ca::generate("line1", 30, now).unwrap();
        ca.write(dir.path()).unwrap();
        let again = Ca::load(dir.path()).unwrap();
        assert_eq!(again.cert_pem(), ca.cert_pem());
        let leaf = again
            .issue("line1", Role::Router, "r1", &["10.0.0.1".into()], 30, now)
            .unwrap();
        assert_eq!(leaf.common_name, "line1.router.r1");
        assert!(leaf.cert_pem.starts_with("-----BEGIN CERTIFICATE-----"));
        let (_, key) = leaf.write(dir.path()).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(key).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "the key is private");
        }
        assert!(Ca::generate("line1", 0, now).is_err());
        assert!(ca.issue("x.y", Role::Camera, "c", &[], 30, now).is_err());
    }
}
