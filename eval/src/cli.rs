//! `ivggt eval`: arguments, the evaluation pipeline, the printed table and the JSON report.
//!
//! Pipeline for clouds: read both clouds → reject empty/non-finite → optional
//! `--init-transform` on the prediction → optional voxel downsampling, statistical outlier
//! removal, count equalisation and `--max-points` subsampling of each cloud → alignment
//! (`--align`) → metrics on the aligned prediction against the ground truth.

use crate::align::{centroid_rms_init, icp, umeyama, IcpMethod, IcpParams, IcpResult, Sim3};
use crate::cloud_io::{read_cloud, write_ply_binary};
use crate::depth::{evaluate_depth_files, list_files, read_gt_depth, DepthAlign, DepthMetrics};
use crate::error::{read_bytes, EvalError};
use crate::filter::{random_subsample, remove_statistical_outliers, validate, voxel_downsample};
use crate::global_reg::{global_registration, GlobalRegistration};
use crate::knn::Knn;
use crate::metrics::{cloud_metrics_with, median, CloudMetrics};
use crate::normals::estimate_normals;
use crate::normals::DEFAULT_K;
use crate::npy::read_npy;
use crate::pose::{pose_metrics, read_tum, Pose, PoseMetrics};
use crate::run_dir::{Camera, RunDir};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// How the predicted cloud is brought into the ground truth's frame before cloud metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlignMode {
    /// `gt-pose` if its inputs are all given, else `cameras` if predicted cameras and
    /// `--gt-poses` are, else `cloud`.
    Auto,
    /// 7-Scenes protocol: Umeyama Sim(3) on per-pixel correspondences between the predicted
    /// point maps (`points/`) and points unprojected from `--gt-depth` with `--gt-poses` and
    /// `--gt-intrinsics`, then rigid point-to-point ICP.
    GtPose,
    /// Umeyama Sim(3) on camera centres (predicted `cameras.jsonl` vs `--gt-poses`), then rigid ICP.
    Cameras,
    /// Upstream's default 7-Scenes / NRGBD path (`Regr3D_t_ScaleShiftInv`, no `--use_proj`):
    /// both clouds in their first camera's frame (first predicted camera, first `--gt-poses`
    /// pose), each shifted by its median depth (z), the prediction scaled by the ratio of median
    /// distances to the per-axis median centre, then rigid ICP. Upstream takes the medians over
    /// the same masked pixels of both; here over each cloud's points.
    FirstCamera,
    /// Cloud only: global registration from any pose (or, with `--cloud-init centroid`, the
    /// centroid and RMS-scale start with identity rotation), then ICP that also refines scale.
    Cloud,
    /// Clouds are compared as they are.
    None,
}

/// How `--align cloud` finds the starting point of its ICP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum CloudInit {
    /// Global registration ([`crate::global_reg`]): any rotation, any scale.
    Global,
    /// Centroids and RMS radii matched, identity rotation: for predictions already oriented
    /// like the ground truth (e.g. by `--init-transform`).
    Centroid,
}

/// Arguments of `ivggt eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// An `ivggt run` output folder (cloud.ply, depth/, points/, cameras.jsonl) or a point cloud
    /// file (.ply / .pcd).
    #[arg(long, value_name = "PRED")]
    pub pred: PathBuf,
    /// Ground-truth point cloud (PLY ascii/binary, PCD ascii/binary/binary_compressed).
    #[arg(long, value_name = "G")]
    pub gt_cloud: Option<PathBuf>,
    /// Build both clouds from per-pixel maps instead of files, as upstream's 7-Scenes / NRGBD
    /// eval does: the prediction from `PRED/points/`, the ground truth by unprojecting
    /// `--gt-depth` with `--gt-poses` and `--gt-intrinsics`, at the pixels where both are valid.
    #[arg(long, conflicts_with = "gt_cloud")]
    pub clouds_from_maps: bool,
    /// With `--clouds-from-maps` and `--align gt-pose`: use only the central N×N pixels of each
    /// predicted map (upstream: 224).
    #[arg(long, value_name = "N")]
    pub center_crop: Option<usize>,
    /// Folder of ground-truth depth maps, one per frame, paired with the predictions in sorted
    /// order: 16-bit PNG (divided by --depth-scale; 0 = invalid) or .npy in metres.
    #[arg(long, value_name = "DIR")]
    pub gt_depth: Option<PathBuf>,
    /// Divisor turning 16-bit PNG depth into metres (7-Scenes, NRGBD: 1000; TUM, Bonn: 5000).
    #[arg(long, value_name = "S", default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// Ground-truth depth at or beyond this (metres) is ignored (upstream: 70 for Sintel/Bonn).
    #[arg(long, value_name = "M")]
    pub max_depth: Option<f64>,
    /// Per-sequence depth alignment.
    #[arg(long, value_enum, default_value_t = DepthAlign::Median)]
    pub depth_align: DepthAlign,
    /// Clip the aligned predicted depth to at most this (metres) before the depth metrics, as
    /// upstream's Sintel evaluation does (`post_clip_max`, 70).
    #[arg(long, value_name = "M")]
    pub clip_pred_max: Option<f64>,
    /// Ground-truth trajectory, TUM format (`timestamp tx ty tz qx qy qz qw`, world-from-camera),
    /// one pose per frame in order.
    #[arg(long, value_name = "TRAJ")]
    pub gt_poses: Option<PathBuf>,
    /// Intrinsics of the ground-truth depth maps, `fx,fy,cx,cy` in their pixels (needed by
    /// `--align gt-pose`; 7-Scenes: 585,585,320,240).
    #[arg(long, value_name = "FX,FY,CX,CY", value_parser = parse_intrinsics)]
    pub gt_intrinsics: Option<[f64; 4]>,
    /// Where to write the JSON report (atomically: temporary file, then rename).
    #[arg(long, value_name = "FILE")]
    pub json: PathBuf,
    /// Cloud alignment before the cloud metrics.
    #[arg(long, value_enum, default_value_t = AlignMode::Auto)]
    pub align: AlignMode,
    /// Starting point of `--align cloud`'s ICP.
    #[arg(long, value_enum, default_value_t = CloudInit::Global)]
    pub cloud_init: CloudInit,
    /// A 3x4 or 4x4 row-major similarity (text, whitespace/comma separated) applied to the
    /// predicted cloud first, e.g. Long3D's camera-to-LiDAR extrinsic.
    #[arg(long, value_name = "FILE")]
    pub init_transform: Option<PathBuf>,
    /// Voxel size for downsampling both clouds (0 = off; Long3D protocol: 0.015).
    #[arg(long, value_name = "V", default_value_t = 0.0)]
    pub voxel_size: f64,
    /// Statistical outlier removal: neighbours per point (0 = off; Long3D protocol: 100).
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub outlier_neighbors: usize,
    /// Statistical outlier removal: points beyond mean + this × std are removed.
    #[arg(long, value_name = "R", default_value_t = 1.0)]
    pub outlier_std: f64,
    /// Randomly subsample the larger cloud to the smaller one's size (Long3D protocol).
    #[arg(long)]
    pub equalize_counts: bool,
    /// Cap on points per cloud (uniform random subset, seeded; 0 = no cap).
    #[arg(long, value_name = "N", default_value_t = 1_000_000)]
    pub max_points: usize,
    /// ICP iterations (0 = no ICP; 7-Scenes protocol: 30, Long3D: 200).
    #[arg(long, value_name = "N", default_value_t = 30)]
    pub icp_iters: usize,
    /// ICP correspondence distance in ground-truth units (7-Scenes: 0.1, Long3D: 0.05).
    #[arg(long, value_name = "D", default_value_t = 0.1)]
    pub icp_threshold: f64,
    /// ICP error metric [default: point-to-point for `--align gt-pose` and `first-camera`
    /// (upstream 7-Scenes), point-to-plane otherwise (upstream Long3D)].
    #[arg(long, value_enum)]
    pub icp_method: Option<IcpMethod>,
    /// Neighbours for PCA normal estimation.
    #[arg(long, value_name = "K", default_value_t = DEFAULT_K)]
    pub normal_k: usize,
    /// Drop NaN/inf points instead of rejecting the cloud.
    #[arg(long)]
    pub drop_nonfinite: bool,
    /// Seed of the random subsampling.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Also write the aligned, preprocessed prediction as a binary PLY.
    #[arg(long, value_name = "FILE")]
    pub save_aligned: Option<PathBuf>,
    /// Do not print the table.
    #[arg(long)]
    pub quiet: bool,
}

impl EvalArgs {
    /// Arguments with every default, for library callers and tests.
    pub fn new(pred: impl Into<PathBuf>, json: impl Into<PathBuf>) -> Self {
        EvalArgs {
            pred: pred.into(),
            gt_cloud: None,
            clouds_from_maps: false,
            center_crop: None,
            gt_depth: None,
            depth_scale: 1000.0,
            max_depth: None,
            depth_align: DepthAlign::Median,
            clip_pred_max: None,
            gt_poses: None,
            gt_intrinsics: None,
            json: json.into(),
            align: AlignMode::Auto,
            cloud_init: CloudInit::Global,
            init_transform: None,
            voxel_size: 0.0,
            outlier_neighbors: 0,
            outlier_std: 1.0,
            equalize_counts: false,
            max_points: 1_000_000,
            icp_iters: 30,
            icp_threshold: 0.1,
            icp_method: None,
            normal_k: DEFAULT_K,
            drop_nonfinite: false,
            seed: 42,
            save_aligned: None,
            quiet: true,
        }
    }
}

fn parse_intrinsics(s: &str) -> Result<[f64; 4], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|_| format!("'{t}' is not a number")))
        .collect::<Result<_, _>>()?;
    if v.len() != 4 || !v.iter().all(|x| x.is_finite()) || v[0] <= 0.0 || v[1] <= 0.0 {
        return Err("expected fx,fy,cx,cy with positive focal lengths".into());
    }
    Ok([v[0], v[1], v[2], v[3]])
}

/// Details of the cloud evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct CloudDetails {
    pub metrics: CloudMetrics,
    pub align_mode: AlignMode,
    /// Total transform applied to the prediction (after `--init-transform`).
    pub alignment: Sim3,
    /// Rotation angle of `alignment`, degrees.
    pub alignment_angle_deg: f64,
    /// `--align cloud` with `--cloud-init global`: what global registration found (ICP's start).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub global_registration: Option<GlobalRegistration>,
    pub icp: Option<IcpResult>,
    pub icp_method: Option<IcpMethod>,
    pub pred_points: usize,
    pub gt_points: usize,
    pub pred_points_read: usize,
    pub gt_points_read: usize,
}

/// The JSON report. Absent metrics are omitted.
#[derive(Debug, Clone, Serialize, Default)]
pub struct EvalReport {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acc_mean: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acc_median: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub comp_mean: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub comp_median: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nc_mean: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nc_median: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chamfer: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub abs_rel: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delta_1_25: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ate: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_trans: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_rot: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cloud: Option<CloudDetails>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth: Option<DepthMetrics>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poses: Option<PoseMetrics>,
    /// Things a reader of the numbers should know (subsampling, dropped points, the alignment
    /// `auto` chose); also printed under the table.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// Runs the evaluation, prints the table (unless `quiet`) and writes the JSON report.
pub fn run(args: &EvalArgs) -> Result<EvalReport, EvalError> {
    let report = evaluate(args)?;
    if !args.quiet {
        print!("{}", format_table(&report));
    }
    write_json_atomic(&args.json, &report)?;
    Ok(report)
}

/// The evaluation without any output.
pub fn evaluate(args: &EvalArgs) -> Result<EvalReport, EvalError> {
    if args.gt_cloud.is_none() && !args.clouds_from_maps && args.gt_depth.is_none() && args.gt_poses.is_none() {
        return Err(EvalError::input("nothing to evaluate: give --gt-cloud, --gt-depth and/or --gt-poses"));
    }
    if args.clouds_from_maps && args.gt_cloud.is_some() {
        return Err(EvalError::input("--clouds-from-maps builds both clouds; do not also give --gt-cloud"));
    }
    if !(args.depth_scale > 0.0) || !args.depth_scale.is_finite() {
        return Err(EvalError::input(format!("--depth-scale must be positive, got {}", args.depth_scale)));
    }
    if !(args.icp_threshold > 0.0) {
        return Err(EvalError::input(format!("--icp-threshold must be positive, got {}", args.icp_threshold)));
    }
    let meta = std::fs::metadata(&args.pred).map_err(|e| EvalError::io(&args.pred, e))?;
    let run = meta.is_dir().then(|| RunDir { root: args.pred.clone() });
    let need_run = |what: &str| -> Result<&RunDir, EvalError> {
        run.as_ref().ok_or_else(|| {
            EvalError::input(format!("{what} needs --pred to be an `ivggt run` folder, {} is a file", args.pred.display()))
        })
    };
    let mut report = EvalReport::default();

    let mut cameras: Option<Vec<Camera>> = None;
    let mut gt_poses: Option<Vec<Pose>> = None;
    if let Some(tp) = &args.gt_poses {
        let r = need_run("--gt-poses")?;
        let cams = r.cameras()?;
        let gt = read_tum(tp)?;
        let pred: Vec<Pose> = cams.iter().map(|c| c.pose).collect();
        let pm = pose_metrics(&pred, &gt, &r.cameras_path().display().to_string(), &tp.display().to_string())?;
        report.ate = Some(pm.ate);
        report.rpe_trans = Some(pm.rpe_trans);
        report.rpe_rot = Some(pm.rpe_rot);
        report.poses = Some(pm);
        cameras = Some(cams);
        gt_poses = Some(gt);
    }

    if let Some(gd) = &args.gt_depth {
        let r = need_run("--gt-depth")?;
        let pred = r.depth_files()?;
        let gt = list_files(gd, &["png", "npy"])?;
        let dm = evaluate_depth_files(&pred, &gt, args.depth_scale, args.max_depth, args.depth_align, args.clip_pred_max, &r.depth_dir(), gd)?;
        report.abs_rel = Some(dm.abs_rel);
        report.delta_1_25 = Some(dm.delta_1_25);
        report.depth = Some(dm);
    }

    if args.gt_cloud.is_some() || args.clouds_from_maps {
        let (pred_raw, gt_raw, pred_name, gt_name) = if let Some(gc) = &args.gt_cloud {
            let pred_path = match &run {
                Some(r) => r.cloud(),
                None => args.pred.clone(),
            };
            (read_cloud(&pred_path)?, read_cloud(gc)?, pred_path.display().to_string(), gc.display().to_string())
        } else {
            let r = need_run("--clouds-from-maps")?;
            let (Some(gd), Some(gp), Some(k)) = (&args.gt_depth, &gt_poses, args.gt_intrinsics) else {
                return Err(EvalError::input("--clouds-from-maps needs --gt-depth, --gt-poses and --gt-intrinsics"));
            };
            let (p, g) = pixel_correspondences(r, gd, gp, k, args.depth_scale, args.max_depth, usize::MAX, args.center_crop)?;
            (p, g, r.points_dir().display().to_string(), gd.display().to_string())
        };
        let (pred_read, gt_read) = (pred_raw.len(), gt_raw.len());
        let mut pred = validate(&pred_name, pred_raw, args.drop_nonfinite)?;
        let mut gt = validate(&gt_name, gt_raw, args.drop_nonfinite)?;
        let pre = match &args.init_transform {
            Some(p) => read_transform(p)?,
            None => Sim3::identity(),
        };
        if args.init_transform.is_some() {
            pred = pre.apply_all(&pred);
        }
        for (name, read, kept) in [("prediction", pred_read, pred.len()), ("ground truth", gt_read, gt.len())] {
            if kept < read {
                report.notes.push(format!("{name}: dropped {} non-finite of {read} points", read - kept));
            }
        }
        let before = (pred.len(), gt.len());
        pred = preprocess(pred, args, args.seed);
        gt = preprocess(gt, args, args.seed.wrapping_add(1));
        if args.equalize_counts {
            let n = pred.len().min(gt.len());
            pred = random_subsample(&pred, n, args.seed.wrapping_add(2));
            gt = random_subsample(&gt, n, args.seed.wrapping_add(3));
        }
        for (name, b, a) in [("prediction", before.0, pred.len()), ("ground truth", before.1, gt.len())] {
            if a != b {
                report.notes.push(format!(
                    "{name}: {b} points reduced to {a} by preprocessing (--voxel-size, --outlier-neighbors, --equalize-counts, --max-points)"
                ));
            }
        }
        for (name, c) in [(&pred_name, &pred), (&gt_name, &gt)] {
            if c.len() < 3 {
                return Err(EvalError::input(format!(
                    "{name}: {} point{} after preprocessing; at least 3 are needed to estimate normals and align",
                    c.len(),
                    if c.len() == 1 { "" } else { "s" }
                )));
            }
        }

        let have_gt_pose_inputs = run.as_ref().is_some_and(|r| r.points_dir().is_dir())
            && args.gt_depth.is_some()
            && gt_poses.is_some()
            && args.gt_intrinsics.is_some();
        let mode = match args.align {
            AlignMode::Auto if have_gt_pose_inputs => AlignMode::GtPose,
            AlignMode::Auto if cameras.is_some() && gt_poses.is_some() => AlignMode::Cameras,
            AlignMode::Auto => AlignMode::Cloud,
            m => m,
        };
        if args.align == AlignMode::Auto {
            report.notes.push(format!("--align auto chose {}", align_name(mode)));
        }
        let tree = Knn::new(&gt);
        let method = args.icp_method.unwrap_or(if matches!(mode, AlignMode::GtPose | AlignMode::FirstCamera) {
            IcpMethod::PointToPoint
        } else {
            IcpMethod::PointToPlane
        });
        let mut icp_params =
            IcpParams { max_dist: args.icp_threshold, max_iter: args.icp_iters, with_scale: false, rel_tol: 1e-6, method };
        let mut global = None;
        let init = match mode {
            AlignMode::GtPose => {
                let r = need_run("--align gt-pose")?;
                let (Some(gd), Some(gp), Some(k)) = (&args.gt_depth, &gt_poses, args.gt_intrinsics) else {
                    return Err(EvalError::input("--align gt-pose needs --gt-depth, --gt-poses and --gt-intrinsics"));
                };
                let (src, dst) =
                    pixel_correspondences(r, gd, gp, k, args.depth_scale, args.max_depth, 200_000, args.center_crop)?;
                let fit = umeyama(&src, &dst, true).map_err(|e| EvalError::input(format!("--align gt-pose: {e}")))?;
                // The fit is for the untransformed point maps.
                fit.compose(&pre.inverse())
            }
            AlignMode::Cameras => {
                let pm = report.poses.as_ref().ok_or_else(|| {
                    EvalError::input("--align cameras needs --gt-poses and predicted cameras (an `ivggt run` folder)")
                })?;
                // The camera fit is for the untransformed prediction.
                pm.alignment.compose(&pre.inverse())
            }
            AlignMode::FirstCamera => {
                let (Some(cams), Some(gp)) = (&cameras, &gt_poses) else {
                    return Err(EvalError::input(
                        "--align first-camera needs --gt-poses and predicted cameras (an `ivggt run` folder)",
                    ));
                };
                first_camera_init(&pre.inverse().apply_all(&pred), &gt, &cams[0].pose, &gp[0])?.compose(&pre.inverse())
            }
            AlignMode::Cloud => {
                icp_params.with_scale = true;
                match args.cloud_init {
                    CloudInit::Global => {
                        let g = global_registration(&pred, &gt, args.seed)?;
                        global = Some(g);
                        g.transform
                    }
                    CloudInit::Centroid => centroid_rms_init(&pred, &gt)?,
                }
            }
            AlignMode::None | AlignMode::Auto => Sim3::identity(),
        };
        // Ground-truth normals serve both point-to-plane ICP and normal consistency.
        let gt_normals = estimate_normals(&gt, &tree, args.normal_k);
        let (t, icp_res) = if mode != AlignMode::None && args.icp_iters > 0 {
            let r = icp(&pred, &gt, &tree, Some(&gt_normals), init, &icp_params)?;
            (r.transform, Some(r))
        } else {
            (init, None)
        };
        let aligned = t.apply_all(&pred);
        if let Some(p) = &args.save_aligned {
            write_ply_binary(p, &aligned, None)?;
        }
        let m = cloud_metrics_with(&aligned, &gt, &tree, &gt_normals, args.normal_k);
        report.acc_mean = Some(m.acc_mean);
        report.acc_median = Some(m.acc_median);
        report.comp_mean = Some(m.comp_mean);
        report.comp_median = Some(m.comp_median);
        report.nc_mean = Some(m.nc_mean);
        report.nc_median = Some(m.nc_median);
        report.chamfer = Some(m.chamfer);
        report.cloud = Some(CloudDetails {
            metrics: m,
            align_mode: mode,
            alignment: t,
            alignment_angle_deg: t.rotation_angle_rad().to_degrees(),
            global_registration: global,
            icp: icp_res,
            icp_method: icp_res.map(|_| method),
            pred_points: aligned.len(),
            gt_points: gt.len(),
            pred_points_read: pred_read,
            gt_points_read: gt_read,
        });
    }
    Ok(report)
}

fn align_name(m: AlignMode) -> &'static str {
    match m {
        AlignMode::Auto => "auto",
        AlignMode::GtPose => "gt-pose",
        AlignMode::Cameras => "cameras",
        AlignMode::FirstCamera => "first-camera",
        AlignMode::Cloud => "cloud",
        AlignMode::None => "none",
    }
}

fn pose_sim(p: &Pose) -> Sim3 {
    Sim3 { scale: 1.0, rotation: p.r, translation: p.t }
}

fn shift_z(z: f64) -> Sim3 {
    Sim3 { translation: [0.0, 0.0, z], ..Sim3::identity() }
}

/// Median depth and median distance to the per-axis median centre, after the depth shift.
fn median_shift_scale(pts: &[[f64; 3]]) -> (f64, f64) {
    let col = |k: usize| pts.iter().map(|p| p[k]).collect::<Vec<f64>>();
    let z0 = median(&col(2));
    let c = [median(&col(0)), median(&col(1)), median(&col(2)) - z0];
    let d: Vec<f64> = pts.iter().map(|p| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - z0 - c[2]).powi(2)).sqrt()).collect();
    (z0, median(&d))
}

/// The `first-camera` initial transform (prediction world → ground-truth world); see
/// [`AlignMode::FirstCamera`]. `pred_cam0` and `gt_cam0` are world-from-camera.
pub fn first_camera_init(pred: &[[f64; 3]], gt: &[[f64; 3]], pred_cam0: &Pose, gt_cam0: &Pose) -> Result<Sim3, EvalError> {
    let to_pc = pose_sim(pred_cam0).inverse();
    let to_gc = pose_sim(gt_cam0).inverse();
    let (zp, sp) = median_shift_scale(&to_pc.apply_all(pred));
    let (zg, sg) = median_shift_scale(&to_gc.apply_all(gt));
    if !(sp > 0.0) || !(sg > 0.0) {
        return Err(EvalError::input("--align first-camera: a cloud has no spread around its median"));
    }
    // Upstream clips the predicted scale to [1e-3, 1e3].
    let s = sg / sp.clamp(1e-3, 1e3);
    let scale = Sim3 { scale: s, ..Sim3::identity() };
    Ok(pose_sim(gt_cam0).compose(&shift_z(zg)).compose(&scale).compose(&shift_z(-zp)).compose(&to_pc))
}

fn preprocess(mut c: Vec<[f64; 3]>, args: &EvalArgs, seed: u64) -> Vec<[f64; 3]> {
    if args.voxel_size > 0.0 {
        c = voxel_downsample(&c, args.voxel_size);
    }
    if args.outlier_neighbors > 0 {
        c = remove_statistical_outliers(&c, args.outlier_neighbors, args.outlier_std);
    }
    if args.max_points > 0 {
        c = random_subsample(&c, args.max_points, seed);
    }
    c
}

/// Paired point lists: `(source, target)`.
pub type PointPairs = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// Per-pixel (predicted point, ground-truth point) pairs for the 7-Scenes protocol. Pixel
/// `(u, v)` of a predicted point map of size `W × H` corresponds to the ground-truth image
/// position `x = (u + ½)·W_gt/W − ½` (same for rows; the resize convention of the depth
/// metrics); the depth of the nearest ground-truth pixel is unprojected along the ray through
/// `x` with `k` and moved to the world by the ground-truth pose. Pixels
/// are taken on a regular stride so that at most about `max_pairs` pairs are used, and, with
/// `center_crop = Some(n)`, only from the central `n × n` pixels (`[W/2 − n/2, W/2 + n/2)`, as
/// upstream crops 224x224).
#[allow(clippy::too_many_arguments)]
pub fn pixel_correspondences(
    run: &RunDir,
    gt_depth_dir: &Path,
    gt_poses: &[Pose],
    k: [f64; 4],
    png_scale: f64,
    max_depth: Option<f64>,
    max_pairs: usize,
    center_crop: Option<usize>,
) -> Result<PointPairs, EvalError> {
    let pts_files = run.points_files()?;
    let gt_files = list_files(gt_depth_dir, &["png", "npy"])?;
    if pts_files.len() != gt_files.len() || pts_files.len() != gt_poses.len() {
        return Err(EvalError::input(format!(
            "frame count mismatch: {} has {} point maps, {} has {} depth maps and the trajectory has {} poses",
            run.points_dir().display(),
            pts_files.len(),
            gt_depth_dir.display(),
            gt_files.len(),
            gt_poses.len()
        )));
    }
    let mut src = Vec::new();
    let mut dst = Vec::new();
    let mut stride = 0usize;
    for ((pf, gf), pose) in pts_files.iter().zip(&gt_files).zip(gt_poses) {
        let a = read_npy(pf)?;
        let (h, w) = match a.shape.as_slice() {
            [h, w, 3] => (*h, *w),
            s => return Err(EvalError::format(pf, format!("expected a point map of shape [H, W, 3], got {s:?}"))),
        };
        let g = read_gt_depth(gf, png_scale)?;
        if stride == 0 {
            let total = h.min(center_crop.unwrap_or(h)) * w.min(center_crop.unwrap_or(w)) * pts_files.len();
            stride = ((total as f64 / max_pairs.max(1) as f64).sqrt().ceil() as usize).max(1);
        }
        let span = |n: usize| match center_crop {
            Some(c) => ((n / 2).saturating_sub(c / 2), (n / 2 + c / 2).min(n)),
            None => (0, n),
        };
        let ((u0, u1), (v0, v1)) = (span(w), span(h));
        for v in (v0..v1).step_by(stride) {
            for u in (u0..u1).step_by(stride) {
                // Continuous ground-truth pixel coordinates of this pixel's centre; the depth is
                // taken from the nearest ground-truth pixel but unprojected along the exact ray,
                // so a resolution change does not tilt the correspondences by half a pixel.
                let xg = (u as f64 + 0.5) * g.w as f64 / w as f64 - 0.5;
                let yg = (v as f64 + 0.5) * g.h as f64 / h as f64 - 0.5;
                let ug = xg.round().clamp(0.0, g.w as f64 - 1.0) as usize;
                let vg = yg.round().clamp(0.0, g.h as f64 - 1.0) as usize;
                let d = g.data[vg * g.w + ug] as f64;
                if !(d.is_finite() && d > 0.0 && max_depth.is_none_or(|m| d < m)) {
                    continue;
                }
                let o = (v * w + u) * 3;
                let p = [a.data[o] as f64, a.data[o + 1] as f64, a.data[o + 2] as f64];
                if !p.iter().all(|x| x.is_finite()) {
                    continue;
                }
                let xc = [(xg - k[2]) / k[0] * d, (yg - k[3]) / k[1] * d, d];
                let r = &pose.r;
                let xw = [0, 1, 2].map(|i| r[i][0] * xc[0] + r[i][1] * xc[1] + r[i][2] * xc[2] + pose.t[i]);
                src.push(p);
                dst.push(xw);
            }
        }
    }
    if src.len() < 3 {
        return Err(EvalError::input(format!(
            "--align gt-pose: only {} valid pixel correspondences between {} and {}",
            src.len(),
            run.points_dir().display(),
            gt_depth_dir.display()
        )));
    }
    Ok((src, dst))
}

/// Reads a 3x4 or 4x4 row-major similarity transform.
pub fn read_transform(path: &Path) -> Result<Sim3, EvalError> {
    let bytes = read_bytes(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let v: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',' || c == '[' || c == ']')
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f64>().map_err(|_| EvalError::format(path, format!("'{t}' is not a number"))))
        .collect::<Result<_, _>>()?;
    if v.len() != 12 && v.len() != 16 {
        return Err(EvalError::format(path, format!("expected 12 or 16 numbers (a 3x4 or 4x4 matrix), got {}", v.len())));
    }
    let m = nalgebra::Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let det = m.determinant();
    if !(det > 0.0) {
        return Err(EvalError::format(path, "the 3x3 block is not a rotation times a positive scale"));
    }
    let s = det.cbrt();
    let r = m / s;
    if (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max() > 1e-3 {
        return Err(EvalError::format(path, "the 3x3 block is not a rotation times a uniform scale"));
    }
    Ok(Sim3 { scale: s, rotation: crate::align::arr(&r), translation: [v[3], v[7], v[11]] })
}

/// The short table printed by `run`.
pub fn format_table(r: &EvalReport) -> String {
    let mut s = String::new();
    let mut row = |name: &str, v: Option<f64>| {
        if let Some(v) = v {
            s.push_str(&format!("  {name:<14} {v:>12.6}\n"));
        }
    };
    row("acc_mean", r.acc_mean);
    row("acc_median", r.acc_median);
    row("comp_mean", r.comp_mean);
    row("comp_median", r.comp_median);
    row("nc_mean", r.nc_mean);
    row("nc_median", r.nc_median);
    row("chamfer", r.chamfer);
    row("abs_rel", r.abs_rel);
    row("delta_1_25", r.delta_1_25);
    row("ate", r.ate);
    row("rpe_trans", r.rpe_trans);
    row("rpe_rot (deg)", r.rpe_rot);
    let mut head = String::from("ivggt eval\n");
    if let Some(c) = &r.cloud {
        head.push_str(&format!(
            "  cloud: {} pred / {} gt points, align {}, scale {:.6}, rotation {:.3} deg{}\n",
            c.pred_points,
            c.gt_points,
            align_name(c.align_mode),
            c.alignment.scale,
            c.alignment_angle_deg,
            c.icp
                .map(|i| format!(", ICP {} it, fitness {:.3}, RMSE {:.6}", i.iterations, i.fitness, i.inlier_rmse))
                .unwrap_or_default()
        ));
    }
    let mut out = head + &s;
    for n in &r.notes {
        out.push_str(&format!("  note: {n}\n"));
    }
    out
}

/// Writes `report` as pretty JSON to `path` via a temporary file in the same folder and a rename.
pub fn write_json_atomic(path: &Path, report: &EvalReport) -> Result<(), EvalError> {
    let text = serde_json::to_string_pretty(report).map_err(|e| EvalError::format(path, format!("cannot encode report: {e}")))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "report.json".into());
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(EvalError::io(path, e));
    }
    Ok(())
}
