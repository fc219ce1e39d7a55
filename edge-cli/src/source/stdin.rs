//! `--input -`: a stream on standard input (or any reader), told apart by its first bytes:
//! `YUV4MPEG2 ` is a [`y4m`](super::y4m) stream, `FF D8 FF` (JPEG) or `89 P N G` a stream of
//! [`stills`](super::stills).

use super::decoded::DecodedFrames;
use super::stills::StillFrames;
use super::y4m::Y4mFrames;
use crate::error::{Error, Result};
use std::io::{BufRead, BufReader, ErrorKind, Read};

/// What a stream turned out to be, for a note.
pub enum StreamKind {
    Y4m(super::y4m::Y4mInfo),
    Jpeg,
    Png,
}

/// Looks at the first bytes of `r` and opens the matching reader; `what` names the stream.
pub fn open<R: Read + Send + 'static>(r: R, what: &str) -> Result<(Box<dyn DecodedFrames>, StreamKind)> {
    let mut r = BufReader::with_capacity(1 << 20, r);
    let head = loop {
        match r.fill_buf() {
            Ok(b) => break b,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(Error::new(format!("{what}: cannot read: {e}"))),
        }
    };
    if head.is_empty() {
        return Err(Error::new(format!("{what}: empty stream (no frame)")));
    }
    // The signature may arrive split over reads of a pipe: compare what is there.
    let starts = |sig: &[u8]| head.len() >= sig.len().min(4) && sig.starts_with(&head[..head.len().min(sig.len())]);
    if starts(b"YUV4MPEG2 ") {
        let (y, info) = Y4mFrames::open(r, what)?;
        return Ok((Box::new(y), StreamKind::Y4m(info)));
    }
    if starts(&[0xFF, 0xD8, 0xFF]) {
        return Ok((Box::new(StillFrames::new(r, what)), StreamKind::Jpeg));
    }
    if starts(b"\x89PNG\r\n\x1a\n") {
        return Ok((Box::new(StillFrames::new(r, what)), StreamKind::Png));
    }
    let shown: Vec<String> = head.iter().take(8).map(|b| format!("{b:02x}")).collect();
    Err(Error::new(format!(
        "{what}: neither a YUV4MPEG2 stream nor JPEG/PNG images (it starts with {}); pipe video through e.g. `ffmpeg -i VIDEO -f yuv4mpegpipe -`",
        shown.join(" ")
    )))
}
