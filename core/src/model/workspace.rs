//! The per-frame workspace: one caller-provided `[f32]`, carved into named buffers.
//!
//! Each consumer describes its buffers once, as a list of lengths; the same list gives both the
//! `const fn` size the caller allocates and the runtime carving, so the two cannot drift apart.

use crate::error::{Error, Result};

/// Hands out consecutive pieces of a borrowed slice.
pub struct Bump<'w> {
    rest: &'w mut [f32],
}

impl<'w> Bump<'w> {
    pub fn new(ws: &'w mut [f32]) -> Self {
        Bump { rest: ws }
    }

    /// The next `n` elements.
    pub fn take(&mut self, n: usize) -> Result<&'w mut [f32]> {
        let rest = core::mem::take(&mut self.rest);
        if rest.len() < n {
            let got = rest.len() as u64;
            self.rest = rest;
            return Err(Error::BufferTooSmall { what: "workspace", needed: n as u64, got });
        }
        let (a, b) = rest.split_at_mut(n);
        self.rest = b;
        Ok(a)
    }

    /// Everything left.
    pub fn rest(self) -> &'w mut [f32] {
        self.rest
    }
}

/// Sum of a list of lengths (const-friendly).
pub const fn total(lens: &[usize]) -> usize {
    let mut s = 0;
    let mut i = 0;
    while i < lens.len() {
        s += lens[i];
        i += 1;
    }
    s
}

pub const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}
