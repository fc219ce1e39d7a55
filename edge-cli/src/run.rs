//! The pipeline `run` and `demo` share: allocate everything once (workspace, KV arenas, output
//! maps, the cloud's grid), then per frame: preprocess → `forward_frame` → write the frame's
//! files → fold its points into the bounded cloud. Nothing grows with the number of frames.

use crate::cli::StreamArgs;
use crate::error::{Error, Result};
use crate::output::cameras::{CameraLine, CameraLog};
use crate::output::cloud::VoxelCloud;
use crate::output::summary::{peak_rss_bytes, Arena, LatencyStats, Summary};
use crate::output::{self, npy, ply};
use crate::preprocess;
use crate::progress::{FrameReport, Progress};
use ivggt_core::model::{
    stream_sizes, FrameOutputs, Stream, StreamOptions, StreamSizes, StreamVggt,
};
use ivggt_core::ModelConfig;
use ivggt_core::Parallel as _;
use std::path::Path;
use std::time::Instant;

pub use crate::source::FrameSource;

/// Turns a frame's error into a fatal one that says how to skip such frames.
pub(crate) fn with_skip_hint(e: Error) -> Error {
    match e {
        Error::BadFrame { .. } => {
            Error::new(format!("{e} (use --skip-bad-frames to skip such frames)"))
        }
        e => e,
    }
}

/// The options of a stream as the core takes them, with `--kv-memory` resolved to a budget.
pub fn stream_options(
    cfg: &ModelConfig,
    h: usize,
    w: usize,
    threads: usize,
    a: &StreamArgs,
    known_len: Option<u64>,
) -> Result<StreamOptions> {
    let mut opts = StreamOptions {
        total_budget: a.budget,
        camera_budget: a.camera_budget,
        kv_dtype: a.kv.dtype(),
        max_frames: known_len,
    };
    let anchor = cfg.depth as u64 * cfg.frame_tokens(h, w) as u64;
    if a.max_frames == Some(0) {
        return Err(Error::new("--max-frames 0: nothing to do"));
    }
    if let Some(bytes) = a.kv_memory {
        opts.total_budget = budget_for_memory(cfg, h, w, threads, &opts, bytes).ok_or_else(|| {
            let need = stream_sizes(cfg, h, w, threads, &StreamOptions { total_budget: anchor, max_frames: None, ..opts }).kv_arena_bytes;
            Error::new(format!(
                "--kv-memory {bytes}: too small for even the anchor frame ({anchor} tokens at {h}x{w} need {need} bytes of KV arena)"
            ))
        })?;
    }
    if opts.total_budget < anchor {
        return Err(Error::new(format!(
            "--budget {}: too small for even the anchor frame: {} layers x {} tokens of a {h}x{w} frame need at least {anchor}",
            opts.total_budget,
            cfg.depth,
            cfg.frame_tokens(h, w)
        )));
    }
    if opts.camera_budget < cfg.camera_iterations as u64 {
        return Err(Error::new(format!(
            "--camera-budget {}: must hold at least one frame's {} refinement tokens",
            opts.camera_budget, cfg.camera_iterations
        )));
    }
    Ok(opts)
}

/// The largest total budget whose KV arena (for an endless stream) fits in `bytes`, by binary
/// search over the core's `const fn` sizes; `None` when not even the anchor frame fits.
pub fn budget_for_memory(
    cfg: &ModelConfig,
    h: usize,
    w: usize,
    threads: usize,
    opts: &StreamOptions,
    bytes: u64,
) -> Option<u64> {
    let anchor = cfg.depth as u64 * cfg.frame_tokens(h, w) as u64;
    let fits = |b: u64| {
        stream_sizes(
            cfg,
            h,
            w,
            threads,
            &StreamOptions {
                total_budget: b,
                max_frames: None,
                ..*opts
            },
        )
        .kv_arena_bytes
            <= bytes
    };
    if !fits(anchor) {
        return None;
    }
    let (mut lo, mut hi) = (anchor, anchor.max(1));
    while fits(hi) {
        lo = hi;
        if hi > u64::MAX / 4 {
            return Some(hi);
        }
        hi *= 2;
    }
    // fits(lo), !fits(hi)
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(lo)
}

/// What the pipeline needs to know about the model besides the model itself.
pub struct ModelLabel<'f> {
    pub name: String,
    pub bytes: u64,
    /// The mapped file the weights come from, whose pages of repacked layers are released
    /// once packing is done (`None`: weights in memory, e.g. the demo's).
    pub file: Option<&'f ivggt_quant::ModelFile>,
}

fn alloc_f32(n: usize, what: &str) -> Result<Vec<f32>> {
    crate::memory::zeroed(n, what)
}

fn alloc_u8(n: u64, what: &str) -> Result<Vec<u8>> {
    let n = usize::try_from(n).map_err(|_| {
        Error::new(format!(
            "the {what} ({n} bytes) does not fit this machine's address space"
        ))
    })?;
    crate::memory::zeroed(n, what)
}

/// Streams `source` through `model` into `out`, which is created (or, with `--force`, reused)
/// only once the options are checked and the memory is allocated.
pub fn stream(
    model: StreamVggt<'_>,
    label: &ModelLabel<'_>,
    source: &mut dyn FrameSource,
    a: &StreamArgs,
    out: &Path,
    progress: &Progress,
) -> Result<Summary> {
    let cfg = *model.config();
    let (h, w) = source.frame_size();
    let par = a.pool.executor(a.threads).map_err(Error::new)?;
    let ctx = crate::compute::context();
    let compute = crate::compute::choose(a.compute, &ctx, model.int8_weights(), &label.name)?;
    if let Some(n) = crate::compute::portable_note(compute, &ctx) {
        progress.note(&n);
    }
    let packed_bytes = ivggt_core::model::packing::packed_weights_bytes(&cfg, compute);
    let threads = par.threads().max(1);
    let known = match (source.len_hint(), a.max_frames) {
        (Some(n), Some(m)) => Some(n.min(m)),
        (n, m) => n.or(m),
    };
    let known = if a.arena == crate::cli::ArenaArg::Full { None } else { known };
    let opts = stream_options(&cfg, h, w, threads, a, known)?;
    let sizes: StreamSizes = stream_sizes(&cfg, h, w, threads, &opts);
    let unbounded = stream_sizes(
        &cfg,
        h,
        w,
        threads,
        &StreamOptions {
            max_frames: None,
            ..opts
        },
    );

    // Everything is allocated here, once: the packed weights first, so their source pages can
    // be released before the forecast is checked and the arenas are allocated.
    let mut packed = alloc_u8(packed_bytes as u64, "packed weights")?;
    // The kernel zeroes each fresh page as packing first writes it (most of the time before
    // the first frame once packing is fast): on every thread at once instead of packing's one.
    crate::memory::prefault_on(&par, &mut packed);
    let model = model
        .pack(compute, &ctx, &mut packed)
        .map_err(|e| Error::new(format!("model {}: cannot pack the weights for {} compute: {e}", label.name, compute.name())))?;
    let released = match label.file {
        Some(f) if model.packed_source_bytes() > 0 => {
            f.release_mapped_pages().map_err(|e| Error::new(format!("model {}: cannot release the mapped weights after packing: {e}", label.name)))?;
            model.packed_source_bytes()
        }
        _ => 0,
    };
    let forecast = crate::memory::Forecast::new(
        label.bytes,
        sizes.kv_arena_bytes,
        sizes.camera_arena_bytes,
        (sizes.workspace_f32 as u64).saturating_mul(4),
        crate::memory::output_bytes(h, w, a.cloud_points),
        crate::memory::program_bytes(),
    )
    .with_packed_weights(packed_bytes as u64, released);
    if a.prefault {
        crate::memory::check_fits(&forecast)?;
    }

    let kernels = crate::compute::Kernels::of(&model, opts.kv_dtype);
    let mut ws = alloc_f32(sizes.workspace_f32, "workspace")?;
    let mut kv = alloc_u8(sizes.kv_arena_bytes, "KV arena")?;
    let mut cam = alloc_u8(sizes.camera_arena_bytes, "camera KV arena")?;
    if a.prefault {
        for (buf, what) in [(bytemuck::cast_slice_mut(&mut ws[..]), "workspace"), (&mut kv[..], "KV arena"), (&mut cam[..], "camera KV arena")] {
            crate::memory::prefault_on(&par, buf);
            if a.lock_memory {
                crate::memory::lock(buf, what)?;
            }
        }
    }
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam)
        .map_err(|e| Error::new(format!("cannot start the stream: {e}")))?;
    let n = h * w;
    let mut depth = alloc_f32(n, "depth map")?;
    let mut depth_conf = alloc_f32(n, "depth confidence map")?;
    let mut points = alloc_f32(3 * n, "point map")?;
    let mut points_conf = alloc_f32(n, "point confidence map")?;
    let mut conf_scratch = alloc_f32(n, "confidence scratch")?;
    let mut chw = alloc_f32(3 * n, "frame")?;
    let mut rgb = vec![0u8; 3 * n];
    let mut cloud = VoxelCloud::new(a.cloud_points, 0.0);
    // Only now that every input is checked and everything is allocated: the output folder.
    for n in output::prepare(out, a.force)? {
        progress.note(&n);
    }
    let mut cams = CameraLog::create(&out.join("cameras.jsonl"))?;
    let mut preview = crate::output::preview::Previewer::new(&a.preview, out, h, w)?;

    let mut lat = LatencyStats::default();
    let clock = crate::profile::StdClock::new();
    let mut prof = crate::profile::StageTimes::new(a.profile.then_some(&clock as &dyn ivggt_core::profile::Clock));
    let mut frames = 0u64;
    let mut skipped = 0u64;
    let dropped = std::sync::atomic::AtomicU64::new(0);
    let limit = a.max_frames.unwrap_or(u64::MAX);

    let make_summary = |status: &'static str,
                        error: Option<String>,
                        frames: u64,
                        skipped: u64,
                        lat: &LatencyStats,
                        st: &Stream<'_>,
                        cloud: &VoxelCloud,
                        stages: Option<crate::profile::StageReport>| Summary {
        status,
        error,
        frames,
        skipped_frames: skipped,
        dropped_frames: dropped.load(std::sync::atomic::Ordering::Relaxed),
        height: h,
        width: w,
        model: label.name.clone(),
        model_bytes: label.bytes,
        total_budget: opts.total_budget,
        kv_memory_limit: a.kv_memory,
        camera_budget: opts.camera_budget,
        kv_dtype: a.kv.name(),
        compute: compute.name(),
        kernels: kernels.clone(),
        threads,
        latency: lat.summary(),
        arena: Arena {
            kv_bytes: sizes.kv_arena_bytes,
            camera_bytes: sizes.camera_arena_bytes,
            kv_capacity_tokens: sizes.kv_capacity_tokens,
            bound: if sizes.bounded_by_frames {
                "stream_length"
            } else {
                "budget"
            },
            kv_bytes_for_budget: unbounded.kv_arena_bytes,
            workspace_bytes: (sizes.workspace_f32 as u64).saturating_mul(4),
            kv_tokens: st.kv_tokens() as u64,
        },
        peak_rss_bytes: peak_rss_bytes(),
        memory_forecast: forecast,
        prefaulted: a.prefault,
        final_layer_budgets: st.budgets().to_vec(),
        final_cache_len: (0..cfg.depth).map(|l| st.cache_len(l)).collect(),
        budget_tightened: st.tightened(),
        cloud_points: cloud.len(),
        cloud_voxel_size: cloud.voxel_size(),
        stages,
    };
    let write_snapshot = |s: &Summary, cloud: &VoxelCloud| -> Result<()> {
        ply::write(&out.join("cloud.ply"), cloud.len(), cloud.points())?;
        let json = serde_json::to_vec_pretty(s)
            .map_err(|e| Error::new(format!("cannot encode summary: {e}")))?;
        crate::atomic::write_bytes(&out.join("summary.json"), &json)
    };

    crate::signal::install();
    // The frame loop runs on a pool thread, so the kernels split work without allocating.
    let result: Result<()> = par.install(|| {
        while frames < limit {
            if crate::signal::stop_requested() {
                return Err(Error::Interrupted(format!(
                    "interrupted after {frames} frame(s); every file in {} is complete up to there",
                    out.display()
                )));
            }
            let mark = prof.start();
            let next = source.next_frame(&mut rgb);
            dropped.store(source.dropped_frames(), std::sync::atomic::Ordering::Relaxed);
            let Some((name, r)) = next else {
                // A live source ends early on a stop request: report it as an interruption.
                if crate::signal::stop_requested() {
                    continue;
                }
                break;
            };
            match r {
                Ok(()) => {}
                Err(e @ Error::BadFrame { .. }) if a.skip_bad_frames => {
                    progress.note(&format!("skipping {e}"));
                    skipped += 1;
                    continue;
                }
                Err(e) => return Err(with_skip_hint(e)),
            }
            preprocess::to_chw(&rgb, h, w, &mut chw);
            prof.stop(crate::profile::CliStage::Preprocess, mark);
            let (mark, inside) = (prof.start(), prof.model_ticks());
            let t0 = Instant::now();
            let info = model
                .forward_frame_profiled(
                    &par,
                    &mut st,
                    &chw,
                    &mut ws,
                    FrameOutputs {
                        depth: &mut depth,
                        depth_conf: &mut depth_conf,
                        points: &mut points,
                        points_conf: &mut points_conf,
                    },
                    prof.core(),
                )
                .map_err(|e| Error::new(format!("frame {name}: {e}")))?;
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            lat.add(ms);
            prof.stop_model(mark, inside);
            let mark = prof.start();

            // The maps first, then the camera line that marks the frame complete.
            let [pd, pdc, pp, ppc] = output::map_paths(out, frames);
            npy::write_f32(&pd, &[h, w], &depth)?;
            npy::write_f32(&pdc, &[h, w], &depth_conf)?;
            npy::write_f32(&pp, &[h, w, 3], &points)?;
            npy::write_f32(&ppc, &[h, w], &points_conf)?;
            if let Some(p) = preview.as_mut() {
                p.write(frames, &rgb, &depth, &depth_conf)?;
            }
            for d in output::MAP_DIRS {
                crate::atomic::sync_dir(&out.join(d));
            }
            cams.append(&CameraLine {
                frame: frames,
                timestamp: crate::output::cameras::Timestamp::of(source.timestamp(), &name),
                file: name.clone(),
                pose_enc: info.pose_enc,
                extrinsic: info.extrinsic,
                intrinsic: info.intrinsic,
            })?;

            // The cloud: confident points, coloured by the input pixel.
            let thr = match a.conf_threshold {
                Some(t) => t,
                None => {
                    conf_scratch.copy_from_slice(&points_conf);
                    let mid = n / 2;
                    let (_, m, _) = conf_scratch.select_nth_unstable_by(mid, |x, y| x.total_cmp(y));
                    *m
                }
            };
            let keep = |i: usize| points_conf[i] >= thr;
            let pt = |i: usize| [points[3 * i], points[3 * i + 1], points[3 * i + 2]];
            cloud.seed_voxel(
                (0..n)
                    .filter(|&i| keep(i))
                    .map(pt)
                    .filter(|p| p.iter().all(|v| v.is_finite())),
            );
            for i in (0..n).filter(|&i| keep(i)) {
                cloud.add(pt(i), [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]]);
            }

            progress.frame(&FrameReport {
                index: frames,
                file: &name,
                latency_ms: ms,
                kv_tokens: st.kv_tokens() as u64,
                kv_capacity: st.kv_capacity_tokens(),
            });
            frames += 1;
            if a.cloud_every > 0 && frames.is_multiple_of(a.cloud_every) {
                write_snapshot(
                    &make_summary("running", None, frames, skipped, &lat, &st, &cloud, prof.report()),
                    &cloud,
                )?;
            }
            prof.stop(crate::profile::CliStage::WriteOutputs, mark);
        }
        Ok(())
    });
    crate::atomic::sync_dir(out);
    match result {
        Ok(()) => {
            if frames == 0 {
                let s = make_summary(
                    "failed",
                    Some("no frame could be processed".into()),
                    0,
                    skipped,
                    &lat,
                    &st,
                    &cloud,
                    prof.report(),
                );
                write_snapshot(&s, &cloud)?;
                return Err(Error::new(
                    "no frame could be processed (every frame was skipped)",
                ));
            }
            let s = make_summary("complete", None, frames, skipped, &lat, &st, &cloud, prof.report());
            write_snapshot(&s, &cloud)?;
            Ok(s)
        }
        Err(e) => {
            // Leave a consistent record of what was done before the failure.
            let status = if matches!(e, Error::Interrupted(_)) {
                "interrupted"
            } else {
                "failed"
            };
            let s = make_summary(
                status,
                Some(e.to_string()),
                frames,
                skipped,
                &lat,
                &st,
                &cloud,
                prof.report(),
            );
            let _ = write_snapshot(&s, &cloud);
            Err(e)
        }
    }
}

/// `ivggt run`.
pub fn run(args: &crate::cli::RunArgs) -> Result<Summary> {
    crate::memory::program_bytes();
    if args.width == 0 || !args.width.is_multiple_of(preprocess::PATCH) {
        return Err(Error::new(format!(
            "--width {}: must be a positive multiple of {}",
            args.width,
            preprocess::PATCH
        )));
    }
    let mf = crate::model::open(&args.model, args.config.as_deref())?;
    let model = crate::model::load(&mf)?;
    let (mut src, notes) = crate::source::open(args)?;
    let progress = Progress::new(src.len_hint(), !args.stream.no_progress_bar);
    for n in mf.file.notes() {
        progress.note(&format!("{}: {n}", args.model.display()));
    }
    for n in &notes {
        progress.note(n);
    }
    let label = ModelLabel {
        name: args.model.display().to_string(),
        bytes: model.weight_bytes(),
        file: Some(&mf.file),
    };
    let r = stream(
        model,
        &label,
        &mut *src,
        &args.stream,
        &args.output,
        &progress,
    );
    progress.finish();
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kv_memory_budget_is_the_largest_that_fits() {
        let cfg = ModelConfig::TINY;
        for kv_dtype in [ivggt_core::kv::KvDtype::F16, ivggt_core::kv::KvDtype::I8] {
        let opts = StreamOptions { kv_dtype, ..StreamOptions::DEFAULT };
        for bytes in [2_000_000u64, 10_000_000, 123_456_789] {
            let b = budget_for_memory(&cfg, 56, 84, 2, &opts, bytes).unwrap();
            let size = |b: u64| {
                stream_sizes(
                    &cfg,
                    56,
                    84,
                    2,
                    &StreamOptions {
                        total_budget: b,
                        ..opts
                    },
                )
                .kv_arena_bytes
            };
            assert!(size(b) <= bytes && size(b + 1) > bytes, "{bytes}: {b}");
        }
        assert_eq!(budget_for_memory(&cfg, 56, 84, 2, &opts, 1000), None);
        }
        // int8 KV fits more tokens in the same bytes: 96 bytes a token here against f16's 128.
        let f16 = budget_for_memory(&cfg, 56, 84, 2, &StreamOptions::DEFAULT, 123_456_789).unwrap();
        let i8 = budget_for_memory(&cfg, 56, 84, 2, &StreamOptions { kv_dtype: ivggt_core::kv::KvDtype::I8, ..StreamOptions::DEFAULT }, 123_456_789).unwrap();
        assert!(i8 > f16 * 13 / 10, "int8 {i8} vs f16 {f16}");
    }
}
