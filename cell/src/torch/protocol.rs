//! Line framing of the PTA bridge protocol (PROTOCOLS.md "PTA bridge"):
//! `<seq> <WORDS…> *<xx>` + LF, `xx` the XOR of every byte before ` *` as
//! two hex digits. Shared by the driver, the simulator and (in C++) the
//! firmware, so the three cannot drift apart on framing.

/// Longest line either side accepts, LF excluded. The firmware's buffer is
/// this size too (an Uno has 2 KiB of RAM).
pub const MAX_LINE: usize = 96;

/// Sequence number reserved for unsolicited events.
pub const EVENT_SEQ: u16 = 0;

/// Error codes the bridge sends in `ERR <code> <text>`.
pub mod err {
    /// The line's checksum does not match (or it has none).
    pub const CHECKSUM: u16 = 1;
    /// Not a command the bridge knows.
    pub const UNKNOWN: u16 = 2;
    /// Missing or out-of-range argument.
    pub const ARGUMENT: u16 = 3;
    /// `ARC 1` after WATCHDOG or BOOT, before `HELLO`.
    pub const NOT_ARMED: u16 = 4;
    /// `ARC 1` with the pilot arc off.
    pub const NO_PILOT: u16 = 5;
    /// Longer than [`super::MAX_LINE`].
    pub const TOO_LONG: u16 = 6;
}

/// XOR of all bytes.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |acc, b| acc ^ b)
}

/// `body` framed as a line: `<body> *<xx>\n`. `body` starts with the seq.
pub fn frame(body: &str) -> String {
    format!("{body} *{:02X}\n", checksum(body.as_bytes()))
}

/// Why a received line is not a valid frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("no ' *xx' checksum at the end of the line")]
    NoChecksum,
    #[error("checksum {got:02X} does not match the line (computed {want:02X})")]
    Checksum { got: u8, want: u8 },
    #[error("line is not ASCII text")]
    NotText,
    #[error("no sequence number at the start of the line")]
    NoSeq,
    #[error("line is empty")]
    Empty,
}

/// A line with a valid checksum: its sequence number and words.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame<'a> {
    pub seq: u16,
    pub words: Vec<&'a str>,
}

/// Checks the checksum and splits `line` (without the LF; a trailing CR is
/// ignored) into seq and words.
pub fn parse(line: &[u8]) -> Result<Frame<'_>, FrameError> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    let text = std::str::from_utf8(line).map_err(|_| FrameError::NotText)?;
    if !text.is_ascii() {
        return Err(FrameError::NotText);
    }
    let star = text.rfind(" *").ok_or(FrameError::NoChecksum)?;
    let (body, tail) = (&text[..star], &text[star + 2..]);
    if tail.len() != 2 {
        return Err(FrameError::NoChecksum);
    }
    let got = u8::from_str_radix(tail, 16).map_err(|_| FrameError::NoChecksum)?;
    let want = checksum(body.as_bytes());
    if got != want {
        return Err(FrameError::Checksum { got, want });
    }
    let mut words = body.split_ascii_whitespace();
    let seq = words
        .next()
        .ok_or(FrameError::Empty)?
        .parse::<u16>()
        .map_err(|_| FrameError::NoSeq)?;
    Ok(Frame {
        seq,
        words: words.collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framed_line_parses_back() {
        let line = frame("17 SET CURRENT 10");
        assert!(line.ends_with('\n'));
        let f = parse(line.trim_end().as_bytes()).unwrap();
        assert_eq!(f.seq, 17);
        assert_eq!(f.words, ["SET", "CURRENT", "10"]);
    }

    #[test]
    fn checksum_is_xor_of_bytes_before_star() {
        // "1 HB": 0x31 ^ 0x20 ^ 0x48 ^ 0x42 = 0x1B
        assert_eq!(frame("1 HB"), "1 HB *1B\n");
    }

    #[test]
    fn corrupted_byte_is_rejected() {
        let line = frame("3 ARC 1");
        let bad = line.trim_end().replace("ARC 1", "ARC 0");
        assert!(matches!(
            parse(bad.as_bytes()),
            Err(FrameError::Checksum { .. })
        ));
        assert_eq!(parse(b"3 ARC 1"), Err(FrameError::NoChecksum));
        assert_eq!(parse(b"\xff\xfe *00"), Err(FrameError::NotText));
    }
}

/// How one [`read_line`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineRead {
    /// A line (without LF) is in the buffer.
    Line,
    /// The line was longer than the limit; it was read and discarded.
    TooLong,
    /// The peer closed the link.
    Eof,
}

/// Reads one LF-terminated line into `buf` (LF dropped), never holding more
/// than `max` bytes: a peer sending endless bytes without LF cannot make us
/// allocate.
pub async fn read_line<R>(
    reader: &mut R,
    buf: &mut Vec<u8>,
    max: usize,
) -> std::io::Result<LineRead>
where
    R: tokio::io::AsyncBufRead + Unpin,
{
    use tokio::io::AsyncBufReadExt;
    buf.clear();
    let mut too_long = false;
    loop {
        let available = reader.fill_buf().await?;
        if available.is_empty() {
            return Ok(LineRead::Eof);
        }
        let (chunk, used, done) = match available.iter().position(|&b| b == b'\n') {
            Some(i) => (&available[..i], i + 1, true),
            None => (available, available.len(), false),
        };
        if !too_long {
            if buf.len() + chunk.len() > max {
                too_long = true;
                buf.clear();
            } else {
                buf.extend_from_slice(chunk);
            }
        }
        reader.consume(used);
        if done {
            return Ok(if too_long {
                LineRead::TooLong
            } else {
                LineRead::Line
            });
        }
    }
}

/// A received line for an error message: printable ASCII kept, the rest as
/// `\xNN`, at most 64 bytes.
pub fn escape(line: &[u8]) -> String {
    let mut out: String = line
        .iter()
        .take(64)
        .flat_map(|&b| std::ascii::escape_default(b))
        .map(char::from)
        .collect();
    if line.len() > 64 {
        out.push('…');
    }
    out
}
