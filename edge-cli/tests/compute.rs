//! `ivggt run --compute`: each precision runs on the file it fits and reports the kernels that
//! ran in summary.json; a mismatch (int8 compute on f32 weights, bf16 on int8) is a usage error
//! (exit 2) naming the file, before anything is written.

mod common;
use common::{assert_fails_with, golden, ivggt_p, scratch};
use ivggt_core::kernels::dispatch::Compute;
use ivggt_core::kernels::attention::KvStorage;
use std::path::{Path, PathBuf};

fn int8_model(d: &Path) -> PathBuf {
    let f = d.join("tiny_int8.safetensors");
    let o = ivggt_p(&[
        "convert".as_ref(),
        "--input".as_ref(),
        golden("tiny_model.safetensors").as_path(),
        "--output".as_ref(),
        f.as_path(),
        "--dtype".as_ref(),
        "int8".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    f
}

fn run(model: &Path, out: &Path, compute: &str) -> std::process::Output {
    run_kv(model, out, compute, "f16")
}

fn run_kv(model: &Path, out: &Path, compute: &str, kv: &str) -> std::process::Output {
    ivggt_p(&[
        "run".as_ref(),
        "--model".as_ref(),
        model,
        "--input".as_ref(),
        golden("tiny_frames_56x84").as_path(),
        "--output".as_ref(),
        out,
        "--width".as_ref(),
        "84".as_ref(),
        "--max-frames".as_ref(),
        "2".as_ref(),
        "--compute".as_ref(),
        compute.as_ref(),
        "--kv".as_ref(),
        kv.as_ref(),
        "--no-progress-bar".as_ref(),
    ])
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn a_mismatched_precision_is_a_usage_error_naming_the_file() {
    let d = scratch("compute-mismatch");
    let f32_file = golden("tiny_model.safetensors");
    let int8_file = int8_model(&d);
    for (model, compute) in [(&f32_file, "int8"), (&int8_file, "bf16")] {
        let out = d.join(format!("out-{compute}"));
        let o = run(model, &out, compute);
        assert_fails_with(&o, &[&format!("--compute {compute}: model {}", model.display()), "weights"]);
        assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
        assert!(!out.exists(), "{} was created by a run that failed at start", out.display());
    }
}

#[test]
fn each_precision_runs_and_names_its_kernels() {
    let d = scratch("compute-kernels");
    let ctx = ivggt_cli::compute::context();
    let f32_gemm = format!("{}-f32", ivggt_core::kernels::gemm::GemmPath::best().name());
    let int8_file = int8_model(&d);
    let f32_file = golden("tiny_model.safetensors");
    let cases = [
        (&f32_file, "f32", Compute::F32, f32_gemm.clone(), f32_gemm.clone()),
        (&f32_file, "bf16", Compute::Bf16, ctx.gemm_bf16().name().to_string(), ctx.gemm_bf16().name().to_string()),
        (&int8_file, "f32", Compute::F32, f32_gemm.clone(), f32_gemm.clone()),
        // int8 files keep the transposed convolutions' weights in f32: quantised at packing.
        (&int8_file, "int8", Compute::Int8, ctx.gemm_i8().name().to_string(), ctx.gemm_i8().name().to_string()),
    ];
    for (model, arg, compute, gemm, conv_transpose) in cases {
        let out = d.join(format!("out-{arg}-{}", model.file_stem().unwrap().to_string_lossy()));
        let o = run(model, &out, arg);
        assert!(o.status.success(), "{}", common::stderr(&o));
        // A precision without a unit on this CPU says that it runs the portable kernel.
        let note = format!("ivggt: note: this CPU has no {arg} unit");
        assert_eq!(common::stderr(&o).contains(&note), gemm == "scalar", "{arg}: {}", common::stderr(&o));
        let s = summary(&out);
        assert_eq!(s["compute"], compute.name(), "{arg} on {}", model.display());
        assert_eq!(s["kernels"]["gemm"], gemm.as_str(), "{arg} on {}", model.display());
        assert_eq!(s["kernels"]["conv"], gemm.as_str());
        assert_eq!(s["kernels"]["conv_transpose"], conv_transpose.as_str());
        // f16 pages: the precision's attention, as the context names it (bf16 operands for
        // bf16 and int8 compute where the CPU has a bf16 attention path, else f32).
        let attention = ctx.attention(compute).path(KvStorage::Float).name();
        assert_eq!(s["kernels"]["attention"], attention, "{arg} on {}", model.display());
        if compute == Compute::F32 {
            assert!(attention.ends_with("-f32"), "{s}");
        }
    }
    // int8 KV pages: attention on the int8 dot products where this CPU has them.
    let out = d.join("out-kv-int8");
    let o = run_kv(&f32_file, &out, "f32", "int8");
    assert!(o.status.success(), "{}", common::stderr(&o));
    let want = match ivggt_core::kernels::attention::int8_dot::DotIsa::best() {
        Some(isa) => isa.name().to_string(),
        None => format!("{:?}-f32", ivggt_core::kernels::attention::Isa::best()).to_lowercase(),
    };
    assert_eq!(summary(&out)["kernels"]["attention"], want.as_str());
    assert_eq!(ctx.attention(Compute::F32).path(KvStorage::Int8).name(), want);
    // Under bf16 compute the int8 pages take the precision's attention where the CPU has a
    // bf16 one (the rows widened per chunk), else the int8 dot products as above.
    let out = d.join("out-kv-int8-bf16");
    let o = run_kv(&f32_file, &out, "bf16", "int8");
    assert!(o.status.success(), "{}", common::stderr(&o));
    let named = ctx.attention(Compute::Bf16).path(KvStorage::Int8).name();
    assert_eq!(summary(&out)["kernels"]["attention"], named);
    if ctx.attention(Compute::Bf16) != ivggt_core::kernels::attention::AttentionKernel::F32 {
        assert_eq!(named, ctx.attention(Compute::Bf16).path(KvStorage::Float).name());
    } else {
        assert_eq!(named, want);
    }
    // auto: the fastest precision this CPU has for the file's weights.
    for (model, int8) in [(&f32_file, false), (&int8_file, true)] {
        let out = d.join(format!("out-auto-{int8}"));
        let o = run(model, &out, "auto");
        assert!(o.status.success(), "{}", common::stderr(&o));
        let want = Compute::auto(&ctx, int8);
        let s = summary(&out);
        assert_eq!(s["compute"], want.name(), "auto on {}", model.display());
        // `info` plans what `run` reports.
        let info = ivggt_p(&["info".as_ref(), model.as_path(), "--height".as_ref(), "56".as_ref(), "--width".as_ref(), "84".as_ref()]);
        assert!(info.status.success(), "{}", common::stderr(&info));
        let k = &s["kernels"];
        let line = format!("compute: {} (gemm {}, conv {}, conv_transpose {}, attention {})", want.name(), k["gemm"].as_str().unwrap(), k["conv"].as_str().unwrap(), k["conv_transpose"].as_str().unwrap(), k["attention"].as_str().unwrap());
        assert!(String::from_utf8_lossy(&info.stdout).contains(&line), "info lacks `{line}`:\n{}", String::from_utf8_lossy(&info.stdout));
        eprintln!("auto on {}: {}", model.display(), want.name());
    }
}

#[test]
fn a_precision_without_a_unit_on_this_cpu_is_noted() {
    use ivggt_cli::compute::portable_note;
    let scalar = ivggt_core::kernels::dispatch::ComputeContext::scalar();
    assert_eq!(
        portable_note(Compute::Bf16, &scalar).unwrap(),
        "this CPU has no bf16 unit (AMX-BF16, AVX512-BF16 or aarch64 BF16): --compute bf16 runs the portable reference kernel, many times slower than f32 (--compute auto picks f32 here)"
    );
    assert_eq!(
        portable_note(Compute::Int8, &scalar).unwrap(),
        "this CPU has no int8 unit (AMX-INT8, VNNI, AVX2 or aarch64 SDOT / I8MM): --compute int8 runs the portable reference kernel, many times slower than f32 (--compute auto picks f32 here)"
    );
    assert_eq!(portable_note(Compute::F32, &scalar), None);
    let ctx = ivggt_cli::compute::context();
    assert_eq!(portable_note(Compute::Int8, &ctx).is_some(), ctx.gemm_i8().name() == "scalar");
}
