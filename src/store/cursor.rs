//! Sealed page tokens. A List's position is a row's `seq`, one counter per table shared by
//! every tenant, so handing it out in clear would let a tenant count what other tenants
//! create between its own rows. The token is instead the position under a keyed
//! pseudo-random permutation of 64-bit values (a four-round Feistel network whose round
//! function is SHA-256 of the key, the tenant, the list and the half), followed by a tag
//! over the same, so a token works only for the tenant and the list that received it.
//! The key lives in the database (`settings`), so tokens outlive restarts and work on
//! every server sharing it.

use crate::error::{Error, Result};
use sha2::{Digest, Sha256};

/// The key sealing page tokens.
#[derive(Clone)]
pub struct PageKey([u8; 32]);

impl std::fmt::Debug for PageKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("PageKey(<secret>)")
    }
}

const ROUNDS: u8 = 4;
const TOKEN_PREFIX: &str = "p";

impl PageKey {
    pub fn new(bytes: [u8; 32]) -> Self {
        PageKey(bytes)
    }

    fn hash(&self, domain: &[u8], tenant: &str, list: &str, data: &[u8]) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(self.0);
        h.update(domain);
        // Lengths first, so (tenant, list) pairs cannot run into each other.
        h.update((tenant.len() as u32).to_le_bytes());
        h.update(tenant.as_bytes());
        h.update((list.len() as u32).to_le_bytes());
        h.update(list.as_bytes());
        h.update(data);
        h.finalize().into()
    }

    fn round(&self, tenant: &str, list: &str, round: u8, half: u32) -> u32 {
        let mut data = [0u8; 5];
        data[0] = round;
        data[1..].copy_from_slice(&half.to_le_bytes());
        let d = self.hash(b"round", tenant, list, &data);
        u32::from_le_bytes([d[0], d[1], d[2], d[3]])
    }

    fn tag(&self, tenant: &str, list: &str, sealed: u64) -> [u8; 8] {
        let d = self.hash(b"tag", tenant, list, &sealed.to_le_bytes());
        let mut tag = [0u8; 8];
        tag.copy_from_slice(&d[..8]);
        tag
    }

    fn permute(&self, tenant: &str, list: &str, value: u64) -> u64 {
        let (mut left, mut right) = ((value >> 32) as u32, value as u32);
        for r in 0..ROUNDS {
            (left, right) = (right, left ^ self.round(tenant, list, r, right));
        }
        (u64::from(left) << 32) | u64::from(right)
    }

    fn unpermute(&self, tenant: &str, list: &str, value: u64) -> u64 {
        let (mut left, mut right) = ((value >> 32) as u32, value as u32);
        for r in (0..ROUNDS).rev() {
            (left, right) = (right ^ self.round(tenant, list, r, left), left);
        }
        (u64::from(left) << 32) | u64::from(right)
    }

    /// The token for the page after position `seq` of `tenant`'s `list`.
    pub fn seal(&self, tenant: &str, list: &str, seq: i64) -> String {
        let sealed = self.permute(tenant, list, seq as u64);
        let tag = self.tag(tenant, list, sealed);
        let tag_hex: String = tag.iter().map(|b| format!("{b:02x}")).collect();
        format!("{TOKEN_PREFIX}{sealed:016x}{tag_hex}")
    }

    /// The position a token stands for; 0 (the start) for an empty token. A token of
    /// another tenant, another list or another database is INVALID_ARGUMENT.
    pub fn open(&self, tenant: &str, list: &str, token: &str) -> Result<i64> {
        if token.is_empty() {
            return Ok(0);
        }
        let bad = || Error::invalid("page_token", "not a token returned by this List");
        let hex = token.strip_prefix(TOKEN_PREFIX).ok_or_else(bad)?;
        if hex.len() != 32 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(bad());
        }
        let sealed = u64::from_str_radix(&hex[..16], 16).map_err(|_| bad())?;
        let tag = u64::from_str_radix(&hex[16..], 16).map_err(|_| bad())?;
        if tag.to_be_bytes() != self.tag(tenant, list, sealed) {
            return Err(bad());
        }
        let seq = self.unpermute(tenant, list, sealed) as i64;
        if seq <= 0 {
            return Err(bad());
        }
        Ok(seq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(byte: u8) -> PageKey {
        PageKey::new([byte; 32])
    }

    #[test]
    fn tokens_round_trip_and_hide_the_position() {
        let k = key(7);
        for seq in [1i64, 2, 3, 1000, i64::MAX] {
            let t = k.seal("team-a", "datasets", seq);
            assert_eq!(k.open("team-a", "datasets", &t).unwrap(), seq);
            assert!(!t.contains(&seq.to_string()) || seq < 10, "{t}");
        }
        // Neighbouring positions give unrelated tokens.
        let a = k.seal("team-a", "datasets", 41);
        let b = k.seal("team-a", "datasets", 42);
        let differing = a.bytes().zip(b.bytes()).filter(|(x, y)| x != y).count();
        assert!(differing > 16, "{a} vs {b}");
        assert_eq!(k.open("team-a", "datasets", "").unwrap(), 0);
    }

    #[test]
    fn a_token_works_only_for_its_tenant_list_and_key() {
        let k = key(7);
        let t = k.seal("team-a", "datasets", 5);
        for (key, tenant, list) in [
            (key(7), "team-b", "datasets"),
            (key(7), "team-a", "models"),
            (key(8), "team-a", "datasets"),
        ] {
            let e = key.open(tenant, list, &t).unwrap_err();
            assert!(e.to_string().starts_with("page_token: "), "{e}");
        }
        for bad in ["after:5", "p", "pzz", &t[..20], &format!("{t}0")] {
            assert!(k.open("team-a", "datasets", bad).is_err(), "{bad}");
        }
    }
}
