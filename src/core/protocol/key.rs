//! The shared HMAC-SHA256 key of the wire protocol, and the key-file format (hex or raw bytes).
//! Pure: the bytes come from the caller (`runtime::files` reads the file).

use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::{Reject, TAG_LEN};

type HmacSha256 = Hmac<Sha256>;

/// The shortest key [`Key::new`] accepts is one byte; the longest is this many bytes. HMAC itself
/// allows any length, the cap only keeps [`Key::from_file_contents`] allocation-free and stops a
/// misconfigured path (say, a log file) from silently becoming a key.
pub const MAX_KEY_LEN: usize = 256;

/// Why a key could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error)]
pub enum KeyError {
    /// The key (or the key file, after trimming whitespace) is empty.
    #[error("HMAC key is empty")]
    Empty,
    /// The key is longer than [`MAX_KEY_LEN`] bytes.
    #[error("HMAC key is {len} bytes, at most {MAX_KEY_LEN} are allowed")]
    TooLong {
        /// Length of the rejected key in bytes.
        len: usize,
    },
}

/// A shared HMAC-SHA256 key.
///
/// Only the keyed HMAC state (the hashed inner and outer pads) is kept, not the raw bytes: it is
/// all that signing and verifying need, it saves re-keying for every datagram, and it leaves one
/// copy of secret material fewer in memory. `Debug` prints only the key length.
#[derive(Clone)]
pub struct Key {
    mac: HmacSha256,
    len: usize,
}

impl Key {
    /// Builds a key from raw bytes: 1 to [`MAX_KEY_LEN`] bytes.
    pub fn new(bytes: &[u8]) -> Result<Self, KeyError> {
        if bytes.is_empty() {
            return Err(KeyError::Empty);
        }
        if bytes.len() > MAX_KEY_LEN {
            return Err(KeyError::TooLong { len: bytes.len() });
        }
        // HMAC accepts keys of any length, so this cannot fail; map it anyway rather than unwrap.
        let mac = <HmacSha256 as Mac>::new_from_slice(bytes)
            .map_err(|_| KeyError::TooLong { len: bytes.len() })?;
        Ok(Self { mac, len: bytes.len() })
    }

    /// Builds a key from the contents of a key file, which may be hex or raw bytes.
    ///
    /// * Leading and trailing ASCII whitespace is trimmed. If what remains is only hex digits
    ///   (either case), of even length and at least 32 digits (16 bytes), it is decoded as hex.
    ///   This is the recommended format (e.g. `openssl rand -hex 32 > key`): it survives editors
    ///   and a trailing newline.
    /// * Otherwise the **untrimmed** contents are the key, byte for byte, so a binary key file
    ///   (`head -c 32 /dev/urandom > key`) is used exactly as the peer reads it even if it happens
    ///   to start or end with a whitespace byte. Note that a text passphrase written with
    ///   `echo` therefore includes its trailing newline.
    /// * A file that is empty or only whitespace is [`KeyError::Empty`]; a key longer than
    ///   [`MAX_KEY_LEN`] bytes (after hex decoding) is [`KeyError::TooLong`].
    ///
    /// A short hex-looking string (under 32 digits) or an odd number of digits is deliberately not
    /// decoded: such a string is more likely a passphrase than a key, and guessing wrong would
    /// silently produce a different key from the peer's.
    pub fn from_file_contents(contents: &[u8]) -> Result<Self, KeyError> {
        let trimmed = contents.trim_ascii();
        if trimmed.is_empty() {
            return Err(KeyError::Empty);
        }
        let pairs = trimmed.chunks_exact(2);
        let is_hex = trimmed.len() >= 32
            && pairs.remainder().is_empty()
            && trimmed.iter().all(|b| b.is_ascii_hexdigit());
        if !is_hex {
            return Self::new(contents);
        }
        let len = trimmed.len() / 2;
        if len > MAX_KEY_LEN {
            return Err(KeyError::TooLong { len });
        }
        let mut buf = [0u8; MAX_KEY_LEN];
        for (dst, pair) in buf.iter_mut().zip(pairs) {
            if let [hi, lo] = *pair {
                *dst = (hex_val(hi) << 4) | hex_val(lo);
            }
        }
        let key = buf.get(..len).map_or(Err(KeyError::TooLong { len }), Self::new);
        // Best effort: don't leave the decoded key on the stack longer than needed.
        buf.fill(0);
        key
    }

    /// Length of the key in bytes.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: an empty key cannot be built. Present for API symmetry with `len`.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub(super) fn tag(&self, body: &[u8]) -> [u8; TAG_LEN] {
        let mut mac = self.mac.clone();
        mac.update(body);
        mac.finalize().into_bytes().into()
    }

    pub(super) fn verify(&self, body: &[u8], tag: &[u8]) -> Result<(), Reject> {
        let mut mac = self.mac.clone();
        mac.update(body);
        // Constant-time comparison, so the tag cannot be guessed byte by byte from timing.
        mac.verify_slice(tag).map_err(|_| Reject::TagInvalid)
    }
}

impl std::fmt::Debug for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Key").field("len", &self.len).finish_non_exhaustive()
    }
}

/// Value of one ASCII hex digit; only called on bytes already checked with `is_ascii_hexdigit`.
fn hex_val(b: u8) -> u8 {
    match b {
        b'0'..=b'9' => b - b'0',
        b'a'..=b'f' => b - b'a' + 10,
        b'A'..=b'F' => b - b'A' + 10,
        _ => 0,
    }
}
