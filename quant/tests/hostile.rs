//! Hostile and broken files: every one must give an error naming the file and the problem,
//! never a panic and never an out-of-bounds read.

mod common;
use common::*;
use ivggt_quant::*;
use std::path::Path;

fn open_err(path: &Path) -> String {
    let what = path.display().to_string();
    match no_panic(&what, || ModelFile::open(path)) {
        Ok(_) => panic!("{what} was accepted"),
        Err(e) => {
            let s = e.to_string();
            assert!(s.starts_with(&format!("{}: ", path.display())), "error does not name the file: {s}");
            s
        }
    }
}

fn expect(dir: &Path, name: &str, bytes: &[u8], msg: &str) {
    let p = write(dir, name, bytes);
    let e = open_err(&p);
    assert!(e.contains(msg), "{name}: expected `{msg}` in `{e}`");
}

/// Offsets to cut a file at: every byte of the first 64, then ~150 spread over the rest
/// (the tiny model's header is its first 116 kB), and the last bytes.
fn cuts(len: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..len.min(64)).collect();
    v.extend((64..len).step_by((len / 150).max(1)));
    v.extend(len.saturating_sub(3)..len);
    v
}

#[test]
fn truncated_safetensors_fail_cleanly() {
    let d = scratch("trunc_st");
    let full = std::fs::read(golden().join("tiny_model.safetensors")).unwrap();
    let p = d.join("cut.safetensors");
    for n in cuts(full.len()) {
        std::fs::write(&p, &full[..n]).unwrap();
        let e = open_err(&p);
        let ok = [
            "file is empty",
            "too short for a safetensors header (truncated?)",
            "neither a safetensors file nor a PyTorch zip checkpoint",
            "bytes follow the length prefix (truncated file?)",
            "but the data section has",
        ];
        assert!(ok.iter().any(|m| e.contains(m)), "cut at {n}: {e}");
    }
}

#[test]
fn truncated_pth_fail_cleanly() {
    let d = scratch("trunc_pth");
    let full = std::fs::read(golden().join("tiny_model.pth")).unwrap();
    let p = d.join("cut.pth");
    for n in cuts(full.len()).into_iter().skip(1) {
        std::fs::write(&p, &full[..n]).unwrap();
        let e = open_err(&p);
        let ok =
            ["not a readable zip archive (truncated?)", "neither a safetensors", "too short for a safetensors header"];
        assert!(ok.iter().any(|m| e.contains(m)), "cut at {n}: {e}");
    }
}

#[test]
fn corrupted_pth_bytes_fail_cleanly() {
    // Flip bytes all over the file, pickle and storages alike: an error or (for bytes inside
    // tensor data, which no checksum covers on the zero-copy path) a successful open.
    let d = scratch("flip_pth");
    let full = std::fs::read(golden().join("tiny_model.pth")).unwrap();
    let p = d.join("flip.pth");
    for i in (0..full.len()).step_by(29989).chain(0..64) {
        let mut b = full.clone();
        b[i] ^= 0x5a;
        std::fs::write(&p, &b).unwrap();
        let _ = no_panic(&format!("flip at {i}"), || ModelFile::open(&p));
    }
}

#[test]
fn lying_safetensors_headers() {
    let d = scratch("lying_st");
    let four = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    let hdr = |s: &str| raw_safetensors(s, &four);
    expect(&d, "empty.safetensors", b"", "empty.safetensors: file is empty");
    expect(&d, "short.safetensors", b"\x10\0\0", "file is 3 bytes, too short for a safetensors header (truncated?)");
    let mut big = hdr(r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#);
    big[..8].copy_from_slice(&1000u64.to_le_bytes());
    expect(&d, "long.safetensors", &big, "header claims 1000 bytes but only");
    big[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    expect(&d, "huge.safetensors", &big, "is implausible (more than 100000000 bytes)");
    expect(
        &d,
        "past_end.safetensors",
        &hdr(
            r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]},"b":{"dtype":"F32","shape":[200],"data_offsets":[100,900]}}"#,
        ),
        "past_end.safetensors: tensor `b` claims bytes 100..900 but the data section has 16 bytes",
    );
    expect(
        &d,
        "size.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,16]}}"#),
        "tensor `a` has shape [3] of F32 (12 bytes) but its offsets span 16 bytes",
    );
    expect(
        &d,
        "overflow.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[4611686018427387904, 8],"data_offsets":[0,16]}}"#),
        "tensor `a`: shape [4611686018427387904, 8] overflows",
    );
    expect(
        &d,
        "overlap.safetensors",
        &hdr(
            r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,12]},"b":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}}"#,
        ),
        "tensors `a` (bytes 0..12) and `b` (bytes 8..16) overlap",
    );
    expect(
        &d,
        "same.safetensors",
        &hdr(
            r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]},"b":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#,
        ),
        "tensors `a` (bytes 0..16) and `b` (bytes 0..16) overlap",
    );
    expect(
        &d,
        "gap.safetensors",
        &hdr(
            r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[12,16]}}"#,
        ),
        "bytes 4..12 of the data section belong to no tensor (before `b`)",
    );
    expect(
        &d,
        "trailing.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#),
        "the data section has 16 bytes but the tensors cover only 8 (trailing bytes)",
    );
    expect(
        &d,
        "backwards.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[0],"data_offsets":[16,0]}}"#),
        "tensor `a` has data_offsets [16, 0]: end before start",
    );
    expect(
        &d,
        "dtype.safetensors",
        &hdr(r#"{"a":{"dtype":"I64","shape":[2],"data_offsets":[0,16]}}"#),
        "dtype.safetensors: tensor `a` has dtype I64, which is not supported (F32, F16, BF16, or I8 with a scale)",
    );
    expect(
        &d,
        "weird_dtype.safetensors",
        &hdr(r#"{"a":{"dtype":"Q7","shape":[2],"data_offsets":[0,16]}}"#),
        "tensor `a` has dtype Q7, which is not supported",
    );
    expect(
        &d,
        "dupkey.safetensors",
        &hdr(
            r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]},"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#,
        ),
        "header is not a JSON object: key `a` appears twice",
    );
    expect(
        &d,
        "dupfield.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","dtype":"F16","shape":[4],"data_offsets":[0,16]}}"#),
        "tensor `a`: entry is not a JSON object: key `dtype` appears twice",
    );
    expect(&d, "json.safetensors", &hdr(r#"{"a": [1, 2"#), "header is not a JSON object");
    expect(&d, "notobj.safetensors", &hdr(r#"{"a": 5}"#), "tensor `a`: entry is not a JSON object");
    expect(
        &d,
        "noshape.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","data_offsets":[0,16]}}"#),
        "tensor `a`: missing or non-array `shape`",
    );
    expect(
        &d,
        "negshape.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[-4],"data_offsets":[0,16]}}"#),
        "tensor `a`: shape [-4] is not a list of sizes",
    );
    expect(
        &d,
        "offs.safetensors",
        &hdr(r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0]}}"#),
        "tensor `a`: data_offsets [0] is not a pair of offsets",
    );
    expect(
        &d,
        "meta.safetensors",
        &hdr(r#"{"__metadata__":{"config":5},"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#),
        "`__metadata__` entry `config` is not a string",
    );
    expect(
        &d,
        "badcfg.safetensors",
        &hdr(
            r#"{"__metadata__":{"config":"{\"patch_size\": 14}"},"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#,
        ),
        "badcfg.safetensors: configuration: invalid config JSON: missing field `embed_dim`",
    );
    expect(
        &d,
        "noscale.safetensors",
        &hdr(r#"{"a.weight":{"dtype":"I8","shape":[4,4],"data_offsets":[0,16]}}"#),
        "int8 tensor `a.weight` has no F32 `a.weight.scale` of shape [4]",
    );
    let mut utf = hdr(r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#);
    utf[12] = 0xff;
    expect(&d, "utf.safetensors", &utf, "header is not UTF-8 (byte 12)");
    expect(
        &d,
        "garbage.bin",
        b"hello world, not a model",
        "garbage.bin: neither a safetensors file nor a PyTorch zip checkpoint (starts with 68 65 6c 6c 6f 20 77 6f)",
    );
    expect(&d, "legacy.pt", b"\x80\x02\x8a\x0alZ\xfc\x9cF\xf9 j\xa8", "a legacy (non-zip) torch.save pickle");
    let e = open_err(&d.join("missing.safetensors"));
    assert!(e.contains("missing.safetensors: cannot open the file:"), "{e}");
}

#[test]
fn accepted_headers_are_accepted_by_the_reference_parser() {
    // Differential check on mutations of a valid header: whatever we accept, the reference
    // `safetensors` crate accepts too.
    let base = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F16","shape":[4],"data_offsets":[8,16]}}"#;
    let data = [0u8; 16];
    let mut accepted = 0;
    for i in 0..base.len() {
        for c in [b'0', b'1', b'8', b'9', b'[', b']', b',', b' ', b'"'] {
            let mut h = base.as_bytes().to_vec();
            h[i] = c;
            let Ok(h) = String::from_utf8(h) else { continue };
            let file = raw_safetensors(&h, &data);
            if ivggt_quant::header::parse(&file).is_ok() {
                accepted += 1;
                safetensors::SafeTensors::deserialize(&file).unwrap_or_else(|e| panic!("{h}: reference says {e}"));
            }
        }
    }
    assert!(accepted > 10, "{accepted}");
}

fn pth(d: &Path, name: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)]) -> std::path::PathBuf {
    write(d, name, &torch_zip(Some(pkl), storages, false))
}

fn expect_pth(d: &Path, name: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)], msg: &str) {
    let p = pth(d, name, pkl, storages);
    let e = open_err(&p);
    assert!(e.contains(msg), "{name}: expected `{msg}` in `{e}`");
}

#[test]
fn malicious_and_wrong_pickles() {
    let d = scratch("pickles");
    let s16 = vec![("0", f32_bytes(&[1.0, 2.0, 3.0, 4.0]))];
    // The classic: os.system("...") via REDUCE.
    let mut p = Pickle::new();
    p.global("os", "system").str("echo pwned").op(0x85).op(b'R');
    expect_pth(&d, "os.pth", &p.finish(), &s16, "os.pth: pickle global `os.system` is not allowed in a state dict");
    let mut p = Pickle::new();
    p.str("builtins").str("eval").op(0x93);
    expect_pth(&d, "eval.pth", &p.finish(), &s16, "pickle global `builtins.eval` is not allowed in a state dict");
    // A global hidden inside an otherwise fine state dict.
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("a").tensor("FloatStorage", "0", 4, 0, &[4], &[1]).str("b");
    p.global("subprocess", "Popen").op(b'u');
    expect_pth(&d, "hidden.pth", &p.finish(), &s16, "pickle global `subprocess.Popen` is not allowed in a state dict");
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b')').op(0x81);
    expect_pth(
        &d,
        "newobj.pth",
        &p.finish(),
        &s16,
        "pickle opcode NEWOBJ (0x81) at byte 28 is not used by a state dict",
    );
    let mut p = Pickle::new();
    p.op(b']');
    expect_pth(&d, "list.pth", &p.finish(), &s16, "the pickle holds a list, not a state dict (a dict of tensors)");
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("a").tensor("FloatStorage", "0", 4, 0, &[4], &[1]).str("n").int(3).op(b'u');
    expect_pth(&d, "int.pth", &p.finish(), &s16, "state dict entry `n` is an int, not a tensor");
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("epoch").int(3).op(b'u');
    expect_pth(
        &d,
        "nodict.pth",
        &p.finish(),
        &s16,
        "the pickle holds a dict with no tensors (keys [\"epoch\"]) and no `model` or `state_dict` entry",
    );
    let mut p = Pickle::new();
    p.op(b'}')
        .op(b'(')
        .str("a")
        .tensor("FloatStorage", "0", 4, 0, &[4], &[1])
        .str("a")
        .tensor("FloatStorage", "0", 4, 0, &[4], &[1])
        .op(b'u');
    expect_pth(&d, "dup.pth", &p.finish(), &s16, "state dict entry `a` appears twice");
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').int(7).tensor("FloatStorage", "0", 4, 0, &[4], &[1]).op(b'u');
    expect_pth(&d, "key.pth", &p.finish(), &s16, "a state dict key is an int, not a string");
    let mut p = Pickle::new();
    p.op(b'(').str("file").op(b't').op(b'Q');
    expect_pth(&d, "persid.pth", &p.finish(), &s16, "persistent id at byte 13 is not a torch storage reference");
    // Views that reach past their storage, and storages that lie about their size.
    expect_pth(
        &d,
        "view.pth",
        &one_tensor_pickle("w", "FloatStorage", 4, 2, &[2, 2], &[2, 1]),
        &s16,
        "view (offset 2, shape [2, 2], stride [2, 1]) reaches element 5 of storage `0` which has 4 elements",
    );
    expect_pth(
        &d,
        "stride.pth",
        &one_tensor_pickle("w", "FloatStorage", 4, 0, &[2, 2], &[2000000000, 1]),
        &s16,
        "reaches element 2000000001",
    );
    expect_pth(&d, "numel.pth", &one_tensor_pickle("w", "FloatStorage", 8, 0, &[8], &[1]), &s16,
        "numel.pth: storage `0` (zip entry `archive/data/0`) has 16 bytes but the pickle says 8 F32 elements (32 bytes)");
    expect_pth(
        &d,
        "rank.pth",
        &one_tensor_pickle("w", "FloatStorage", 4, 0, &[4, 1], &[1]),
        &s16,
        "shape [4, 1] and stride [1] differ in rank",
    );
    expect_pth(
        &d,
        "long.pth",
        &one_tensor_pickle("w", "LongStorage", 2, 0, &[2], &[1]),
        &s16,
        "long.pth: tensor `w` has dtype I64, which is not supported",
    );
    expect_pth(
        &d,
        "nostorage.pth",
        &one_tensor_pickle("w", "FloatStorage", 4, 0, &[4], &[1]),
        &[],
        "storage `0` of tensor `w`: zip entry `archive/data/0` is unreadable",
    );
    expect_pth(
        &d,
        "trunc.pth",
        &[0x80, 2, b'}', b'X', 0xff, 0xff, 0, 0, b'a'],
        &s16,
        "pickle is truncated: needs 65535 bytes at byte 8 but has 9",
    );
    expect_pth(&d, "nostop.pth", &[0x80, 2, b'}'], &s16, "pickle ends without STOP (truncated?)");
    expect_pth(&d, "empty_stack.pth", &[0x80, 2, b'u', b'.'], &s16, "pickle SETITEMS at byte 2 without a MARK");
    expect_pth(&d, "get.pth", &[0x80, 2, b'h', 9, b'.'], &s16, "pickle GET at byte 2 of unset memo 9");
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("w").op(0x8a).op(9).op(b'u');
    p.0.extend_from_slice(&[0; 9]);
    expect_pth(&d, "wide.pth", &p.finish(), &s16, "pickle integer at byte 10 is wider than 64 bits");

    // Sizes that would overflow, and keys that are not torch's.
    let mut p = Pickle::new();
    p.op(b'(').str("storage").global("torch", "FloatStorage").str("0").str("cpu");
    p.op(0x8a).op(8).0.extend_from_slice(&(1u64 << 62).to_le_bytes());
    p.op(b't').op(b'Q');
    expect_pth(&d, "overflow.pth", &p.finish(), &s16, "storage size 4611686018427387904 at byte 60 overflows");
    let mut p = Pickle::new();
    p.op(b'(')
        .str("storage")
        .global("torch", "FloatStorage")
        .str("../../etc/passwd")
        .str("cpu")
        .int(4)
        .op(b't')
        .op(b'Q');
    expect_pth(&d, "key.pth", &p.finish(), &s16, "has an implausible storage key");
    let mut p = Pickle::new();
    p.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
    for _ in 0..9 {
        p.int(0);
    }
    p.op(b't').op(b'R');
    expect_pth(&d, "args.pth", &p.finish(), &s16, "with 9 arguments");

    let ok = pth(&d, "ok.pth", &one_tensor_pickle("w", "FloatStorage", 4, 1, &[3], &[1]), &s16);
    let m = ModelFile::open(&ok).unwrap();
    assert_eq!(m.to_f32("w").unwrap(), vec![2.0, 3.0, 4.0]);
}

#[test]
fn broken_zips() {
    let d = scratch("zips");
    let s16 = vec![("0", f32_bytes(&[1.0, 2.0, 3.0, 4.0]))];
    expect(
        &d,
        "nopkl.pth",
        &torch_zip(None, &s16, false),
        "nopkl.pth: zip has no `data.pkl`: not a torch.save checkpoint",
    );
    // A deflated storage whose CRC no longer matches.
    let mut z = torch_zip(
        Some(&one_tensor_pickle("w", "FloatStorage", 64, 0, &[64], &[1])),
        &[("0", f32_bytes(&[0.5; 64]))],
        true,
    );
    let at = z.windows(14).position(|w| w == b"archive/data/0").unwrap() + 14 + 3;
    z[at] ^= 0xff;
    expect(&d, "crc.pth", &z, "crc.pth: storage `0` (zip entry `archive/data/0`)");
    // A stored storage is borrowed unread at open; `verify` (and so `convert`) checks its CRC.
    let mut z = torch_zip(
        Some(&one_tensor_pickle("w", "FloatStorage", 64, 0, &[64], &[1])),
        &[("0", f32_bytes(&[0.5; 64]))],
        false,
    );
    let at = z.windows(14).position(|w| w == b"archive/data/0").unwrap() + 14 + 3;
    z[at] ^= 0xff;
    let p = write(&d, "stored_crc.pth", &z);
    let m = ModelFile::open(&p).unwrap();
    let e = m.verify().unwrap_err().to_string();
    assert!(e.contains("stored_crc.pth: zip entry `archive/data/0` is corrupt: CRC-32"), "{e}");
    let e = convert(&p, &d.join("out"), TargetDtype::F16).unwrap_err().to_string();
    assert!(e.contains("is corrupt: CRC-32"), "{e}");
    ModelFile::open(&golden().join("tiny_model.pth")).unwrap().verify().unwrap();
    // Big-endian checkpoints are refused rather than misread.
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        use std::io::Write;
        let mut w = zip::ZipWriter::new(&mut buf);
        let o = zip::write::SimpleFileOptions::default();
        w.start_file("x/data.pkl", o).unwrap();
        w.write_all(&one_tensor_pickle("w", "FloatStorage", 4, 0, &[4], &[1])).unwrap();
        w.start_file("x/byteorder", o).unwrap();
        w.write_all(b"big").unwrap();
        w.finish().unwrap();
    }
    expect(&d, "big.pth", &buf.into_inner(), "checkpoint byte order is `big`; only little-endian checkpoints are read");
}

#[test]
fn truncated_pickles_at_every_byte() {
    let p = std::fs::read(golden().join("tiny_model.pth")).unwrap();
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(&p[..])).unwrap();
    let mut pkl = Vec::new();
    std::io::Read::read_to_end(&mut z.by_name("tiny_model/data.pkl").unwrap(), &mut pkl).unwrap();
    let sd = pickle::read_state_dict(&pkl).unwrap();
    assert_eq!(sd.tensors.len(), 1095);
    for n in (0..pkl.len()).step_by(97).chain(0..300).chain(pkl.len() - 50..pkl.len()) {
        let r = no_panic(&format!("pickle cut at {n}"), || pickle::read_state_dict(&pkl[..n]));
        let e = r.unwrap_err();
        assert!(e.contains("truncated") || e.contains("without") || e.contains("empty stack"), "cut at {n}: {e}");
    }
}

#[test]
fn fuzz_seeds_are_accepted() {
    let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds");
    for e in std::fs::read_dir(seeds.join("safetensors_header")).unwrap() {
        let b = std::fs::read(e.unwrap().path()).unwrap();
        header::parse(&b).unwrap();
    }
    for e in std::fs::read_dir(seeds.join("pickle")).unwrap() {
        let p = e.unwrap().path();
        let sd =
            pickle::read_state_dict(&std::fs::read(&p).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(!sd.tensors.is_empty());
    }
}

#[test]
fn fuzz_model_file_seeds_open() {
    let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds/model_file");
    for e in std::fs::read_dir(seeds).unwrap() {
        let p = e.unwrap().path();
        let m = ModelFile::open(&p).unwrap_or_else(|e| panic!("{e}"));
        assert!(!m.is_empty(), "{}", p.display());
    }
}

#[test]
fn fuzz_finds_stay_fixed() {
    // Found by the safetensors_header target: a tensor named twice, the first entry malformed.
    // serde_json's map keeps the last entry; the reference parser fails on the first.
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz-duplicate-key.safetensors");
    let e = open_err(&p);
    assert!(e.contains("header is not a JSON object: key `b` appears twice"), "{e}");
    assert!(safetensors::SafeTensors::deserialize(&std::fs::read(&p).unwrap()).is_err());
}
