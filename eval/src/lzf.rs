//! LZF decompression, for PCD `binary_compressed` data (PCL compresses with liblzf).
//!
//! Hand-written rather than a dependency: the `lzf` crate binds the C library (a C toolchain
//! in the build for ~30 lines of logic), and the format is tiny and fully specified by liblzf's
//! `lzf_d.c`: a stream of chunks, each starting with a control byte `c`:
//! * `c < 32`: a literal run of `c + 1` bytes copied from the input;
//! * otherwise a back-reference: length `(c >> 5) + 2` (if `c >> 5 == 7`, the next byte is added
//!   to the length), offset `((c & 0x1f) << 8) + next byte + 1` bytes back in the output.
//!   Overlapping copies (offset < length) repeat the most recent bytes, as in liblzf.

/// Decompresses `input`, which must expand to exactly `expected_len` bytes.
/// The error is a message without a file name.
pub fn decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, String> {
    let mut out: Vec<u8> = Vec::with_capacity(expected_len);
    let mut i = 0usize;
    while i < input.len() {
        let ctrl = input[i] as usize;
        i += 1;
        if ctrl < 32 {
            let run = ctrl + 1;
            if i + run > input.len() {
                return Err(format!("LZF literal run of {run} bytes at input offset {} passes the end of the data", i - 1));
            }
            if out.len() + run > expected_len {
                return Err(format!("LZF data expands past the declared {expected_len} bytes"));
            }
            out.extend_from_slice(&input[i..i + run]);
            i += run;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let b = *input.get(i).ok_or("LZF data ends inside a back-reference")? as usize;
                len += b;
                i += 1;
            }
            len += 2;
            let lo = *input.get(i).ok_or("LZF data ends inside a back-reference")? as usize;
            i += 1;
            let back = ((ctrl & 0x1f) << 8) + lo + 1;
            if back > out.len() {
                return Err(format!(
                    "LZF back-reference {back} bytes back at output offset {} points before the start",
                    out.len()
                ));
            }
            if out.len() + len > expected_len {
                return Err(format!("LZF data expands past the declared {expected_len} bytes"));
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != expected_len {
        return Err(format!("LZF data expands to {} bytes, header declares {expected_len}", out.len()));
    }
    Ok(out)
}
