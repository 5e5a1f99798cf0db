//! Fixed-capacity UTF-8 text for messages (model names, mode reasons): shared memory cannot hold a
//! `String`.

use iceoryx2::prelude::ZeroCopySend;

/// Up to `N` bytes of UTF-8, truncated at a character boundary when longer.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub struct FixedText<const N: usize> {
    len: u32,
    bytes: [u8; N],
}

impl<const N: usize> FixedText<N> {
    pub const fn empty() -> Self {
        Self {
            len: 0,
            bytes: [0; N],
        }
    }

    /// Stores `text`, cut at the last character boundary that fits.
    pub fn new(text: &str) -> Self {
        let mut end = text.len().min(N);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut bytes = [0u8; N];
        bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
        Self {
            len: end as u32,
            bytes,
        }
    }

    /// The stored text; a corrupt length or invalid UTF-8 (a foreign writer) yields what is valid.
    pub fn as_str(&self) -> &str {
        let len = (self.len as usize).min(N);
        match std::str::from_utf8(&self.bytes[..len]) {
            Ok(s) => s,
            Err(e) => std::str::from_utf8(&self.bytes[..e.valid_up_to()]).unwrap_or(""),
        }
    }
}

impl<const N: usize> Default for FixedText<N> {
    fn default() -> Self {
        Self::empty()
    }
}

impl<const N: usize> std::fmt::Debug for FixedText<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl<const N: usize> std::fmt::Display for FixedText<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_truncates_on_char_boundary() {
        assert_eq!(FixedText::<8>::new("pilot").as_str(), "pilot");
        // "é" is two bytes: 7 ASCII + é would need 9 bytes, so é is dropped whole.
        assert_eq!(FixedText::<8>::new("abcdefgé").as_str(), "abcdefg");
        assert_eq!(FixedText::<8>::empty().as_str(), "");
    }
}
