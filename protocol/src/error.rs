//! Errors by cause: what the decoders, encoders and codecs report.

use thiserror::Error;

/// Why bytes from the wire were rejected. "Not enough bytes yet" is not an error: decoders
/// return `Ok(None)` for it.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// The bytes break the format (a field out of its range, sizes that do not add up).
    #[error("invalid message: {0}")]
    Invalid(String),
    /// Well-formed, but a feature this implementation does not handle (another format version,
    /// vector images, an unknown scalar type).
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// A size from the wire is larger than the configured [`crate::Limits`] allow.
    #[error("{what} is {value}, over the limit of {limit}")]
    LimitExceeded {
        what: &'static str,
        value: u64,
        limit: u64,
    },
    /// The checksum carried by the message does not match its bytes.
    #[error("checksum mismatch: the message carries {expected:#x}, its bytes give {actual:#x}")]
    Checksum { expected: u64, actual: u64 },
}

impl DecodeError {
    /// A short, stable key of the kind of error, without its details (the server's per-reason
    /// counters and metrics use it).
    pub fn key(&self) -> &'static str {
        match self {
            DecodeError::Invalid(_) => "invalid",
            DecodeError::Unsupported(_) => "unsupported",
            DecodeError::LimitExceeded { .. } => "limit_exceeded",
            DecodeError::Checksum { .. } => "checksum",
        }
    }
}

/// Why a message could not be encoded (a value the wire format cannot carry).
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum EncodeError {
    #[error("cannot encode: {0}")]
    Invalid(String),
}

/// What the tokio-util codecs report. The split between [`CodecError::Frame`] and
/// [`CodecError::Fatal`] tells a connection handler whether to keep reading.
#[derive(Debug, Error)]
pub enum CodecError {
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// One bad message was skipped; the decoder is (or is getting back) in step with the stream
    /// and the next good message will decode. Log it, count it, keep reading.
    #[error("bad message skipped: {0}")]
    Frame(DecodeError),
    /// The stream cannot be decoded further (OpenIGTLink has no way to find the next message
    /// after a bad header; the native codec gave up resynchronising). Close the connection.
    #[error("stream abandoned: {0}")]
    Fatal(DecodeError),
    #[error(transparent)]
    Encode(#[from] EncodeError),
}

impl CodecError {
    /// Whether the connection can keep being read after this error.
    pub fn is_recoverable(&self) -> bool {
        matches!(self, CodecError::Frame(_))
    }

    /// A codec's end of stream with `rest` left after its last whole message: nothing when
    /// `rest` is empty, else a fatal "stream ended N bytes into a `unit`" (the rest is dropped).
    pub(crate) fn at_end<T>(
        rest: &mut bytes::BytesMut,
        unit: &str,
    ) -> Result<Option<T>, CodecError> {
        if rest.is_empty() {
            return Ok(None);
        }
        let n = rest.len();
        rest.clear();
        Err(CodecError::Fatal(DecodeError::Invalid(format!(
            "stream ended {n} bytes into a {unit}"
        ))))
    }

    /// The decode error inside, if it is one.
    pub fn decode_error(&self) -> Option<&DecodeError> {
        match self {
            CodecError::Frame(e) | CodecError::Fatal(e) => Some(e),
            _ => None,
        }
    }
}

/// A name that is not one of a set's ([`parse_name`], [`named_enum!`](crate::named_enum)).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown {what} {given:?}; allowed: {}", allowed.join(", "))]
pub struct UnknownName {
    /// What was being named ("backend", "phantom").
    pub what: &'static str,
    pub given: String,
    /// The names allowed, in order.
    pub allowed: Vec<&'static str>,
}

/// The one of `all` named `given`, surrounding white space and ASCII case ignored: how every
/// value named on a command line or in a config file is read ([`named_enum!`](crate::named_enum)
/// writes it for an enum; a set with more than an enum's variants calls it directly).
pub fn parse_name<T: Copy>(
    what: &'static str,
    all: &[T],
    name: fn(T) -> &'static str,
    given: &str,
) -> Result<T, UnknownName> {
    let wanted = given.trim();
    all.iter()
        .copied()
        .find(|&v| name(v).eq_ignore_ascii_case(wanted))
        .ok_or_else(|| UnknownName {
            what,
            given: given.to_owned(),
            allowed: all.iter().map(|&v| name(v)).collect(),
        })
}

/// A codec's `Encoder` impls, for a message and for a reference to one, over the format's
/// encode function: sending never needs to give up the message.
macro_rules! encoders {
    ($codec:ty, $item:ty, $encode:path) => {
        impl tokio_util::codec::Encoder<$item> for $codec {
            type Error = $crate::CodecError;
            fn encode(&mut self, item: $item, dst: &mut BytesMut) -> Result<(), Self::Error> {
                $encode(&item, dst).map_err($crate::CodecError::from)
            }
        }

        impl tokio_util::codec::Encoder<&$item> for $codec {
            type Error = $crate::CodecError;
            fn encode(&mut self, item: &$item, dst: &mut BytesMut) -> Result<(), Self::Error> {
                $encode(item, dst).map_err($crate::CodecError::from)
            }
        }
    };
}
pub(crate) use encoders;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_is_read_whatever_its_case_and_spaces() {
        let all = [1u8, 2];
        let name = |v: u8| if v == 1 { "one" } else { "two-words" };
        assert_eq!(parse_name("number", &all, name, " TWO-Words "), Ok(2));
        assert_eq!(parse_name("number", &all, name, "one"), Ok(1));
        let e = parse_name("number", &all, name, "two words").unwrap_err();
        assert_eq!(e.allowed, ["one", "two-words"]);
        assert_eq!(
            e.to_string(),
            r#"unknown number "two words"; allowed: one, two-words"#
        );
    }
}
