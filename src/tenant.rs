//! Who is calling: the tenant that owns what a request reads or writes, and whether its
//! token may write. Every data set, alignment, model and job belongs to one tenant; the store
//! scopes every lookup by it, so another tenant's id is simply not found.
//!
//! A server without a token file runs open: every caller is the writable [`Tenant::OPEN`]
//! tenant. Data stored while open (and data stored before tenants existed) belongs to it, so
//! a token file that names the tenant `default` reaches that data.

use crate::error::{Error, Result};
use std::fmt;

/// Longest tenant name.
pub const MAX_TENANT_LEN: usize = 64;

/// A tenant's name: 1 to 64 characters from `A–Z a–z 0–9 . _ -`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Tenant(String);

impl Tenant {
    /// The tenant of an open server (no token file).
    pub const OPEN: &'static str = "default";

    /// The tenant every caller of an open server is.
    pub fn open() -> Tenant {
        Tenant(Self::OPEN.to_owned())
    }

    /// Checks a tenant name; `field` names where it came from for the error.
    pub fn parse(raw: &str, field: &str) -> Result<Tenant> {
        if raw.is_empty() || raw.len() > MAX_TENANT_LEN {
            return Err(Error::invalid(
                field,
                format!(
                    "tenant name must have 1 to {MAX_TENANT_LEN} characters, got {}",
                    raw.len()
                ),
            ));
        }
        if let Some(bad) = raw
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
        {
            return Err(Error::invalid(
                field,
                format!("tenant name '{raw}' has '{bad}'; use A-Z, a-z, 0-9, '.', '_' and '-'"),
            ));
        }
        Ok(Tenant(raw.to_owned()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Tenant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The authenticated caller of one request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub tenant: Tenant,
    /// A read-only token: any write is PERMISSION_DENIED.
    pub read_only: bool,
}

impl Caller {
    /// The caller of an open server: the default tenant, allowed to write.
    pub fn open() -> Caller {
        Caller {
            tenant: Tenant::open(),
            read_only: false,
        }
    }

    /// Fails with PERMISSION_DENIED for a read-only caller; `what` names the write.
    pub fn require_write(&self, what: &str) -> Result<()> {
        if self.read_only {
            return Err(Error::PermissionDenied(format!(
                "{what} writes, and the token of tenant '{}' is read-only",
                self.tenant
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tenant_names_are_checked() {
        assert_eq!(Tenant::parse("team-a", "t").unwrap().as_str(), "team-a");
        assert!(Tenant::parse("lab_1.x", "t").is_ok());
        for bad in ["", "a b", "ä", "x/y", &"a".repeat(65)] {
            let e = Tenant::parse(bad, "tenant").unwrap_err();
            assert!(e.to_string().starts_with("tenant: "), "{e}");
        }
        assert!(Tenant::parse(&"a".repeat(64), "t").is_ok());
    }

    #[test]
    fn a_read_only_caller_cannot_write() {
        let caller = Caller {
            tenant: Tenant::parse("team-b", "t").unwrap(),
            read_only: true,
        };
        let e = caller.require_write("Upload").unwrap_err();
        assert!(matches!(e, Error::PermissionDenied(_)));
        assert!(e.to_string().contains("team-b"), "{e}");
        assert!(Caller::open().require_write("Upload").is_ok());
    }
}
