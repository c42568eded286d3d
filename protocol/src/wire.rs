//! A bounds-checked reader over a complete message: every read that would run past the end is
//! an [`DecodeError::Invalid`], never a panic.

use crate::DecodeError;

#[derive(Debug)]
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(buf: &'a [u8], what: &'static str) -> Self {
        Reader { buf, pos: 0, what }
    }

    pub(crate) fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if n > self.remaining() {
            return Err(DecodeError::Invalid(format!(
                "{} truncated: {n} bytes needed at offset {}, only {} left",
                self.what,
                self.pos,
                self.remaining()
            )));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub(crate) fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    pub(crate) fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }
    /// A little-endian number.
    pub(crate) fn le<T: Number>(&mut self) -> Result<T, DecodeError> {
        Ok(T::from_le(self.take(T::SIZE)?))
    }

    /// A big-endian (network order) number.
    pub(crate) fn be<T: Number>(&mut self) -> Result<T, DecodeError> {
        Ok(T::from_be(self.take(T::SIZE)?))
    }
}

/// Skips what is at hand of the `pending` bytes still to be dropped (the rest of a body the
/// codec refused or does not know); returns how many it skipped. `pending` is 0 when all are.
pub(crate) fn discard(pending: &mut u64, src: &mut bytes::BytesMut) -> u64 {
    let n = usize::try_from(*pending)
        .unwrap_or(usize::MAX)
        .min(src.len());
    bytes::Buf::advance(src, n);
    *pending -= n as u64;
    n as u64
}

/// A fixed-size number as the wire carries it, in either byte order.
pub(crate) trait Number: Sized {
    const SIZE: usize;
    /// From exactly [`Number::SIZE`] bytes.
    fn from_le(bytes: &[u8]) -> Self;
    fn from_be(bytes: &[u8]) -> Self;
}

macro_rules! numbers {
    ($($t:ty),*) => {$(
        impl Number for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            fn from_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().expect("Reader::take returns SIZE bytes"))
            }
            fn from_be(bytes: &[u8]) -> Self {
                <$t>::from_be_bytes(bytes.try_into().expect("Reader::take returns SIZE bytes"))
            }
        }
    )*};
}
numbers!(u16, u32, u64, f32, f64);

/// Text from the wire: valid UTF-8 with no control characters (they would forge log lines).
pub(crate) fn text(bytes: &[u8], what: &str) -> Result<String, DecodeError> {
    let s = std::str::from_utf8(bytes)
        .map_err(|e| DecodeError::Invalid(format!("{what} is not UTF-8: {e}")))?;
    if let Some(c) = s.chars().find(|c| c.is_control()) {
        return Err(DecodeError::Invalid(format!(
            "{what} contains the control character {:?}",
            c
        )));
    }
    Ok(s.to_owned())
}
