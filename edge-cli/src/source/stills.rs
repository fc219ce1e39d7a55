//! A stream of whole JPEG or PNG images back to back (MJPEG over a pipe, `ffmpeg -f
//! image2pipe`, `cat *.png`). Each image is delimited by its own structure, not by a search
//! for magic bytes: PNG chunk by chunk up to `IEND`; JPEG marker segment by segment, through
//! the entropy-coded data (where `FF` is stuffed as `FF 00`) to `EOI`. The images decode with
//! the folder path's decoder ([`preprocess::decode_rgb8_bytes`]), so a frame piped in equals
//! the same file in a folder. Hand-written: the image crates decode one image from a reader but
//! do not say where it ended, and a pipe cannot be rewound.

use super::decoded::{DecodedFrame, DecodedFrames};
use crate::error::{Error, Result};
use crate::preprocess;
use std::io::{BufRead, ErrorKind};
use std::path::Path;

/// The largest image accepted (a corrupt length could otherwise ask for gigabytes).
const MAX_IMAGE_BYTES: usize = 256 << 20;

/// Images read one by one from a buffered reader.
pub struct StillFrames<R: BufRead> {
    r: R,
    what: String,
    bytes: Vec<u8>,
    frames: u64,
}

impl<R: BufRead> StillFrames<R> {
    pub fn new(r: R, what: &str) -> Self {
        StillFrames {
            r,
            what: what.to_string(),
            bytes: Vec::new(),
            frames: 0,
        }
    }

    fn ended_mid_image(&self) -> Error {
        Error::new(format!(
            "{}: the stream ended mid-image (image {}, after {} bytes)",
            self.what,
            self.frames,
            self.bytes.len()
        ))
    }

    fn take(&mut self, n: usize) -> Result<()> {
        if self.bytes.len() + n > MAX_IMAGE_BYTES {
            return Err(Error::new(format!(
                "{}: image {} is larger than {} MiB (a corrupt length?)",
                self.what,
                self.frames,
                MAX_IMAGE_BYTES >> 20
            )));
        }
        let start = self.bytes.len();
        self.bytes.resize(start + n, 0);
        let mut got = 0;
        while got < n {
            match self.r.read(&mut self.bytes[start + got..]) {
                Ok(0) => {
                    self.bytes.truncate(start + got);
                    return Err(self.ended_mid_image());
                }
                Ok(k) => got += k,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(Error::new(format!("{}: cannot read: {e}", self.what))),
            }
        }
        Ok(())
    }

    fn byte(&mut self) -> Result<u8> {
        self.take(1)?;
        Ok(self.bytes[self.bytes.len() - 1])
    }

    /// Reads one PNG after its 8-byte signature: chunks up to and including `IEND`.
    fn png(&mut self) -> Result<()> {
        loop {
            self.take(8)?;
            let l = self.bytes.len();
            let len = u32::from_be_bytes(self.bytes[l - 8..l - 4].try_into().unwrap_or_default()) as usize;
            let iend = &self.bytes[l - 4..] == b"IEND";
            self.take(len + 4)?; // data and CRC
            if iend {
                return Ok(());
            }
        }
    }

    /// Reads one JPEG after its `FF D8`: marker segments, and entropy-coded data after each
    /// start of scan, up to `FF D9`.
    fn jpeg(&mut self) -> Result<()> {
        let mut pending = None;
        loop {
            let m = match pending.take() {
                Some(m) => m,
                None => {
                    let b = self.byte()?;
                    if b != 0xFF {
                        return Err(Error::new(format!(
                            "{}#{:06}: not a JPEG: byte {b:#04x} where a marker should be",
                            self.what, self.frames
                        )));
                    }
                    self.marker()?
                }
            };
            match m {
                0xD9 => return Ok(()),
                // Markers without a length.
                0x01 | 0xD0..=0xD7 => {}
                _ => {
                    self.take(2)?;
                    let l = self.bytes.len();
                    let len = u16::from_be_bytes([self.bytes[l - 2], self.bytes[l - 1]]) as usize;
                    self.take(len.saturating_sub(2))?;
                    if m == 0xDA {
                        pending = Some(self.entropy_coded()?);
                    }
                }
            }
        }
    }

    /// The code of a marker whose `FF` was just read (skipping fill bytes).
    fn marker(&mut self) -> Result<u8> {
        let mut m = self.byte()?;
        while m == 0xFF {
            m = self.byte()?;
        }
        Ok(m)
    }

    /// Scan data up to the next marker that is neither a stuffed `FF 00` nor a restart
    /// marker; returns that marker's code (its `FF` and code consumed).
    fn entropy_coded(&mut self) -> Result<u8> {
        loop {
            let buf = match self.r.fill_buf() {
                Ok(b) => b,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::new(format!("{}: cannot read: {e}", self.what))),
            };
            if buf.is_empty() {
                return Err(self.ended_mid_image());
            }
            let (n, ff) = match buf.iter().position(|&b| b == 0xFF) {
                Some(i) => (i, true),
                None => (buf.len(), false),
            };
            if self.bytes.len() + n > MAX_IMAGE_BYTES {
                return self.take(n).map(|_| 0);
            }
            self.bytes.extend_from_slice(&buf[..n]);
            self.r.consume(n);
            if ff {
                self.byte()?;
                let m = self.marker()?;
                if m != 0x00 && !(0xD0..=0xD7).contains(&m) {
                    return Ok(m);
                }
            }
        }
    }
}

impl<R: BufRead + Send + 'static> DecodedFrames for StillFrames<R> {
    fn read_frame(&mut self, f: &mut DecodedFrame) -> Result<bool> {
        self.bytes.clear();
        // A clean end only between images.
        let first = loop {
            match self.r.fill_buf() {
                Ok([]) => return Ok(false),
                Ok(b) => break b[0],
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(Error::new(format!("{}: cannot read: {e}", self.what))),
            }
        };
        let name = format!("{}#{:06}", self.what, self.frames);
        match first {
            0x89 => {
                self.take(8)?;
                if self.bytes != b"\x89PNG\r\n\x1a\n" {
                    return Err(Error::new(format!("{name}: not a PNG signature")));
                }
                self.png()?;
            }
            0xFF => {
                self.take(2)?;
                if self.bytes != [0xFF, 0xD8] {
                    return Err(Error::new(format!("{name}: not a JPEG start-of-image")));
                }
                self.jpeg()?;
            }
            b => {
                return Err(Error::new(format!(
                    "{name}: byte {b:#04x} where the next JPEG or PNG image should start"
                )))
            }
        }
        self.frames += 1;
        let (rgb, w, h) = preprocess::decode_rgb8_bytes(Path::new(&name), &self.bytes)?;
        f.rgb.clear();
        f.rgb.extend_from_slice(&rgb);
        f.width = w;
        f.height = h;
        f.timestamp = None;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u32, h: u32, seed: u8) -> Vec<u8> {
        let px: Vec<u8> = (0..w * h * 3).map(|i| (i as u8).wrapping_mul(37).wrapping_add(seed)).collect();
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode(&px, w, h, image::ExtendedColorType::Rgb8)
            .unwrap();
        out
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let px: Vec<u8> = (0..w * h * 3).map(|i| (i * 7) as u8).collect();
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(&px, w, h, image::ExtendedColorType::Rgb8)
            .unwrap();
        out
    }
    use image::ImageEncoder as _;

    /// A JPEG with an APP segment holding `FF D9` (as an EXIF thumbnail does): the marker
    /// walk skips it where a byte search would cut the image short.
    fn jpeg_with_thumbnail(w: u32, h: u32) -> Vec<u8> {
        let j = jpeg(w, h, 9);
        let thumb = [0xFF, 0xD8, 0xFF, 0xD9, 0x00, 0xFF];
        let mut app = vec![0xFF, 0xE1, 0, (thumb.len() + 2) as u8];
        app.extend_from_slice(&thumb);
        [&j[..2], &app[..], &j[2..]].concat()
    }

    #[test]
    fn back_to_back_images_split_where_each_ends() {
        let images = [jpeg(17, 9, 1), png(5, 4), jpeg_with_thumbnail(8, 8), jpeg(33, 20, 200)];
        let stream: Vec<u8> = images.concat();
        // A small buffer, so that markers and stuffed bytes straddle refills.
        let r = std::io::BufReader::with_capacity(7, std::io::Cursor::new(stream));
        let mut s = StillFrames::new(r, "test");
        let mut f = DecodedFrame::default();
        for (i, img) in images.iter().enumerate() {
            assert!(s.read_frame(&mut f).unwrap(), "image {i}");
            let (want, w, h) = preprocess::decode_rgb8_bytes(Path::new("x"), img).unwrap();
            assert_eq!((f.width, f.height), (w, h), "image {i}");
            assert!(f.rgb == want, "image {i}");
        }
        assert!(!s.read_frame(&mut f).unwrap(), "a clean end");
    }

    #[test]
    fn cut_and_foreign_streams() {
        let j = jpeg(16, 16, 3);
        let cut = [&j[..], &j[..j.len() - 3]].concat();
        let mut s = StillFrames::new(std::io::Cursor::new(cut), "pipe");
        let mut f = DecodedFrame::default();
        assert!(s.read_frame(&mut f).unwrap());
        let e = s.read_frame(&mut f).unwrap_err().to_string();
        assert!(e.starts_with("pipe: the stream ended mid-image (image 1"), "{e}");
        let junk = [&j[..], b"GIF89a"].concat();
        let mut s = StillFrames::new(std::io::Cursor::new(junk), "pipe");
        assert!(s.read_frame(&mut f).unwrap());
        let e = s.read_frame(&mut f).unwrap_err().to_string();
        assert!(e.contains("where the next JPEG or PNG image should start"), "{e}");
    }
}
