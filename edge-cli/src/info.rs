//! `ivggt info`: what a model file holds and what a stream with it would cost.

use crate::cli::InfoArgs;
use crate::error::{Error, Result};
use ivggt_core::model::{stream_sizes, StreamOptions, TensorRole};
use std::collections::BTreeMap;
use std::fmt::Write;

/// The report `info` prints.
pub fn report(a: &InfoArgs) -> Result<String> {
    let program = crate::memory::program_bytes();
    let mut s = String::new();
    let (cfg, weight_bytes, notes, int8, elem, file) = match &a.model {
        Some(path) => {
            let opened = crate::model::open(path, a.config.as_deref())?;
            let model = crate::model::load(&opened)?;
            let mf = &opened.file;
            let cfg = *model.config();
            let file_bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
            let _ = writeln!(
                s,
                "model: {} ({:?}, {} tensors, {} bytes on disk)",
                path.display(),
                mf.format(),
                mf.len(),
                file_bytes
            );
            let origin = if a.config.is_some() {
                " (from --config)"
            } else if mf.has_config() {
                ""
            } else {
                " (none in the file: the published one)"
            };
            config_lines(&mut s, &cfg, origin);
            let _ = writeln!(s, "parameters: {}", model.parameter_count());
            let _ = writeln!(s, "weight bytes bound: {}", model.weight_bytes());
            let mut by: BTreeMap<&'static str, (u64, u64, u64)> = BTreeMap::new();
            for t in mf.tensors() {
                let e = by.entry(t.dtype.as_str()).or_default();
                e.0 += 1;
                e.1 += t.shape.iter().product::<usize>() as u64;
                e.2 += t.bytes.len() as u64;
            }
            let _ = writeln!(s, "bytes by dtype:");
            for (d, (n, el, b)) in &by {
                let _ = writeln!(s, "  {d:<5} {n:>6} tensors {el:>12} values {b:>13} bytes");
            }
            (cfg, model.weight_bytes(), mf.notes().to_vec(), model.int8_weights(), model.matrix_elem_bytes(), path.display().to_string())
        }
        None => {
            let (cfg, origin) = match &a.config {
                Some(p) => (
                    crate::model::read_config(p)?,
                    " (from --config, no model file)",
                ),
                None => (
                    ivggt_core::ModelConfig::PUBLISHED,
                    " (published, no model file)",
                ),
            };
            config_lines(&mut s, &cfg, origin);
            // Sizes from the tensors the model would bind: matrices narrow, the rest stays f32.
            let (mut params, mut f32b, mut f16b, mut i8b) = (0u64, 0u64, 0u64, 0u64);
            ivggt_core::model::StreamVggt::tensor_specs(&cfg, &mut |_, shape, role| {
                let n: u64 = shape.iter().product::<usize>() as u64;
                params += n;
                f32b += 4 * n;
                match role {
                    TensorRole::Matrix => {
                        f16b += 2 * n;
                        i8b += n + 4 * shape[0] as u64;
                    }
                    TensorRole::ConvTranspose => {
                        f16b += 2 * n;
                        i8b += 4 * n;
                    }
                    TensorRole::Vector => {
                        f16b += 4 * n;
                        i8b += 4 * n;
                    }
                }
            });
            let _ = writeln!(s, "parameters: {params}");
            let _ = writeln!(s, "weight bytes: {f32b} as f32, {f16b} as f16, about {i8b} as int8 (ConvTranspose kept f32)");
            let chosen = match a.weights {
                crate::cli::WeightsArg::F32 => f32b,
                crate::cli::WeightsArg::F16 => f16b,
                crate::cli::WeightsArg::I8 => i8b,
            };
            let file = format!(
                "(--weights {})",
                match a.weights {
                    crate::cli::WeightsArg::F32 => "f32",
                    crate::cli::WeightsArg::F16 => "f16",
                    crate::cli::WeightsArg::I8 => "int8",
                }
            );
            let elem = match a.weights {
                crate::cli::WeightsArg::F32 => 4,
                crate::cli::WeightsArg::F16 => 2,
                crate::cli::WeightsArg::I8 => 1,
            };
            (cfg, chosen, Vec::new(), a.weights == crate::cli::WeightsArg::I8, elem, file)
        }
    };
    if a.height == 0
        || a.width == 0
        || !a.height.is_multiple_of(cfg.patch_size)
        || !a.width.is_multiple_of(cfg.patch_size)
    {
        return Err(Error::new(format!(
            "--height {} --width {}: frame sides must be positive multiples of the patch size {}",
            a.height, a.width, cfg.patch_size
        )));
    }
    let threads = crate::exec::executor(a.threads)
        .map_err(Error::new)?
        .threads()
        .max(1);
    let opts = StreamOptions {
        total_budget: a.budget,
        camera_budget: a.camera_budget,
        kv_dtype: a.kv.dtype(),
        max_frames: a.frames,
    };
    let z = stream_sizes(&cfg, a.height, a.width, threads, &opts);
    let ctx = crate::compute::context();
    let compute = crate::compute::choose(a.compute, &ctx, int8, &file)?;
    let packed = ivggt_core::model::packing::packed_weights_bytes(&cfg, compute) as u64;
    let released = ivggt_core::model::packing::packed_source_bytes(&cfg, compute, elem) as u64;
    let _ = writeln!(
        s,
        "compute: {} ({}); weights packed at load: {packed} bytes",
        compute.name(),
        crate::compute::Kernels::planned(compute, &ctx, a.kv.dtype()).line()
    );
    if let Some(n) = crate::compute::portable_note(compute, &ctx) {
        let _ = writeln!(s, "  note: {n}");
    }

    let anchor = cfg.depth as u64 * z.frame_tokens as u64;
    let _ = writeln!(
        s,
        "stream of {}x{} frames ({} tokens each), budget {} tokens, camera budget {}, KV {}{}, {} threads:",
        a.height,
        a.width,
        z.frame_tokens,
        a.budget,
        a.camera_budget,
        a.kv.name(),
        a.frames.map(|n| format!(", {n} frames")).unwrap_or_default(),
        threads
    );
    let _ = writeln!(
        s,
        "  KV arena:        {:>14} bytes ({} tokens{})",
        z.kv_arena_bytes,
        z.kv_capacity_tokens,
        if z.bounded_by_frames {
            ", bounded by the stream length"
        } else {
            ""
        }
    );
    let _ = writeln!(
        s,
        "  camera arena:    {:>14} bytes ({} tokens)",
        z.camera_arena_bytes, z.camera_capacity_tokens
    );
    let _ = writeln!(
        s,
        "  workspace:       {:>14} bytes",
        (z.workspace_f32 as u64).saturating_mul(4)
    );
    let _ = writeln!(
        s,
        "  weights + all:   {:>14} bytes",
        weight_bytes.saturating_sub(released).saturating_add(packed).saturating_add(z.kv_arena_bytes).saturating_add(z.camera_arena_bytes).saturating_add((z.workspace_f32 as u64).saturating_mul(4))
    );
    let forecast = crate::memory::Forecast::new(
        weight_bytes,
        z.kv_arena_bytes,
        z.camera_arena_bytes,
        (z.workspace_f32 as u64).saturating_mul(4),
        crate::memory::output_bytes(a.height, a.width, a.cloud_points),
        program,
    )
    .with_packed_weights(packed, released);
    s.push_str(&forecast.lines());
    if a.budget < anchor {
        let _ = writeln!(s, "  note: the budget is below the anchor frame ({anchor} tokens): a stream would refuse it");
    }
    for n in &notes {
        let _ = writeln!(s, "note: {n}");
    }
    Ok(s)
}

fn config_lines(s: &mut String, cfg: &ivggt_core::ModelConfig, origin: &str) {
    let _ = writeln!(s, "configuration{origin}:");
    for l in ivggt_quant::config_to_json(cfg).lines() {
        let _ = writeln!(s, "  {l}");
    }
}
