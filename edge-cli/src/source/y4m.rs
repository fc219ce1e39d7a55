//! YUV4MPEG2 streams (`ffmpeg ... -f yuv4mpegpipe -`, GStreamer's `y4menc`), parsed by the
//! `y4m` crate and converted to RGB here: 8-bit 4:2:0 (any chroma siting: each chroma sample
//! covers its 2x2 pixels, as ffmpeg's default conversion does) and 4:4:4. The matrix is
//! BT.601 unless the header says `XCOLORSPACE=BT709` (or `XCOLORMATRIX=`); the range is limited
//! (16-235) unless it says `XCOLORRANGE=FULL`, the tag ffmpeg writes. Timestamps are the frame
//! number over the header's frame rate (`F`).

use super::decoded::{DecodedFrame, DecodedFrames};
use crate::error::{Error, Result};
use std::io::Read;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// The RGB matrix of the Y'CbCr samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Matrix {
    Bt601,
    Bt709,
}

/// Whether luma spans 16..235 (chroma 16..240) or the full 0..255.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Range {
    Limited,
    Full,
}

/// Chroma subsampling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Chroma {
    C420,
    C444,
}

/// Y'CbCr → RGB coefficients in the form `r = y' + rv·v'`, `g = y' + gu·u' + gv·v'`,
/// `b = y' + bu·u'`, with `y' = ys·(y − y0)` and `u' = cs·(u − 128)`.
#[derive(Debug, Clone, Copy)]
pub struct YuvToRgb {
    ys: f32,
    y0: f32,
    cs: f32,
    rv: f32,
    gu: f32,
    gv: f32,
    bu: f32,
}

impl YuvToRgb {
    pub fn new(m: Matrix, r: Range) -> Self {
        let (kr, kb) = match m {
            Matrix::Bt601 => (0.299f32, 0.114f32),
            Matrix::Bt709 => (0.2126, 0.0722),
        };
        let kg = 1.0 - kr - kb;
        let (ys, y0, cs) = match r {
            Range::Limited => (255.0 / 219.0, 16.0, 255.0 / 224.0),
            Range::Full => (1.0, 0.0, 1.0),
        };
        YuvToRgb {
            ys,
            y0,
            cs,
            rv: 2.0 * (1.0 - kr),
            gu: -2.0 * kb * (1.0 - kb) / kg,
            gv: -2.0 * kr * (1.0 - kr) / kg,
            bu: 2.0 * (1.0 - kb),
        }
    }

    #[inline]
    pub fn pixel(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let y = self.ys * (y as f32 - self.y0);
        let u = self.cs * (u as f32 - 128.0);
        let v = self.cs * (v as f32 - 128.0);
        let q = |x: f32| x.round().clamp(0.0, 255.0) as u8;
        [q(y + self.rv * v), q(y + self.gu * u + self.gv * v), q(y + self.bu * u)]
    }

    /// Converts planar Y'CbCr (`w x h` luma, chroma per `c`) to RGB (HWC) in `rgb`.
    #[allow(clippy::too_many_arguments)]
    pub fn convert(&self, c: Chroma, w: usize, h: usize, yp: &[u8], up: &[u8], vp: &[u8], rgb: &mut [u8]) {
        let cw = match c {
            Chroma::C420 => w.div_ceil(2),
            Chroma::C444 => w,
        };
        for row in 0..h {
            let crow = match c {
                Chroma::C420 => row / 2,
                Chroma::C444 => row,
            };
            let ys = &yp[row * w..(row + 1) * w];
            let us = &up[crow * cw..(crow + 1) * cw];
            let vs = &vp[crow * cw..(crow + 1) * cw];
            let out = &mut rgb[row * w * 3..(row + 1) * w * 3];
            for (x, px) in out.chunks_exact_mut(3).enumerate() {
                let cx = match c {
                    Chroma::C420 => x / 2,
                    Chroma::C444 => x,
                };
                px.copy_from_slice(&self.pixel(ys[x], us[cx], vs[cx]));
            }
        }
    }
}

/// Counts the bytes read, so that an end inside a frame (which the `y4m` crate reports as a
/// plain end of file) is told apart from an end between frames. The count is shared because
/// the decoder owns the reader.
struct Counting<R> {
    inner: R,
    bytes: Arc<AtomicU64>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

/// The header's `X` tags this reader honours: (matrix, range).
fn header_tags(raw: &[u8]) -> std::result::Result<(Matrix, Range), String> {
    let mut m = Matrix::Bt601;
    let mut r = Range::Limited;
    for p in raw.split(|&b| b == b' ').filter(|p| p.first() == Some(&b'X')) {
        let p = String::from_utf8_lossy(&p[1..]).to_ascii_uppercase();
        let Some((k, v)) = p.split_once('=') else { continue };
        match k {
            "COLORRANGE" => {
                r = match v {
                    "FULL" => Range::Full,
                    "LIMITED" => Range::Limited,
                    _ => return Err(format!("XCOLORRANGE={v} is neither FULL nor LIMITED")),
                }
            }
            "COLORSPACE" | "COLORMATRIX" => {
                m = match v.replace(['.', '_', '-'], "").as_str() {
                    "BT601" | "601" | "BT470BG" | "SMPTE170M" => Matrix::Bt601,
                    "BT709" | "709" => Matrix::Bt709,
                    _ => return Err(format!("X{k}={v}: only BT601 and BT709 are supported")),
                }
            }
            _ => {}
        }
    }
    Ok((m, r))
}

/// A YUV4MPEG2 stream's frames, as RGB.
pub struct Y4mFrames<R: Read> {
    dec: y4m::Decoder<Counting<R>>,
    what: String,
    chroma: Chroma,
    conv: YuvToRgb,
    /// The header's frame rate, frames per second as num / den.
    frame_rate: Option<(u64, u64)>,
    frames: u64,
    bytes: Arc<AtomicU64>,
    /// Bytes read when the last frame (or the header) was complete.
    at_frame_end: u64,
}

/// What the header says, for notes.
#[derive(Debug, Clone, Copy)]
pub struct Y4mInfo {
    pub width: usize,
    pub height: usize,
    pub chroma: Chroma,
    pub matrix: Matrix,
    pub range: Range,
}

impl<R: Read> Y4mFrames<R> {
    /// Reads the stream header; `what` names the stream in errors ("stdin").
    pub fn open(reader: R, what: &str) -> Result<(Self, Y4mInfo)> {
        let bad = |m: String| Error::new(format!("{what}: YUV4MPEG2 header: {m}"));
        let bytes = Arc::new(AtomicU64::new(0));
        let counting = Counting { inner: reader, bytes: Arc::clone(&bytes) };
        let dec = y4m::Decoder::new(counting).map_err(|e| {
            bad(match e {
                y4m::Error::UnknownColorspace => "unknown colorspace (C tag)".into(),
                y4m::Error::OutOfMemory => "frames larger than 1 GiB".into(),
                y4m::Error::EOF => "the stream ends inside the header".into(),
                y4m::Error::ParseError(_) => "not a valid header (W, H, F, C tags)".into(),
                e => format!("{e}"),
            })
        })?;
        use y4m::Colorspace as C;
        let chroma = match dec.get_colorspace() {
            C::C420 | C::C420jpeg | C::C420paldv | C::C420mpeg2 => Chroma::C420,
            C::C444 => Chroma::C444,
            c => return Err(bad(format!("colorspace {c:?} is not supported (8-bit 4:2:0 or 4:4:4 only)"))),
        };
        let (matrix, range) = header_tags(dec.get_raw_params()).map_err(bad)?;
        let fr = dec.get_framerate();
        let frame_rate = (fr.num > 0 && fr.den > 0).then_some((fr.num as u64, fr.den as u64));
        let info = Y4mInfo {
            width: dec.get_width(),
            height: dec.get_height(),
            chroma,
            matrix,
            range,
        };
        let at_frame_end = bytes.load(Ordering::Relaxed);
        Ok((
            Y4mFrames {
                dec,
                what: what.to_string(),
                chroma,
                conv: YuvToRgb::new(matrix, range),
                frame_rate,
                frames: 0,
                bytes,
                at_frame_end,
            },
            info,
        ))
    }
}

impl<R: Read + Send + 'static> DecodedFrames for Y4mFrames<R> {
    fn read_frame(&mut self, f: &mut DecodedFrame) -> Result<bool> {
        let (w, h) = (self.dec.get_width(), self.dec.get_height());
        let n = self.frames;
        let header = format!("{w}x{h} {:?}", self.chroma);
        match self.dec.read_frame() {
            Ok(fr) => {
                f.rgb.resize(w * h * 3, 0);
                let (yp, up, vp) = (fr.get_y_plane(), fr.get_u_plane(), fr.get_v_plane());
                self.conv.convert(self.chroma, w, h, yp, up, vp, &mut f.rgb);
            }
            Err(y4m::Error::EOF) if self.bytes.load(Ordering::Relaxed) == self.at_frame_end => {
                return Ok(false)
            }
            Err(y4m::Error::EOF) => {
                let got = self.bytes.load(Ordering::Relaxed) - self.at_frame_end;
                return Err(Error::new(format!(
                    "{}: the stream ended mid-frame (frame {n}: {got} bytes of a {header} frame)",
                    self.what
                )));
            }
            Err(y4m::Error::ParseError(_)) => {
                return Err(Error::new(format!(
                    "{}: frame {n} does not start with FRAME where the header's {header} says it should: the header does not match the data",
                    self.what
                )))
            }
            Err(e) => return Err(Error::new(format!("{}: frame {n}: {e}", self.what))),
        }
        f.width = w;
        f.height = h;
        f.timestamp = self.frame_rate.map(|(num, den)| (n * den) as f64 / num as f64);
        self.frames += 1;
        self.at_frame_end = self.bytes.load(Ordering::Relaxed);
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_colours() {
        // Limited-range BT.601 white, black, red (Y 81, Cb 90, Cr 240), full-range grey.
        let c = YuvToRgb::new(Matrix::Bt601, Range::Limited);
        assert_eq!(c.pixel(235, 128, 128), [255, 255, 255]);
        assert_eq!(c.pixel(16, 128, 128), [0, 0, 0]);
        let [r, g, b] = c.pixel(81, 90, 240); // 8-bit rounded samples: to within a level
        assert!(r >= 254 && g <= 1 && b <= 1, "{r} {g} {b}");
        // BT.709 limited red: Y 63, Cb 102, Cr 240 (8-bit rounded, so to within a level).
        let c = YuvToRgb::new(Matrix::Bt709, Range::Limited);
        let [r, g, b] = c.pixel(63, 102, 240);
        assert!(r >= 254 && g <= 1 && b <= 1, "{r} {g} {b}");
        // The BT.601 matrix on the same samples is visibly different.
        let c601 = YuvToRgb::new(Matrix::Bt601, Range::Limited);
        assert!(c601.pixel(63, 102, 240)[0] < 240);
        let c = YuvToRgb::new(Matrix::Bt601, Range::Full);
        assert_eq!(c.pixel(77, 128, 128), [77, 77, 77]);
        // Full-range BT.601 red: Y 76, Cb 85, Cr 255 (to within rounding).
        let [r, g, b] = c.pixel(76, 85, 255);
        assert!(r >= 253 && g <= 1 && b <= 1, "{r} {g} {b}");
    }

    #[test]
    fn header_tags_read() {
        assert_eq!(header_tags(b"W4 H2 F25:1 C420jpeg").unwrap(), (Matrix::Bt601, Range::Limited));
        assert_eq!(header_tags(b"W4 H2 XCOLORRANGE=FULL").unwrap(), (Matrix::Bt601, Range::Full));
        assert_eq!(header_tags(b"W4 XCOLORSPACE=BT709 XCOLORRANGE=LIMITED").unwrap(), (Matrix::Bt709, Range::Limited));
        assert!(header_tags(b"W4 XCOLORRANGE=HALF").is_err());
        assert!(header_tags(b"W4 XCOLORSPACE=BT2020").is_err());
    }

    fn stream(header: &str, frames: &[&[u8]]) -> Vec<u8> {
        let mut v = format!("{header}\n").into_bytes();
        for f in frames {
            v.extend_from_slice(b"FRAME\n");
            v.extend_from_slice(f);
        }
        v
    }

    #[test]
    fn frames_ends_and_lies() {
        // 2x2 4:2:0: 4 luma + 1 + 1 chroma bytes a frame.
        let f0: &[u8] = &[235, 235, 16, 16, 128, 128];
        let s = stream("YUV4MPEG2 W2 H2 F10:1 C420jpeg", &[f0, f0]);
        let (mut y, info) = Y4mFrames::open(std::io::Cursor::new(s.clone()), "test").unwrap();
        assert_eq!((info.width, info.height, info.chroma), (2, 2, Chroma::C420));
        let mut f = DecodedFrame::default();
        assert!(y.read_frame(&mut f).unwrap());
        assert_eq!(f.rgb, [255, 255, 255, 255, 255, 255, 0, 0, 0, 0, 0, 0]);
        assert!(y.read_frame(&mut f).unwrap());
        assert_eq!(f.timestamp, Some(0.1));
        assert!(!y.read_frame(&mut f).unwrap(), "a clean end");
        // Cut inside the second frame.
        let (mut y, _) = Y4mFrames::open(std::io::Cursor::new(s[..s.len() - 2].to_vec()), "test").unwrap();
        assert!(y.read_frame(&mut f).unwrap());
        let e = y.read_frame(&mut f).unwrap_err().to_string();
        assert!(e.contains("test: the stream ended mid-frame (frame 1"), "{e}");
        // A header that claims 4:4:4 for 4:2:0 data: the second FRAME is not where it says.
        let lie = stream("YUV4MPEG2 W2 H2 F10:1 C444", &[f0, f0, f0]);
        let (mut y, _) = Y4mFrames::open(std::io::Cursor::new(lie), "test").unwrap();
        assert!(y.read_frame(&mut f).unwrap());
        let e = y.read_frame(&mut f).unwrap_err().to_string();
        assert!(e.contains("the header does not match the data"), "{e}");
        // Unsupported and broken headers.
        let e = Y4mFrames::open(std::io::Cursor::new(stream("YUV4MPEG2 W2 H2 C422", &[])), "stdin").err().unwrap();
        assert!(e.to_string().contains("stdin: YUV4MPEG2 header: colorspace C422 is not supported"), "{e}");
        let e = Y4mFrames::open(std::io::Cursor::new(b"YUV4MPEG2 W2".to_vec()), "stdin").err().unwrap();
        assert!(e.to_string().contains("ends inside the header"), "{e}");
    }
}
