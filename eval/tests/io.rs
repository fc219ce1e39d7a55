//! Readers: PLY (ascii, binary LE/BE) and PCD (ascii, binary, binary_compressed) round trips
//! against independent writers, the LZF decoder, `.npy`, and exact error messages.
#![allow(clippy::needless_range_loop, clippy::manual_is_multiple_of)]

mod common;
use common::*;
use ivggt_eval::cloud_io::{parse_cloud, read_cloud, write_ply_binary};
use ivggt_eval::lzf;
use ivggt_eval::npy::{parse_npy, read_npy, write_npy_f32};

fn sample_points() -> Vec<[f64; 3]> {
    let mut rng = Rng::new(7);
    // Repetitive values so the LZF writer emits back-references, plus random ones.
    let mut v: Vec<[f64; 3]> = (0..300).map(|i| [(i % 10) as f64 * 0.5, 1.25, -(i / 10) as f64]).collect();
    v.extend((0..200).map(|_| [rng.range(-5.0, 5.0), rng.range(-5.0, 5.0), rng.range(-5.0, 5.0)]));
    f32ify(&v)
}

fn same_f32(a: &[f64; 3], b: &[f64; 3]) -> bool {
    (0..3).all(|k| a[k] as f32 == b[k] as f32)
}

#[test]
fn ply_round_trips_all_formats() {
    let pts = sample_points();
    for fmt in ["ascii", "binary_little_endian", "binary_big_endian"] {
        let got = parse_cloud(&ply_bytes(&pts, fmt, None)).unwrap_or_else(|e| panic!("{fmt}: {e}"));
        assert_eq!(got.len(), pts.len(), "{fmt}");
        for (i, (a, b)) in got.iter().zip(&pts).enumerate() {
            // Binary stores f32 exactly; ascii holds f32's shortest decimal, which the reader
            // parses as f64, so it equals the f32 value once rounded back to f32.
            assert!(same_f32(a, b), "{fmt}: point {i}: {a:?} vs {b:?}");
        }
    }
}

#[test]
fn ply_writer_matches_reader_and_run_layout() {
    let d = tmpdir("plyw");
    let pts = sample_points();
    let p = d.join("cloud.ply");
    write_ply_binary(&p, &pts, Some(&vec![[1, 2, 3]; pts.len()])).unwrap();
    assert_eq!(read_cloud(&p).unwrap(), pts);
    let head = std::fs::read(&p).unwrap();
    let text = String::from_utf8_lossy(&head[..200]);
    assert!(text.contains("format binary_little_endian 1.0\nelement vertex 500\nproperty float x"));
    assert!(text.contains("property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"));
}

#[test]
fn pcd_round_trips_all_formats() {
    let pts = sample_points();
    for data in ["ascii", "binary", "binary_compressed"] {
        let got = parse_cloud(&pcd_bytes(&pts, data)).unwrap_or_else(|e| panic!("{data}: {e}"));
        assert_eq!(got.len(), pts.len(), "{data}");
        for (i, (a, b)) in got.iter().zip(&pts).enumerate() {
            assert!(same_f32(a, b), "{data}: point {i}: {a:?} vs {b:?}");
            if data != "ascii" {
                assert_eq!(a, b, "{data}: point {i}");
            }
        }
    }
}

#[test]
fn fixture_compressor_really_uses_back_references() {
    // Guard for the test above: a compressor emitting only literals would not exercise the
    // back-reference path of the decoder.
    let raw: Vec<u8> = (0..2000u32).map(|i| (i % 7) as u8).collect();
    let c = lzf_compress(&raw);
    assert!(c.len() < raw.len() / 10, "compressed {} of {}", c.len(), raw.len());
    assert_eq!(lzf::decompress(&c, raw.len()).unwrap(), raw);
}

#[test]
fn lzf_known_stream() {
    // "abc" literal, then a back-reference of length 5 at offset 3 (overlapping copy):
    // ctrl = ((5-2) << 5) | ((3-1) >> 8) = 0x60, low byte 2.
    let stream = [2u8, b'a', b'b', b'c', 0x60, 2];
    assert_eq!(lzf::decompress(&stream, 8).unwrap(), b"abcabcab");
    assert_eq!(
        lzf::decompress(&stream, 9).unwrap_err(),
        "LZF data expands to 8 bytes, header declares 9"
    );
    assert_eq!(
        lzf::decompress(&[0x60, 2], 5).unwrap_err(),
        "LZF back-reference 3 bytes back at output offset 0 points before the start"
    );
    assert_eq!(
        lzf::decompress(&[5u8, 1, 2], 6).unwrap_err(),
        "LZF literal run of 6 bytes at input offset 0 passes the end of the data"
    );
}

#[test]
fn truncated_ply_names_file_and_counts() {
    let d = tmpdir("trunc");
    let pts: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 0.0, 0.0]).collect();
    for fmt in ["ascii", "binary_little_endian"] {
        let p = d.join("gt.ply");
        write(&p, &ply_bytes(&pts, fmt, Some(1000)));
        let e = read_cloud(&p).unwrap_err().to_string();
        assert_eq!(e, format!("{}: header declares 1000 vertices but the file ends after 10", p.display()), "{fmt}");
    }
}

#[test]
fn truncated_pcd_names_counts() {
    let pts: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 1.0, 2.0]).collect();
    let mut b = pcd_bytes(&pts, "binary");
    b.truncate(b.len() - 16 * 4); // drop 4 of 10 records
    assert_eq!(parse_cloud(&b).unwrap_err(), "header declares 10 points but the file ends after 6");
    let mut c = pcd_bytes(&pts, "binary_compressed");
    c.truncate(c.len() - 3);
    let e = parse_cloud(&c).unwrap_err();
    assert!(e.starts_with("binary_compressed header declares "), "{e}");
    assert!(e.contains("compressed bytes but the file ends after"), "{e}");
}

#[test]
fn garbage_is_rejected() {
    assert_eq!(
        parse_cloud(b"hello world").unwrap_err(),
        "not a PLY or PCD point cloud (no 'ply' magic and no PCD header)"
    );
    assert_eq!(
        parse_cloud(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n").unwrap_err(),
        "vertex element lacks scalar x, y and z properties"
    );
    assert_eq!(parse_cloud(b"ply\nformat ascii 1.0\n").unwrap_err(), "header has no 'end_header' line");
}

#[test]
fn npy_round_trip_and_errors() {
    let d = tmpdir("npy");
    let p = d.join("a.npy");
    let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
    write_npy_f32(&p, &[2, 4, 3], &data).unwrap();
    let a = read_npy(&p).unwrap();
    assert_eq!(a.shape, vec![2, 4, 3]);
    assert_eq!(a.data, data);
    // numpy requires the header (magic + length + dict) to be a multiple of 64 bytes.
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!((bytes.len() - 24 * 4) % 64, 0);

    // A big-endian float64 file written by hand.
    let mut h = b"{'descr': '>f8', 'fortran_order': False, 'shape': (3,), }".to_vec();
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(b' ');
    }
    h.push(b'\n');
    let mut f = b"\x93NUMPY\x01\x00".to_vec();
    f.extend_from_slice(&(h.len() as u16).to_le_bytes());
    f.extend_from_slice(&h);
    for v in [1.5f64, -2.0, 1e3] {
        f.extend_from_slice(&v.to_be_bytes());
    }
    assert_eq!(parse_npy(&f).unwrap().data, vec![1.5, -2.0, 1000.0]);
    f.truncate(f.len() - 8);
    assert_eq!(parse_npy(&f).unwrap_err(), "header declares 3 elements of >f8 but the file ends after 2");
    assert_eq!(parse_npy(b"PK\x03\x04zipzipzip").unwrap_err(), "not a .npy file (missing \\x93NUMPY magic)");
}

#[test]
fn ply_with_leading_element_double_coords_and_vertex_lists() {
    // A binary big-endian file whose vertex element comes second and carries a list.
    let mut b = b"ply\nformat binary_big_endian 1.0\nelement camera 2\nproperty float k\nproperty list uchar float dist\nelement vertex 2\nproperty uchar flag\nproperty double x\nproperty list ushort int adj\nproperty double y\nproperty double z\nend_header\n".to_vec();
    for (k, n) in [(1.5f32, 2u8), (2.5, 0)] {
        b.extend_from_slice(&k.to_be_bytes());
        b.push(n);
        for i in 0..n {
            b.extend_from_slice(&(i as f32).to_be_bytes());
        }
    }
    for (x, y, z, adj) in [(0.1f64, 0.2f64, 0.3f64, 3u16), (-1.0, -2.0, -3.0, 0)] {
        b.push(7);
        b.extend_from_slice(&x.to_be_bytes());
        b.extend_from_slice(&adj.to_be_bytes());
        for i in 0..adj {
            b.extend_from_slice(&(i as i32).to_be_bytes());
        }
        b.extend_from_slice(&y.to_be_bytes());
        b.extend_from_slice(&z.to_be_bytes());
    }
    assert_eq!(parse_cloud(&b).unwrap(), vec![[0.1, 0.2, 0.3], [-1.0, -2.0, -3.0]]);
    // The same content in ascii.
    let a = b"ply\nformat ascii 1.0\nelement camera 2\nproperty float k\nproperty list uchar float dist\nelement vertex 2\nproperty uchar flag\nproperty double x\nproperty list ushort int adj\nproperty double y\nproperty double z\nend_header\n1.5 2 0 1\n2.5 0\n7 0.1 3 0 1 2 0.2 0.3\n7 -1 0 -2 -3\n";
    assert_eq!(parse_cloud(a).unwrap(), vec![[0.1, 0.2, 0.3], [-1.0, -2.0, -3.0]]);
}

#[test]
fn pcd_nan_points_are_kept_for_the_caller() {
    // Organised PCL clouds mark missing points with NaN; the reader returns them and the
    // pipeline rejects or drops them (see `filter::validate`).
    let b = b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA ascii\n1 2 3\nnan nan nan\n4 5 6\n7 8 9\n";
    let p = parse_cloud(b).unwrap();
    assert_eq!(p.len(), 4);
    assert!(p[1].iter().all(|c| c.is_nan()) && p[3] == [7.0, 8.0, 9.0]);
}

#[test]
fn readers_never_panic_on_truncated_or_corrupted_files() {
    // Every prefix, and single-byte corruptions at many offsets, of every fixture format must
    // give Ok or Err, never a panic (the test harness would report one).
    let pts = f32ify(&(0..40).map(|i| [i as f64 * 0.1, (i % 3) as f64, -(i as f64)]).collect::<Vec<_>>());
    let mut files = vec![
        ply_bytes(&pts, "ascii", None),
        ply_bytes(&pts, "binary_little_endian", None),
        ply_bytes(&pts, "binary_big_endian", None),
        pcd_bytes(&pts, "ascii"),
        pcd_bytes(&pts, "binary"),
        pcd_bytes(&pts, "binary_compressed"),
    ];
    let d = tmpdir("fuzz");
    let np = d.join("a.npy");
    write_npy_f32(&np, &[4, 5], &[1.0; 20]).unwrap();
    let npy = std::fs::read(&np).unwrap();
    for n in 0..npy.len() {
        let _ = parse_npy(&npy[..n]);
    }
    let mut rng = Rng::new(99);
    for f in files.drain(..) {
        for n in 0..f.len() {
            let _ = parse_cloud(&f[..n]);
        }
        for _ in 0..300 {
            let mut g = f.clone();
            let at = (rng.u64() % g.len() as u64) as usize;
            g[at] = rng.u64() as u8;
            let _ = parse_cloud(&g);
        }
    }
    for _ in 0..300 {
        let mut g = npy.clone();
        let at = (rng.u64() % g.len() as u64) as usize;
        g[at] = rng.u64() as u8;
        let _ = parse_npy(&g);
    }
}

#[test]
fn absurd_declared_sizes_fail_fast_without_huge_allocations() {
    let pts = [[1.0, 2.0, 3.0]];
    let n = 1_000_000_000_000_000usize;
    assert_eq!(
        parse_cloud(&ply_bytes(&pts, "binary_little_endian", Some(n))).unwrap_err(),
        format!("header declares {n} vertices but the file ends after 1")
    );
    assert_eq!(
        parse_cloud(&ply_bytes(&pts, "ascii", Some(n))).unwrap_err(),
        format!("header declares {n} vertices but the file ends after 1")
    );
    // binary_compressed whose size header claims 4 GiB of output from 10 bytes.
    let mut b = b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 357913941\nHEIGHT 1\nPOINTS 357913941\nDATA binary_compressed\n".to_vec();
    b.extend_from_slice(&10u32.to_le_bytes());
    b.extend_from_slice(&(357913941u32 * 12).to_le_bytes());
    b.extend_from_slice(&[0u8; 10]);
    assert_eq!(
        parse_cloud(&b).unwrap_err(),
        "binary_compressed data declares 4294967292 uncompressed bytes from only 10 compressed bytes"
    );
}
