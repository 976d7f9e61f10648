//! The byte cursor over a checkpoint that the pickle VM and the legacy layout read through:
//! every read is bounds-checked, and a short file is an error naming the offset.

use anyhow::{anyhow, Result};
use std::collections::HashMap;

/// A position in a checkpoint's bytes.
pub(super) struct Reader<'a> {
    pub(super) b: &'a [u8],
    pub(super) pos: usize,
    /// Element size of every storage met so far (the legacy data section needs them).
    pub(super) elems: HashMap<String, usize>,
}

impl<'a> Reader<'a> {
    pub(super) fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self
            .pos
            .checked_add(n)
            .and_then(|e| self.b.get(self.pos..e));
        let s = s.ok_or_else(|| {
            anyhow!(
                "truncated file: needed {n} bytes at byte {} of {}",
                self.pos,
                self.b.len()
            )
        })?;
        self.pos += n;
        Ok(s)
    }
    pub(super) fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub(super) fn u32(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into()?) as usize)
    }
    pub(super) fn line(&mut self) -> Result<String> {
        let rest = &self.b[self.pos..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| anyhow!("truncated file: unterminated GLOBAL at byte {}", self.pos))?;
        let s = String::from_utf8(rest[..n].to_vec())?;
        self.pos += n + 1;
        Ok(s)
    }
}
