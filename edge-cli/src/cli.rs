//! The command line (clap derive).

use crate::preprocess::Mode;
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "ivggt",
    version,
    about = "Stream images into depth, points and cameras (InfiniteVGGT / StreamVGGT)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Stream frames (a folder of png/jpg, a video, a camera, a URL, stdin) through a model into per-frame depth, points and cameras.
    Run(RunArgs),
    /// Build a small untrained model, render a synthetic room and stream it (no files needed).
    Demo(DemoArgs),
    /// Show a model file's configuration, parameters, and the memory a stream would need.
    Info(InfoArgs),
    /// Convert a checkpoint (.pth or .safetensors) to an ivggt model file (f32, f16 or int8).
    Convert(ConvertArgs),
    /// Score a run's outputs against ground truth (point cloud, depth, poses).
    Eval(ivggt_eval::cli::EvalArgs),
    /// Write one self-contained HTML page showing a run's cloud, cameras and previews (works offline).
    View(crate::view::ViewArgs),
}

/// Storage type of the KV caches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KvArg {
    F32,
    F16,
    /// int8 with an f32 scale per (token, head): 0.53x the f16 arena.
    #[value(name = "int8", alias = "i8")]
    I8,
}

impl KvArg {
    pub fn dtype(self) -> ivggt_core::kv::KvDtype {
        match self {
            KvArg::F32 => ivggt_core::kv::KvDtype::F32,
            KvArg::F16 => ivggt_core::kv::KvDtype::F16,
            KvArg::I8 => ivggt_core::kv::KvDtype::I8,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            KvArg::F32 => "f32",
            KvArg::F16 => "f16",
            KvArg::I8 => "int8",
        }
    }
}

/// The worker pool the kernels fan out through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PoolArg {
    /// rayon: idle workers sleep at once (the better neighbour on a shared machine).
    Rayon,
    /// Workers spin 2 ms for the next call before sleeping (fewer wake-ups: faster on a box
    /// that runs only this).
    Spin,
}

impl PoolArg {
    /// The executor of this kind for `threads` workers (0 = one per core).
    pub fn executor(self, threads: usize) -> Result<crate::exec::Executor, String> {
        match self {
            PoolArg::Rayon => crate::exec::pool(threads),
            PoolArg::Spin => crate::exec::spinning_pool(threads),
        }
    }
}

/// How the KV arenas are sized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ArenaArg {
    /// No larger than a stream of known length (a folder, --max-frames) can fill.
    Fit,
    /// For the whole budget, as an endless (live) stream needs.
    Full,
}

/// Weight type assumed by `info` without a model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WeightsArg {
    F32,
    F16,
    #[value(name = "int8", alias = "i8")]
    I8,
}

/// The arithmetic of the model's dense layers (`--compute`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ComputeArg {
    /// The fastest this CPU has for the file's weights: int8 for int8 files and bf16 for f32/f16
    /// files where the CPU has a kernel for it beyond the portable one, else f32.
    Auto,
    /// f32 arithmetic (int8 weights dequantised: the exact path).
    F32,
    /// bf16 operands, f32 sums (f32 and f16 files; weights rounded to bf16 once, at load).
    Bf16,
    /// int8 operands, i32 sums (int8 files; activations quantised per row).
    #[value(name = "int8", alias = "i8")]
    Int8,
}

/// The options `run` and `demo` share: memory, threads, outputs.
#[derive(Debug, Clone, Args)]
pub struct StreamArgs {
    /// Total KV token budget over all layers (upstream's total_budget).
    #[arg(
        long,
        value_name = "TOKENS",
        default_value_t = 1_200_000,
        conflicts_with = "kv_memory"
    )]
    pub budget: u64,
    /// Instead of --budget: the largest budget whose KV arena fits in BYTES (suffixes K, M, G, Ki, Mi, Gi).
    #[arg(long, value_name = "BYTES", value_parser = parse_bytes)]
    pub kv_memory: Option<u64>,
    /// Camera-head KV tokens kept per trunk block (upstream keeps all: 4 per frame).
    #[arg(long, value_name = "TOKENS", default_value_t = ivggt_core::model::StreamOptions::DEFAULT.camera_budget)]
    pub camera_budget: u64,
    /// Storage type of the KV caches.
    #[arg(long, value_enum, default_value_t = KvArg::F16)]
    pub kv: KvArg,
    /// Size the KV arenas for a stream of known length (fit) or for the whole budget (full).
    #[arg(long, value_enum, default_value_t = ArenaArg::Fit)]
    pub arena: ArenaArg,
    /// Before frame 1: check the memory forecast against what the box has free, and touch every
    /// page of the arenas and the workspace, so a box without the memory fails at start.
    #[arg(long)]
    pub prefault: bool,
    /// With --prefault: also lock the arenas and the workspace in RAM (mlock).
    #[arg(long, requires = "prefault")]
    pub lock_memory: bool,
    /// Worker threads (0 = one per core).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub threads: usize,
    /// Worker pool: rayon, or spin (workers wait 2 ms for the next call; for a dedicated box).
    #[arg(long, value_enum, default_value_t = PoolArg::Rayon)]
    pub pool: PoolArg,
    /// Arithmetic of the transformer's dense layers: auto, f32, bf16 (f32/f16 files) or int8 (int8 files).
    #[arg(long, value_enum, default_value_t = ComputeArg::Auto)]
    pub compute: ComputeArg,
    /// Stop after N frames.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<u64>,
    /// Points whose confidence is below X are left out of cloud.ply (default: each frame's median).
    #[arg(long, value_name = "X")]
    pub conf_threshold: Option<f32>,
    /// Write into an output folder that is not empty (only ivggt's own file names are overwritten).
    #[arg(long)]
    pub force: bool,
    /// Most voxels in cloud.ply; when full, the voxel size doubles.
    #[arg(long, value_name = "N", default_value_t = 500_000)]
    pub cloud_points: usize,
    /// Rewrite cloud.ply and summary.json every N frames (and at the end).
    #[arg(long, value_name = "N", default_value_t = 25)]
    pub cloud_every: u64,
    /// Note and skip frames that do not decode, instead of stopping.
    #[arg(long)]
    pub skip_bad_frames: bool,
    /// Plain progress lines even on a terminal.
    #[arg(long)]
    pub no_progress_bar: bool,
    #[command(flatten)]
    pub preview: crate::output::preview::PreviewArgs,
    /// Time each stage (preprocessing, DINOv2, frame and global blocks, heads, outputs): a table at the end and "stages" in summary.json.
    #[arg(long)]
    pub profile: bool,
}

#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Model file (.safetensors from `ivggt convert`, or an upstream .pth / .safetensors checkpoint).
    #[arg(long, short = 'm', value_name = "M")]
    pub model: PathBuf,
    /// Model configuration JSON (upstream's config fields), for a checkpoint that has none.
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Folder of frames (taken in name order), a video file, `-` (a YUV4MPEG2 or JPEG/PNG stream on stdin), a camera (/dev/videoN) or a URL (rtsp://, http(s)://).
    #[arg(long, short = 'i', value_name = "INPUT")]
    pub input: PathBuf,
    /// Output folder.
    #[arg(long, short = 'o', value_name = "OUT")]
    pub output: PathBuf,
    /// Target width (pad: longest side) in pixels, a multiple of 14.
    #[arg(long, value_name = "PX", default_value_t = 518)]
    pub width: usize,
    /// crop: width = target, centre-crop the height; pad: longest side = target, pad to a white square.
    #[arg(long, value_enum, default_value_t = Mode::Crop)]
    pub mode: Mode,
    #[command(flatten)]
    pub stream: StreamArgs,
    #[command(flatten)]
    pub live: crate::source::LiveArgs,
}

#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, short = 'o', value_name = "OUT")]
    pub output: PathBuf,
    /// Frames to render.
    #[arg(long, value_name = "N", default_value_t = 8)]
    pub frames: u64,
    /// Frame width in pixels (a multiple of 14); the height is two thirds of it.
    #[arg(long, value_name = "PX", default_value_t = 84)]
    pub width: usize,
    /// Seed of the synthetic weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub stream: StreamArgs,
}

#[derive(Debug, Clone, Args)]
pub struct InfoArgs {
    /// Model file (leave out with --published or --config to size a stream without weights).
    #[arg(value_name = "M", required_unless_present_any = ["published", "config"])]
    pub model: Option<PathBuf>,
    /// No model file: the published StreamVGGT configuration (1024 wide, 24 layers).
    #[arg(long, conflicts_with = "model")]
    pub published: bool,
    /// Model configuration JSON (upstream's config fields), for a checkpoint that has none.
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Total KV token budget to size the arena for.
    #[arg(long, value_name = "TOKENS", default_value_t = 1_200_000)]
    pub budget: u64,
    #[arg(long, value_name = "TOKENS", default_value_t = ivggt_core::model::StreamOptions::DEFAULT.camera_budget)]
    pub camera_budget: u64,
    /// Frame height in pixels.
    #[arg(long, value_name = "PX", default_value_t = 392)]
    pub height: usize,
    /// Frame width in pixels.
    #[arg(long, value_name = "PX", default_value_t = 518)]
    pub width: usize,
    #[arg(long, value_enum, default_value_t = KvArg::F16)]
    pub kv: KvArg,
    /// Without a model file: the weight type to forecast (as `ivggt convert --dtype` writes it).
    #[arg(long, value_enum, default_value_t = WeightsArg::F16, conflicts_with = "model")]
    pub weights: WeightsArg,
    /// Most voxels in cloud.ply (as `run --cloud-points`), for the output-buffer forecast.
    #[arg(long, value_name = "N", default_value_t = 500_000)]
    pub cloud_points: usize,
    /// Stream length, when known (caps the arena).
    #[arg(long, value_name = "N")]
    pub frames: Option<u64>,
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub threads: usize,
    /// The dense layers' arithmetic to plan for (as `run --compute`).
    #[arg(long, value_enum, default_value_t = ComputeArg::Auto)]
    pub compute: ComputeArg,
}

/// Target weight type of `convert`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
    #[value(name = "int8", alias = "i8")]
    I8,
}

#[derive(Debug, Clone, Args)]
pub struct ConvertArgs {
    /// Upstream checkpoint (.pth or .safetensors).
    #[arg(long, short = 'i', value_name = "X")]
    pub input: PathBuf,
    /// Model file to write (.safetensors).
    #[arg(long, short = 'o', value_name = "Y")]
    pub output: PathBuf,
    /// Weight type of the matrices.
    #[arg(long, value_enum, default_value_t = DtypeArg::F16)]
    pub dtype: DtypeArg,
    /// Model configuration JSON (upstream's config fields), for a checkpoint that has none.
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
}

/// `1200`, `512M`, `1.5G`, `64Ki`, `2GiB` → bytes.
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a byte count (e.g. 800M, 2G, 1073741824)"))?;
    let mul: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" => 1e3,
        "m" | "mb" => 1e6,
        "g" | "gb" => 1e9,
        "ki" | "kib" => 1024.0,
        "mi" | "mib" => 1024.0 * 1024.0,
        "gi" | "gib" => 1024.0 * 1024.0 * 1024.0,
        _ => {
            return Err(format!(
                "`{s}`: unknown unit `{unit}` (use K, M, G, Ki, Mi, Gi)"
            ))
        }
    };
    let b = v * mul;
    if !(0.0..1.8e19).contains(&b) {
        return Err(format!("`{s}` is out of range"));
    }
    Ok(b as u64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn bytes() {
        assert_eq!(super::parse_bytes("1200"), Ok(1200));
        assert_eq!(super::parse_bytes("512M"), Ok(512_000_000));
        assert_eq!(super::parse_bytes("1.5G"), Ok(1_500_000_000));
        assert_eq!(super::parse_bytes("64Ki"), Ok(65536));
        assert!(super::parse_bytes("lots").is_err());
        assert!(super::parse_bytes("5X").is_err());
    }
}
