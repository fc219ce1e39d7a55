//! Reading the golden checkpoints, converting them, and binding them in the core.

mod common;
use common::*;
use half::f16;
use ivggt_core::model::{StreamVggt, TensorRole};
use ivggt_core::weights::{Bound, DType, Loader, WeightData};
use ivggt_core::{Error, ModelConfig};
use ivggt_quant::*;
use std::path::Path;

fn tiny_st() -> std::path::PathBuf {
    golden().join("tiny_model.safetensors")
}
fn tiny_pth() -> std::path::PathBuf {
    golden().join("tiny_model.pth")
}

#[test]
fn pth_is_bit_identical_to_safetensors() {
    let st = ModelFile::open(&tiny_st()).unwrap();
    let pt = ModelFile::open(&tiny_pth()).unwrap();
    assert_eq!(st.format(), Format::Safetensors);
    assert_eq!(pt.format(), Format::Pth);
    assert_eq!(st.len(), 1095);
    assert_eq!(pt.len(), st.len());
    for t in st.tensors() {
        let p = pt.get(t.name).unwrap_or_else(|| panic!("{} missing from the pth", t.name));
        assert_eq!(p.dtype, t.dtype, "{}", t.name);
        assert_eq!(p.shape, t.shape, "{}", t.name);
        assert!(p.bytes == t.bytes, "{} differs", t.name);
    }
    // torch aligns its storages in the zip, so nothing had to be copied.
    assert!(pt.notes().iter().all(|n| !n.contains("copied")), "{:?}", pt.notes());
}

#[test]
fn config_from_metadata_and_default() {
    let st = ModelFile::open(&tiny_st()).unwrap();
    assert!(st.has_config());
    assert_eq!(st.config(), ModelConfig::TINY);
    let json = std::fs::read_to_string(golden().join("tiny_config.json")).unwrap();
    assert_eq!(config_from_json(&json).unwrap(), ModelConfig::TINY);

    let pt = ModelFile::open(&tiny_pth()).unwrap();
    assert!(!pt.has_config());
    assert_eq!(pt.config(), ModelConfig::PUBLISHED);
    assert!(pt.notes().iter().any(|n| n.contains("no configuration in the file")));
    let why = pt.config_mismatch().unwrap();
    assert!(why.contains("`aggregator.camera_token` is [1, 2, 1, 32]"), "{why}");
}

#[test]
fn config_json_round_trip() {
    for c in [ModelConfig::TINY, ModelConfig::PUBLISHED] {
        let s = config_to_json(&c);
        assert_eq!(config_from_json(&s).unwrap(), c, "{s}");
    }
    let tiny_text = std::fs::read_to_string(golden().join("tiny_config.json")).unwrap();
    let a: serde_json::Value = serde_json::from_str(&tiny_text).unwrap();
    let b: serde_json::Value = serde_json::from_str(&config_to_json(&ModelConfig::TINY)).unwrap();
    assert_eq!(a, b);
    let e = config_from_json(r#"{"patch_size": 14}"#).unwrap_err().to_string();
    assert!(e.starts_with("config JSON: configuration: invalid config JSON: missing field"), "{e}");
    let mut bad = ModelConfig::TINY;
    bad.num_heads = 5;
    let e = config_from_json(&config_to_json(&bad)).unwrap_err().to_string();
    assert!(e.contains("embed_dim is not a multiple of the head count"), "{e}");
}

/// Every tensor of `out` against `inp`: names, shapes, and the narrowing rules.
fn check_layout(inp: &ModelFile, out: &ModelFile, dtype: TargetDtype) {
    let mut expect = 0;
    for t in inp.tensors() {
        let o = out.get(t.name).unwrap();
        assert_eq!(o.shape, t.shape, "{}", t.name);
        let m = is_matrix(t.name, t.shape);
        let want = match dtype {
            _ if !m => DType::F32,
            TargetDtype::F32 => DType::F32,
            TargetDtype::F16 => DType::F16,
            TargetDtype::I8 if is_conv_transpose(t.name) => DType::F32,
            TargetDtype::I8 => DType::I8,
        };
        assert_eq!(o.dtype, want, "{}", t.name);
        expect += 1;
        if want == DType::I8 {
            let s = out.get(&format!("{}.scale", t.name)).unwrap();
            assert_eq!(s.dtype, DType::F32);
            assert_eq!(s.shape, &[t.shape[0]]);
            expect += 1;
        } else {
            assert!(out.get(&format!("{}.scale", t.name)).is_none());
        }
    }
    assert_eq!(out.len(), expect);
}

#[test]
fn convert_f32_is_bit_identical() {
    let d = scratch("convert_f32");
    let out = d.join("tiny_f32.safetensors");
    let r = convert(&tiny_st(), &out, TargetDtype::F32).unwrap();
    let inp = ModelFile::open(&tiny_st()).unwrap();
    let o = ModelFile::open(&out).unwrap();
    check_layout(&inp, &o, TargetDtype::F32);
    for t in inp.tensors() {
        assert!(o.get(t.name).unwrap().bytes == t.bytes, "{}", t.name);
    }
    assert_eq!(o.config(), ModelConfig::TINY);
    assert_eq!(o.metadata()["ivggt.dtype"], "f32");
    assert!(r.kinds.iter().all(|k| k.max_abs_err == 0.0 && k.mean_abs_err == 0.0));
    // Every tensor is zero-copy: the writer aligned them all.
    assert!(o.notes().iter().all(|n| !n.contains("copied")), "{:?}", o.notes());
    println!("{r}");
}

#[test]
fn convert_pth_needs_config_then_matches_safetensors() {
    let d = scratch("convert_pth");
    let out = d.join("from_pth.safetensors");
    let e = convert(&tiny_pth(), &out, TargetDtype::I8).unwrap_err().to_string();
    assert!(
        e.contains("tiny_model.pth: configuration: the file has no configuration and does not match the published one"),
        "{e}"
    );
    assert!(!out.exists());
    convert_with_config(&tiny_pth(), &out, TargetDtype::I8, Some(&ModelConfig::TINY)).unwrap();
    let out2 = d.join("from_st.safetensors");
    convert(&tiny_st(), &out2, TargetDtype::I8).unwrap();
    let (a, b) = (ModelFile::open(&out).unwrap(), ModelFile::open(&out2).unwrap());
    assert_eq!(a.config(), ModelConfig::TINY);
    assert_eq!(a.len(), b.len());
    for t in a.tensors() {
        assert!(b.get(t.name).unwrap().bytes == t.bytes, "{}", t.name);
    }
}

/// Max `|w|` of each row.
fn row_max(w: &[f32], rows: usize) -> Vec<f32> {
    let cols = w.len() / rows;
    (0..rows).map(|r| w[r * cols..(r + 1) * cols].iter().fold(0f32, |m, v| m.max(v.abs()))).collect()
}

#[test]
fn convert_f16_error_is_within_half_an_ulp() {
    let d = scratch("convert_f16");
    let out = d.join("tiny_f16.safetensors");
    let r = convert(&tiny_st(), &out, TargetDtype::F16).unwrap();
    let inp = ModelFile::open(&tiny_st()).unwrap();
    let o = ModelFile::open(&out).unwrap();
    check_layout(&inp, &o, TargetDtype::F16);
    let mut max_err = 0f32;
    for t in inp.tensors() {
        let w = inp.to_f32(t.name).unwrap();
        let h = o.to_f32(t.name).unwrap();
        for (a, b) in w.iter().zip(&h) {
            // Round to nearest: half an ulp, 2^-11 relative for normals, 2^-25 absolute below 2^-14.
            let bound = (a.abs() * 2f32.powi(-11)).max(2f32.powi(-25));
            assert!((a - b).abs() <= bound, "{}: {a} -> {b}", t.name);
            max_err = max_err.max((a - b).abs());
        }
    }
    let rep_max = r.kinds.iter().map(|k| k.max_abs_err).fold(0f32, f32::max);
    assert_eq!(rep_max, max_err);
    assert_eq!(r.kind("kept f32").unwrap().max_abs_err, 0.0);
    let ratio = r.output_bytes as f64 / r.input_bytes as f64;
    assert!(ratio < 0.6, "{ratio}");
    println!("{r}");
}

#[test]
fn convert_int8_error_is_within_half_a_step() {
    let d = scratch("convert_int8");
    let out = d.join("tiny_int8.safetensors");
    let r = convert(&tiny_st(), &out, TargetDtype::I8).unwrap();
    let inp = ModelFile::open(&tiny_st()).unwrap();
    let o = ModelFile::open(&out).unwrap();
    check_layout(&inp, &o, TargetDtype::I8);
    assert_eq!(o.metadata()["ivggt.dtype"], "int8");
    let mut n_q = 0;
    for t in inp.tensors() {
        let ot = o.get(t.name).unwrap();
        let w = inp.to_f32(t.name).unwrap();
        if ot.dtype != DType::I8 {
            assert!(ot.bytes == t.bytes, "{} kept f32 must be untouched", t.name);
            continue;
        }
        n_q += 1;
        let rows = t.shape[0];
        let cols = w.len() / rows;
        let s = o.to_f32(&format!("{}.scale", t.name)).unwrap();
        let m = row_max(&w, rows);
        let q: &[i8] = bytemuck::cast_slice(ot.bytes);
        for r in 0..rows {
            assert_eq!(s[r], if m[r] > 0.0 { m[r] / 127.0 } else { 1.0 });
            // The row's largest weight uses the full range.
            assert!(m[r] == 0.0 || q[r * cols..(r + 1) * cols].iter().any(|&v| v.unsigned_abs() == 127));
            for c in 0..cols {
                let (a, b) = (w[r * cols + c], q[r * cols + c] as f32 * s[r]);
                // Rounding to the nearest step costs at most half a step; the f32 arithmetic of
                // w / scale and q * scale adds a few ulps of |w| <= 127 * scale.
                assert!((a - b).abs() <= s[r] * (0.5 + 1e-4), "{}[{r},{c}]: {a} -> {b}", t.name);
            }
        }
    }
    assert!(n_q > 250, "{n_q}");
    // Every int8 kind's mean error is about a quarter of a step, and well below its max.
    for k in r.kinds.iter().filter(|k| k.stored == "I8") {
        assert!(k.mean_abs_err > 0.0 && (k.mean_abs_err as f32) < k.max_abs_err, "{k:?}");
        assert!(k.max_abs_err <= k.max_abs_weight / 127.0 * (0.5 + 1e-4), "{k:?}");
    }
    assert_eq!(r.kind("dpt conv-transpose").unwrap().stored, "F32");
    let ratio = r.output_bytes as f64 / r.input_bytes as f64;
    assert!(ratio < 0.4, "{ratio}");
    println!("{r}");
}

#[test]
fn outputs_are_accepted_by_the_reference_parser() {
    let d = scratch("reference");
    for (dt, name) in [(TargetDtype::F32, "a"), (TargetDtype::F16, "b"), (TargetDtype::I8, "c")] {
        let out = d.join(name);
        convert(&tiny_st(), &out, dt).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let ours = ModelFile::open(&out).unwrap();
        assert_eq!(st.len(), ours.len());
        for t in ours.tensors() {
            let v = st.tensor(t.name).unwrap();
            assert_eq!(v.shape(), t.shape);
            assert!(v.data() == t.bytes);
        }
    }
}

#[test]
fn convert_refuses_to_overwrite_its_input_and_leaves_nothing_on_failure() {
    let d = scratch("atomic");
    let inp = d.join("in.safetensors");
    std::fs::copy(tiny_st(), &inp).unwrap();
    let e = convert(&inp, &inp, TargetDtype::I8).unwrap_err().to_string();
    assert!(e.ends_with("in.safetensors: is the input file; refusing to overwrite it"), "{e}");
    let e = convert(&inp, &d.join(".").join("in.safetensors"), TargetDtype::F16).unwrap_err().to_string();
    assert!(e.contains("refusing to overwrite"), "{e}");
    assert!(ModelFile::open(&inp)
        .unwrap()
        .tensors()
        .zip(ModelFile::open(&tiny_st()).unwrap().tensors())
        .all(|(a, b)| a.bytes == b.bytes));

    // A value beyond the f16 range fails mid-write: no output, no temporary file.
    let big = safetensors(&[("x.weight", "F32", &[2, 2], f32_bytes(&[1.0, 2.0, 1e6, 3.0]))], None);
    let src = write(&d, "big.safetensors", &big);
    let out = d.join("big_f16.safetensors");
    std::fs::write(&out, b"previous").unwrap();
    let e = convert_with_config(&src, &out, TargetDtype::F16, Some(&ModelConfig::TINY)).unwrap_err().to_string();
    assert!(e.contains("big.safetensors: tensor `x.weight` has the value 1000000, beyond the f16 range"), "{e}");
    assert_eq!(std::fs::read(&out).unwrap(), b"previous", "the old output must survive");
    let left: Vec<_> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().contains(".tmp-")), "{left:?}");

    let nan = safetensors(&[("x.weight", "F32", &[1, 2], f32_bytes(&[1.0, f32::NAN]))], None);
    let src = write(&d, "nan.safetensors", &nan);
    let e =
        convert_with_config(&src, &d.join("nan8"), TargetDtype::I8, Some(&ModelConfig::TINY)).unwrap_err().to_string();
    assert!(e.contains("tensor `x.weight` has a non-finite value at element 1; cannot narrow it"), "{e}");
    // int8 files are not re-quantised.
    let i8f = d.join("i8.safetensors");
    convert(&tiny_st(), &i8f, TargetDtype::I8).unwrap();
    let e = convert(&i8f, &d.join("again"), TargetDtype::F16).unwrap_err().to_string();
    assert!(e.contains("is already int8; convert from the f32 or f16 original"), "{e}");
}

#[test]
fn zero_rows_and_f16_inputs() {
    let d = scratch("zero_rows");
    let w = [0.0f32, 0.0, 0.0, 0.5, -0.25, 0.125];
    let h: Vec<u8> = w.iter().flat_map(|&x| f16::from_f32(x).to_le_bytes()).collect();
    let src = write(
        &d,
        "z.safetensors",
        &safetensors(
            &[
                ("a.weight", "F32", &[2, 3], f32_bytes(&w)),
                ("b.weight", "F16", &[2, 3], h),
                ("n.bias", "F16", &[2], f16s(&[1.5, 2.0])),
            ],
            None,
        ),
    );
    let out = d.join("z8");
    convert_with_config(&src, &out, TargetDtype::I8, Some(&ModelConfig::TINY)).unwrap();
    let o = ModelFile::open(&out).unwrap();
    for n in ["a.weight", "b.weight"] {
        assert_eq!(o.to_f32(&format!("{n}.scale")).unwrap(), vec![1.0, 0.5 / 127.0]);
        // -63.5 steps rounds away from zero; 31.75 to 32.
        let q: &[i8] = bytemuck::cast_slice(o.get(n).unwrap().bytes);
        assert_eq!(q, &[0, 0, 0, 127, -64, 32]);
    }
    // A small f16 tensor becomes f32 (the core reads biases as f32).
    assert_eq!(o.get("n.bias").unwrap().dtype, DType::F32);
    assert_eq!(o.to_f32("n.bias").unwrap(), vec![1.5, 2.0]);
}

fn f16s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|&x| f16::from_f32(x).to_le_bytes()).collect()
}

#[test]
fn bf16_is_widened_and_misaligned_tensors_are_copied() {
    let d = scratch("bf16");
    let vals = [1.0f32, -2.5, 0.15625, 3.0e-3];
    let bf: Vec<u8> = vals.iter().flat_map(|&x| half::bf16::from_f32(x).to_le_bytes()).collect();
    // A 2-byte BF16 tensor first puts the F32 one at an odd-for-f32 offset.
    let file = safetensors(
        &[
            ("a", "BF16", &[1], bf[..2].to_vec()),
            ("b", "F32", &[2], f32_bytes(&vals[..2])),
            ("c", "BF16", &[4], bf.clone()),
        ],
        None,
    );
    let p = write(&d, "bf.safetensors", &file);
    let m = ModelFile::open(&p).unwrap();
    let c = m.get("c").unwrap();
    assert_eq!((c.dtype, c.stored_dtype), (DType::F32, "BF16"));
    let want: Vec<f32> = vals.iter().map(|&x| half::bf16::from_f32(x).to_f32()).collect();
    assert_eq!(m.to_f32("c").unwrap(), want);
    assert_eq!(m.to_f32("b").unwrap(), vals[..2].to_vec());
    assert!(m.notes().iter().any(|n| n == "widened 2 BF16 tensors to F32 at load"), "{:?}", m.notes());
    assert!(m.notes().iter().any(|n| n == "copied 1 tensors not aligned for their dtype"), "{:?}", m.notes());
    // The copy is aligned, so the core can bind it.
    let src = &m;
    let bound = Bound::default();
    assert!(Loader::new(&src, &bound).f32("b", &[2]).is_ok());
}

#[test]
fn pth_variants_prefix_wrapper_deflate_bf16_strided() {
    let d = scratch("pth_variants");
    let vals: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
    // {"model": {"module.a.weight": t[2,3], "module.track_head.x": t}, "epoch": 3}, deflated.
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str("model");
    p.global("collections", "OrderedDict").op(b')').op(b'R').op(b'(');
    p.str("module.a.weight").tensor("FloatStorage", "0", 6, 0, &[2, 3], &[3, 1]);
    p.str("module.a.t").tensor("FloatStorage", "0", 6, 0, &[3, 2], &[1, 3]);
    p.str("module.track_head.x").tensor("FloatStorage", "0", 6, 2, &[2], &[1]);
    // Skipped before its storage is looked at: neither its dtype nor its missing entry matter.
    p.str("module.track_head.y").tensor("LongStorage", "9", 6, 2, &[2], &[1]);
    p.str("module.b").tensor("BFloat16Storage", "1", 2, 0, &[2], &[1]);
    p.op(b'u').op(b'}').op(b'b'); // SETITEMS, then an OrderedDict BUILD state as torch writes
    p.str("epoch").int(3).op(b'u');
    let pkl = p.finish();
    let bf: Vec<u8> = [1.5f32, -3.0].iter().flat_map(|&x| half::bf16::from_f32(x).to_le_bytes()).collect();
    let zipb = torch_zip(Some(&pkl), &[("0", f32_bytes(&vals)), ("1", bf)], true);
    let path = write(&d, "ckpt.bin", &zipb); // the extension is irrelevant
    let m = ModelFile::open(&path).unwrap();
    assert_eq!(m.format(), Format::Pth);
    assert_eq!(m.len(), 3);
    assert_eq!(m.to_f32("a.weight").unwrap(), vals);
    // The transposed view is gathered into row-major order.
    assert_eq!(m.to_f32("a.t").unwrap(), vec![vals[0], vals[3], vals[1], vals[4], vals[2], vals[5]]);
    assert_eq!(m.to_f32("b").unwrap(), vec![1.5, -3.0]);
    let notes = m.notes().join("\n");
    for n in [
        "used the `model` entry of the checkpoint as the state dict; ignored [\"epoch\"]",
        "stripped the `module.` prefix from every tensor name",
        "skipped 2 track_head.* tensors: the track head is not used",
        "widened 1 BF16 tensors to F32 at load",
        "copied 1 strided or unaligned tensors",
    ] {
        assert!(notes.contains(n), "{n} not in {notes}");
    }
}

#[test]
fn core_loader_binds_through_weight_source() {
    let d = scratch("loader");
    let out = d.join("tiny_int8.safetensors");
    convert(&tiny_st(), &out, TargetDtype::I8).unwrap();
    let out16 = d.join("tiny_f16.safetensors");
    convert(&tiny_st(), &out16, TargetDtype::F16).unwrap();
    let files =
        [ModelFile::open(&tiny_st()).unwrap(), ModelFile::open(&out16).unwrap(), ModelFile::open(&out).unwrap()];
    for (f, want) in files.iter().zip([DType::F32, DType::F16, DType::I8]) {
        let src = f;
        let bound = Bound::default();
        let l = Loader::new(&src, &bound);
        let blk = l.pp("aggregator").pp("frame_blocks.0");
        let qkv = blk.linear("attn.qkv", 32, 96, true).unwrap();
        assert_eq!(qkv.w.dtype(), want);
        assert_eq!((qkv.w.rows, qkv.w.cols), (96, 32));
        let n = blk.norm("norm1", 32, 1e-6).unwrap();
        assert_eq!(n.dim, 32);
        let conv = l.conv("aggregator.patch_embed.patch_embed.proj", 3, 32, 14, true).unwrap();
        assert_eq!(conv.w.dtype(), want);
        // ConvTranspose weights stay f32 in the int8 file.
        let ct = l.pp("depth_head").conv_transpose("resize_layers.0", 8, 8, 4).unwrap();
        assert_eq!(ct.w.dtype(), if want == DType::F16 { DType::F16 } else { DType::F32 });
        // Values agree with the f32 original within the dtype's error.
        let orig = files[0].to_f32("aggregator.frame_blocks.0.attn.qkv.weight").unwrap();
        for (i, o) in orig.iter().enumerate() {
            let (r, c) = (i / 32, i % 32);
            assert!((qkv.w.at(r, c) - o).abs() <= 0.01, "{want:?}");
        }
        if let WeightData::I8 { scale, .. } = qkv.w.data {
            assert_eq!(scale.len(), 96);
        }
        // Shape and dtype errors come from the core.
        match blk.linear("attn.qkv", 32, 64, true) {
            Err(Error::WrongShape { name, .. }) => {
                assert_eq!(name.as_str(), "aggregator.frame_blocks.0.attn.qkv.weight")
            }
            r => panic!("{r:?}"),
        }
        if want != DType::F32 {
            match blk.f32("attn.qkv.weight", &[96, 32]) {
                Err(Error::WrongDtype { found, .. }) => assert_eq!(found, want.as_str()),
                r => panic!("{r:?}"),
            }
        }
        assert!(matches!(blk.linear("nope", 1, 1, false), Err(Error::MissingTensor { .. })));
    }
}

#[test]
fn report_display_lists_sizes_and_kinds() {
    let d = scratch("display");
    let r = convert(&tiny_st(), &d.join("x"), TargetDtype::I8).unwrap();
    let s = r.to_string();
    assert!(s.contains("(int8)") && s.contains("size: ") && s.contains(&format!("{} bytes", r.input_bytes)), "{s}");
    for k in [
        "attn qkv",
        "attn proj",
        "mlp",
        "camera head",
        "dpt conv",
        "dpt conv-transpose",
        "patch embed conv",
        "kept f32",
    ] {
        assert!(r.kind(k).is_some() && s.contains(k), "{k} missing from\n{s}");
    }
    let _ = Path::new("");
}

#[test]
fn the_core_binds_the_whole_model_in_every_dtype() {
    let d = scratch("whole_model");
    let f32m = ModelFile::open(&tiny_st()).unwrap();
    let src = &f32m;
    let full = StreamVggt::load(ModelConfig::TINY, &src).unwrap();
    let mut bytes = vec![full.weight_bytes()];
    for (dt, name) in [(TargetDtype::F16, "f16"), (TargetDtype::I8, "i8")] {
        let out = d.join(name);
        convert(&tiny_st(), &out, dt).unwrap();
        let m = ModelFile::open(&out).unwrap();
        let src = &m;
        let model = StreamVggt::load(m.config(), &src).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(model.parameter_count(), full.parameter_count());
        bytes.push(model.weight_bytes());
    }
    // Bound bytes shrink with the dtype: nothing was widened to f32 on the way in.
    assert!(bytes[1] < bytes[0] * 6 / 10 && bytes[2] < bytes[0] * 4 / 10, "{bytes:?}");
    println!("bound weight bytes f32/f16/int8: {bytes:?}");
}

#[test]
fn name_rules_agree_with_the_core_roles() {
    let m = ModelFile::open(&tiny_st()).unwrap();
    let mut n = 0;
    StreamVggt::tensor_specs(&ModelConfig::TINY, &mut |name, shape, role| {
        assert_eq!(name_role(name, shape), role, "{name}");
        assert!(m.get(name).is_some(), "{name}");
        n += 1;
    });
    assert!(n > 1000, "{n}");
    let _ = TensorRole::Matrix;
}

/// Pickles written by Python's own pickler, shaped like torch.save's (see tests/data/make_pickles.py).
#[test]
fn python_written_pickles_protocol_2_and_4() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let d = scratch("python_pickles");
    let s0: Vec<f32> = (0..12).map(|i| i as f32).collect();
    let s1: Vec<u8> = [0.5f32, 1.5, 2.5, 3.5].iter().flat_map(|&x| f16::from_f32(x).to_le_bytes()).collect();
    for f in ["state_dict_p2.pkl", "state_dict_p4.pkl", "wrapped_p2.pkl"] {
        let pkl = std::fs::read(data.join(f)).unwrap();
        let sd = pickle::read_state_dict(&pkl).unwrap_or_else(|e| panic!("{f}: {e}"));
        let names: Vec<&str> = sd.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            ["module.blocks.0.weight", "module.blocks.0.bias", "module.blocks.1.weight", "module.half"],
            "{f}"
        );
        assert_eq!(sd.tensors[2].stride, vec![1, 2]);
        assert_eq!(
            sd.tensors[3].storage,
            pickle::StorageRef { key: "1".into(), dtype: pickle::TorchDtype::F16, numel: 4 }
        );
        let p =
            write(&d, &format!("{f}.pth"), &torch_zip(Some(&pkl), &[("0", f32_bytes(&s0)), ("1", s1.clone())], false));
        let m = ModelFile::open(&p).unwrap();
        assert_eq!(m.to_f32("blocks.0.weight").unwrap(), s0[..6].to_vec());
        assert_eq!(m.to_f32("blocks.0.bias").unwrap(), s0[6..9].to_vec());
        assert_eq!(m.to_f32("blocks.1.weight").unwrap(), vec![0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
        assert_eq!(m.get("half").unwrap().dtype, DType::F16);
        assert_eq!(m.to_f32("half").unwrap(), vec![1.5, 2.5, 3.5]);
        if f.starts_with("wrapped") {
            assert!(
                m.notes()[0].starts_with("used the `state_dict` entry of the checkpoint as the state dict"),
                "{:?}",
                m.notes()
            );
        }
    }
}

/// What conversion does to the published model's size, from the core's tensor list alone.
#[test]
fn published_model_size_estimate() {
    let (mut m, mut ct, mut v, mut rows) = (0u64, 0u64, 0u64, 0u64);
    StreamVggt::tensor_specs(&ModelConfig::PUBLISHED, &mut |_, shape, role| {
        let n: u64 = shape.iter().map(|&d| d as u64).product();
        match role {
            TensorRole::Matrix => {
                m += n;
                rows += shape[0] as u64;
            }
            TensorRole::ConvTranspose => ct += n,
            TensorRole::Vector => v += n,
        }
    });
    let f32b = 4 * (m + ct + v);
    let f16b = 2 * (m + ct) + 4 * v;
    let i8b = m + 4 * rows + 4 * (ct + v);
    let (r16, r8) = (f16b as f64 / f32b as f64, i8b as f64 / f32b as f64);
    println!(
        "published: {m} matrix, {ct} conv-transpose, {v} other params; f32 {f32b} B, f16 {r16:.3}x, int8 {r8:.3}x"
    );
    assert!(r16 < 0.51 && r8 < 0.27, "{r16} {r8}");
}
