//! `run()` on a synthetic `ivggt run` output folder: a room ray-cast from 8 cameras, the
//! prediction expressed in another world frame (known similarity, scale 1/2), ground-truth
//! depth as 16-bit PNG in millimetres, a TUM trajectory and a PCD (binary_compressed) ground
//! truth cloud unprojected from the ground-truth depth, as 7-Scenes builds its clouds.
#![allow(clippy::needless_range_loop, clippy::manual_is_multiple_of)]

mod common;
use common::*;
use ivggt_eval::align::Sim3;
use ivggt_eval::cli::{format_table, run, AlignMode, EvalArgs};
use ivggt_eval::cloud_io::{read_cloud, write_ply_binary};
use ivggt_eval::npy::write_npy_f32;
use nalgebra::{UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};

const W: usize = 32;
const H: usize = 24;
const F: f64 = 24.0;
const CX: f64 = 15.5;
const CY: f64 = 11.5;
const FRAMES: usize = 8;

/// World-from-camera (OpenCV axes: x right, y down, z forward) looking along yaw `psi`,
/// pitched down by `pitch`.
fn camera(i: usize) -> ([[f64; 3]; 3], [f64; 3]) {
    let psi = (i as f64 * 45.0 + 10.0).to_radians();
    let pitch = (if i % 2 == 0 { -15.0f64 } else { 20.0 }).to_radians();
    let fwd = Vector3::new(psi.cos() * pitch.cos(), psi.sin() * pitch.cos(), -pitch.sin());
    let right = Vector3::new(psi.sin(), -psi.cos(), 0.0);
    let down = fwd.cross(&right);
    let c = [2.0 + 0.3 * (i as f64).cos(), 1.5 + 0.2 * (i as f64).sin(), 1.2 + 0.05 * i as f64];
    let r = [[right[0], down[0], fwd[0]], [right[1], down[1], fwd[1]], [right[2], down[2], fwd[2]]];
    (r, c)
}

/// Distance along `d` from `o` (inside the room) to the first surface: the room's walls from
/// inside, or the furniture box from outside (slab method).
fn cast(o: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
    let mut t_room = f64::INFINITY;
    for k in 0..3 {
        if d[k] > 0.0 {
            t_room = t_room.min((ROOM[k] - o[k]) / d[k]);
        } else if d[k] < 0.0 {
            t_room = t_room.min(-o[k] / d[k]);
        }
    }
    let (lo, hi) = FURNITURE;
    let (mut tn, mut tf) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        if d[k].abs() < 1e-15 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return t_room;
            }
            continue;
        }
        let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
        tn = tn.max(a.min(b));
        tf = tf.min(a.max(b));
    }
    if tn <= tf && tn > 0.0 {
        t_room.min(tn)
    } else {
        t_room
    }
}

/// Intrinsics of an image `m` times the prediction's resolution: `(w, h, f, cx, cy)`, with
/// pixel centres mapped as `x_m = (x + ½)·m − ½`.
fn intrinsics(m: usize) -> (usize, usize, f64, f64, f64) {
    let mf = m as f64;
    (W * m, H * m, F * mf, (CX + 0.5) * mf - 0.5, (CY + 0.5) * mf - 0.5)
}

/// Depth (along the optical axis) of every pixel of camera `i` at `m` times the resolution.
fn render(i: usize, m: usize) -> Vec<f64> {
    let (w, h, f, cx, cy) = intrinsics(m);
    let (r, c) = camera(i);
    let rm = mat(&r);
    let o = Vector3::from(c);
    let mut out = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let dc = Vector3::new((u as f64 - cx) / f, (v as f64 - cy) / f, 1.0);
            out.push(cast(&o, &(rm * dc))); // z of dc is 1, so the ray parameter is the depth
        }
    }
    out
}

fn unproject(i: usize, depth: &[f64], m: usize) -> Vec<[f64; 3]> {
    let (w, h, f, cx, cy) = intrinsics(m);
    let (r, c) = camera(i);
    let rm = mat(&r);
    let mut pts = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = depth[v * w + u];
            if d > 0.0 {
                let x = rm * Vector3::new((u as f64 - cx) / f * d, (v as f64 - cy) / f * d, d) + Vector3::from(c);
                pts.push([x[0], x[1], x[2]]);
            }
        }
    }
    pts
}

/// The similarity taking the prediction's world to the ground truth's.
fn truth() -> Sim3 {
    sim3(2.0, [0.3, 1.0, -0.4], 75.0, [1.0, -2.0, 0.5])
}

struct Scene {
    run: PathBuf,
    gt_cloud: PathBuf,
    gt_depth: PathBuf,
    traj: PathBuf,
    /// Ground-truth depth as the PNGs store it (metres after the 1000 divisor), per frame.
    gt_mm: Vec<Vec<f64>>,
    pred_depth: Vec<Vec<f32>>,
}

/// The scene with ground-truth depth at `m` times the prediction's resolution.
fn build(dir: &Path, m: usize) -> Scene {
    let (gw, gh, ..) = intrinsics(m);
    let s = truth();
    let inv = s.inverse();
    let run = dir.join("run");
    for sub in ["depth", "depth_conf", "points", "points_conf"] {
        std::fs::create_dir_all(run.join(sub)).unwrap();
    }
    let gt_depth = dir.join("gt_depth");
    std::fs::create_dir_all(&gt_depth).unwrap();
    let mut cams = String::new();
    let mut tum = String::from("# synthetic\n");
    let mut cloud = Vec::new();
    let mut gt_cloud = Vec::new();
    let mut gt_mm = Vec::new();
    let mut pred_depth = Vec::new();
    for i in 0..FRAMES {
        let depth = render(i, 1);
        // Ground truth: millimetre PNG; its cloud is unprojected from the stored values.
        let mm: Vec<u16> = render(i, m).iter().map(|d| (d * 1000.0).round() as u16).collect();
        let stored: Vec<f64> = mm.iter().map(|&v| v as f64 / 1000.0).collect();
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(gw as u32, gh as u32, mm)
            .unwrap()
            .save(gt_depth.join(format!("frame-{i:06}.depth.png")))
            .unwrap();
        gt_cloud.extend(unproject(i, &stored, m));
        gt_mm.push(stored);
        // Prediction: exact depth in the prediction's units (gt / scale), its point map in the
        // prediction's world, and its cameras there.
        let pd: Vec<f32> = depth.iter().map(|d| (d / s.scale) as f32).collect();
        write_npy_f32(&run.join(format!("depth/{i:06}.npy")), &[H, W], &pd).unwrap();
        write_npy_f32(&run.join(format!("depth_conf/{i:06}.npy")), &[H, W], &vec![1.0; W * H]).unwrap();
        let pts: Vec<[f64; 3]> = inv.apply_all(&unproject(i, &depth, 1));
        let flat: Vec<f32> = pts.iter().flat_map(|p| p.map(|c| c as f32)).collect();
        write_npy_f32(&run.join(format!("points/{i:06}.npy")), &[H, W, 3], &flat).unwrap();
        cloud.extend(pts);
        pred_depth.push(pd);

        let (r, c) = camera(i);
        let rp = mat(&inv.rotation) * mat(&r); // world-from-camera in the prediction's world
        let cp = Vector3::from(inv.apply(&c));
        let rt = rp.transpose();
        let t = -(rt * cp);
        let e = format!(
            "[[{},{},{},{}],[{},{},{},{}],[{},{},{},{}]]",
            rt[(0, 0)], rt[(0, 1)], rt[(0, 2)], t[0], rt[(1, 0)], rt[(1, 1)], rt[(1, 2)], t[1], rt[(2, 0)], rt[(2, 1)], rt[(2, 2)], t[2]
        );
        let k = format!("[[{},0,{}],[0,{},{}],[0,0,1]]", F, CX, F, CY);
        cams.push_str(&format!(
            "{{\"frame\": {i}, \"file\": \"img{i}.png\", \"pose_enc\": [0,0,0,0,0,0,1,1,1], \"extrinsic\": {e}, \"intrinsic\": {k}}}\n"
        ));
        let q = UnitQuaternion::from_matrix(&mat(&r)).coords;
        tum.push_str(&format!("{}.0 {} {} {} {} {} {} {}\n", i, c[0], c[1], c[2], q[0], q[1], q[2], q[3]));
    }
    std::fs::write(run.join("cameras.jsonl"), cams).unwrap();
    std::fs::write(run.join("summary.json"), "{}").unwrap();
    write_ply_binary(&run.join("cloud.ply"), &cloud, Some(&vec![[128, 128, 128]; cloud.len()])).unwrap();
    let traj = dir.join("groundtruth.txt");
    std::fs::write(&traj, tum).unwrap();
    let gt_path = dir.join("gt.pcd");
    write(&gt_path, &pcd_bytes(&gt_cloud, "binary_compressed"));
    Scene { run, gt_cloud: gt_path, gt_depth, traj, gt_mm, pred_depth }
}

fn args(sc: &Scene, json: &Path, m: usize) -> EvalArgs {
    let (_, _, f, cx, cy) = intrinsics(m);
    let mut a = EvalArgs::new(&sc.run, json);
    a.gt_cloud = Some(sc.gt_cloud.clone());
    a.gt_depth = Some(sc.gt_depth.clone());
    a.gt_poses = Some(sc.traj.clone());
    a.gt_intrinsics = Some([f, f, cx, cy]);
    a
}

/// Brute-force acc/comp of `pred` under `t` against `gt`.
fn brute(pred: &[[f64; 3]], gt: &[[f64; 3]], t: &Sim3) -> (f64, f64, f64, f64) {
    let p = t.apply_all(pred);
    let acc: Vec<f64> = p.iter().map(|q| brute_nn(gt, q).1).collect();
    let comp: Vec<f64> = gt.iter().map(|q| brute_nn(&p, q).1).collect();
    (mean(&acc), sorted_median(&acc), mean(&comp), sorted_median(&comp))
}

fn assert_sim_close(est: &Sim3, truth: &Sim3, ds: f64, dr: f64, dt: f64) {
    let es = (est.scale / truth.scale - 1.0).abs();
    let er = rot_diff_deg(&est.rotation, &truth.rotation);
    let et = dist(&est.translation, &truth.translation);
    assert!(es <= ds && er <= dr && et <= dt, "scale err {es:e}, rot err {er} deg, trans err {et}");
}

#[test]
fn full_run_with_gt_pose_alignment() {
    let dir = tmpdir("e2e");
    let sc = build(&dir, 1);
    let json = dir.join("metrics.json");
    let rep = run(&args(&sc, &json, 1)).unwrap();

    // JSON: written atomically (no temporary left behind) with every field.
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for k in ["acc_mean", "acc_median", "comp_mean", "comp_median", "nc_mean", "nc_median", "chamfer", "abs_rel", "delta_1_25", "ate", "rpe_trans", "rpe_rot"] {
        assert!(v[k].is_number(), "JSON lacks {k}: {v}");
    }
    let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp")).collect();
    assert!(leftovers.is_empty());

    // Alignment: auto picks the 7-Scenes protocol, which recovers the known similarity. The
    // per-pixel pairs differ only by the ground truth's 1 mm quantisation (uniform, ±0.5 mm) and
    // f32 rounding; averaged over ~6000 pairs that moves the fit by ~1e-5 (observed: 4e-6 in
    // scale, 5e-5° in rotation, 0.02 mm in translation); the tolerances allow ~10-25x that.
    let c = rep.cloud.as_ref().unwrap();
    assert_eq!(c.align_mode, AlignMode::GtPose);
    assert_sim_close(&c.alignment, &truth(), 1e-4, 1e-3, 5e-4);

    // Cloud metrics equal a brute-force evaluation under the reported transform.
    let pred = read_cloud(&sc.run.join("cloud.ply")).unwrap();
    let gt = read_cloud(&sc.gt_cloud).unwrap();
    let (am, amed, cm, cmed) = brute(&pred, &gt, &c.alignment);
    let close = |a: f64, b: f64, w: &str| assert!((a - b).abs() < 1e-9, "{w}: {a} vs {b}");
    close(rep.acc_mean.unwrap(), am, "acc_mean");
    close(rep.acc_median.unwrap(), amed, "acc_median");
    close(rep.comp_mean.unwrap(), cm, "comp_mean");
    close(rep.comp_median.unwrap(), cmed, "comp_median");
    close(rep.chamfer.unwrap(), (am + cm) / 2.0, "chamfer");
    // Both clouds sample the same pixels, so distances are at the millimetre level.
    assert!(am < 3e-3 && cm < 3e-3, "acc {am} comp {cm}");
    assert!(rep.nc_mean.unwrap() > 0.95, "nc {}", rep.nc_mean.unwrap());

    // Depth: same resolution, so the expected values follow directly from the definitions.
    // (The reader keeps depth maps in f32, so the expectation rounds the same way.)
    let g: Vec<f64> = sc.gt_mm.concat().iter().map(|&x| x as f32 as f64).collect();
    let d: Vec<f64> = sc.pred_depth.concat().iter().map(|&x| x as f64).collect();
    let s = sorted_median(&g) / sorted_median(&d);
    let abs_rel = mean(&d.iter().zip(&g).map(|(d, g)| (s * d - g).abs() / g).collect::<Vec<_>>());
    let dm = rep.depth.unwrap();
    assert!((dm.scale - s).abs() < 1e-12 && (s - 2.0).abs() < 1e-3, "scale {} vs {s}", dm.scale);
    assert!((rep.abs_rel.unwrap() - abs_rel).abs() < 1e-12, "{} vs {abs_rel}", rep.abs_rel.unwrap());
    assert_eq!(rep.delta_1_25, Some(1.0));
    assert_eq!(dm.valid_pixels, W * H * FRAMES);

    // Poses: the prediction is the ground truth in another frame.
    assert!(rep.ate.unwrap() < 1e-9 && rep.rpe_trans.unwrap() < 1e-9 && rep.rpe_rot.unwrap() < 1e-5, "{:?}", rep.poses);
    assert_sim_close(&rep.poses.unwrap().alignment, &truth(), 1e-9, 1e-6, 1e-9);

    let table = format_table(&rep);
    assert!(table.contains("acc_mean") && table.contains("rpe_rot (deg)") && table.contains("align gt-pose") && table.contains("note: --align auto chose gt-pose"), "{table}");
}

#[test]
fn ground_truth_at_twice_the_resolution() {
    // GT depth at 64x48 (f = 48): the depth metrics go through the bicubic resize and the
    // per-pixel pairs through the resolution mapping.
    let dir = tmpdir("e2e-2x");
    let sc = build(&dir, 2);
    let rep = run(&args(&sc, &dir.join("m.json"), 2)).unwrap();
    let c = rep.cloud.as_ref().unwrap();
    assert_eq!(c.align_mode, AlignMode::GtPose);
    // Pairs now differ by up to half a ground-truth pixel in where depth is sampled (the ray is
    // exact, the depth is the nearest pixel's); on these slanted walls that is millimetres, and
    // point-to-point ICP against the denser GT cloud then settles within its sampling bias.
    // Observed: 2e-4 in scale, 0.01° in rotation, 1.4 mm in translation; ~10x margins.
    assert_sim_close(&c.alignment, &truth(), 2e-3, 0.1, 0.015);
    // The clouds now sample different rays: a GT pixel covers 2.5 m / 48 ≈ 5 cm of wall (more at
    // grazing angles), so nearest-neighbour distances of ~half that are pure sampling.
    assert!(rep.acc_mean.unwrap() < 0.03, "acc {}", rep.acc_mean.unwrap());
    // Upsampled depth matches except near creases and the furniture's silhouette.
    let dm = rep.depth.unwrap();
    assert_eq!(dm.valid_pixels, W * H * FRAMES * 4);
    assert!((dm.scale - 2.0).abs() < 0.01, "scale {}", dm.scale);
    assert!(rep.abs_rel.unwrap() < 0.02 && rep.delta_1_25.unwrap() > 0.97, "{dm:?}");
}

#[test]
fn first_camera_alignment_recovers_the_similarity() {
    // The prediction is the ground truth scaled by 1/2 in another frame, so in the first
    // cameras' frames the clouds differ by exactly that scale, which the median statistics
    // recover; rigid ICP then has nothing left but f32 and millimetre rounding to fix.
    let dir = tmpdir("e2e-first");
    let sc = build(&dir, 1);
    let mut a = args(&sc, &dir.join("m.json"), 1);
    a.align = AlignMode::FirstCamera;
    let rep = run(&a).unwrap();
    let c = rep.cloud.as_ref().unwrap();
    assert_eq!(c.align_mode, AlignMode::FirstCamera);
    assert_sim_close(&c.alignment, &truth(), 1e-4, 1e-3, 5e-4);
    assert!(rep.acc_mean.unwrap() < 3e-3);
}

#[test]
fn clouds_from_maps_with_center_crop() {
    // Upstream's 7-Scenes construction: both clouds from the per-pixel maps. Without a crop the
    // GT cloud is exactly the one the fixture wrote (same pixels, same unprojection); with a
    // 16x16 centre crop each frame contributes 256 pairs.
    let dir = tmpdir("e2e-maps");
    let sc = build(&dir, 1);
    let mut a = args(&sc, &dir.join("m.json"), 1);
    a.gt_cloud = None;
    a.clouds_from_maps = true;
    let full = run(&a).unwrap();
    let c = full.cloud.as_ref().unwrap();
    assert_eq!((c.pred_points_read, c.gt_points_read), (W * H * FRAMES, W * H * FRAMES));
    assert_sim_close(&c.alignment, &truth(), 1e-4, 1e-3, 5e-4);
    let gt_file = read_cloud(&sc.gt_cloud).unwrap();
    let (_, _, cm, _) = brute(&read_cloud(&sc.run.join("cloud.ply")).unwrap(), &gt_file, &c.alignment);
    assert!((full.comp_mean.unwrap() - cm).abs() < 1e-6, "{} vs {cm}", full.comp_mean.unwrap());

    a.center_crop = Some(16);
    let crop = run(&a).unwrap();
    let c = crop.cloud.as_ref().unwrap();
    assert_eq!((c.pred_points_read, c.gt_points_read), (16 * 16 * FRAMES, 16 * 16 * FRAMES));
    assert_sim_close(&c.alignment, &truth(), 1e-4, 2e-3, 1e-3);

    a.gt_cloud = Some(sc.gt_cloud.clone());
    assert_eq!(run(&a).unwrap_err().to_string(), "--clouds-from-maps builds both clouds; do not also give --gt-cloud");
    let mut b = EvalArgs::new(&sc.run, dir.join("m.json"));
    b.clouds_from_maps = true;
    assert_eq!(run(&b).unwrap_err().to_string(), "--clouds-from-maps needs --gt-depth, --gt-poses and --gt-intrinsics");
}

#[test]
fn cloud_only_alignment_with_init_transform() {
    // Cloud file as PRED, no poses: the prediction is pre-rotated by a file transform that is
    // 3° off the true rotation (like Long3D's fixed camera-to-LiDAR extrinsic), then centroid /
    // RMS initialisation and point-to-plane ICP with scale must find the rest.
    let dir = tmpdir("e2e-cloud");
    let sc = build(&dir, 1);
    let s = truth();
    let approx = sim3(1.0, [0.3, 1.0, -0.4], 72.0, [0.0; 3]);
    let m = &approx.rotation;
    let tf = dir.join("init.txt");
    std::fs::write(
        &tf,
        format!(
            "{} {} {} 0\n{} {} {} 0\n{} {} {} 0\n0 0 0 1\n",
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2]
        ),
    )
    .unwrap();
    let json = dir.join("m.json");
    let mut a = EvalArgs::new(sc.run.join("cloud.ply"), &json);
    a.gt_cloud = Some(sc.gt_cloud.clone());
    a.init_transform = Some(tf);
    a.icp_threshold = 0.3;
    a.icp_iters = 100;
    let rep = run(&a).unwrap();
    let c = rep.cloud.as_ref().unwrap();
    assert_eq!(c.align_mode, AlignMode::Cloud);
    let total = c.alignment.compose(&approx);
    // Point-to-plane with identical pixel sampling on both sides: only quantisation noise
    // remains (observed: 2.5e-6 in scale, 0.0024°, 0.13 mm); ~10-40x margins.
    assert_sim_close(&total, &s, 1e-4, 0.03, 2e-3);
    assert!(rep.acc_mean.unwrap() < 5e-3, "acc {}", rep.acc_mean.unwrap());
    assert!(rep.abs_rel.is_none() && rep.ate.is_none());
    assert_eq!(rep.notes, vec!["--align auto chose cloud".to_string()]);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(v.get("abs_rel").is_none() && v.get("ate").is_none() && v["chamfer"].is_number());
}

#[test]
fn end_to_end_errors() {
    let dir = tmpdir("e2e-err");
    let sc = build(&dir, 1);
    let json = dir.join("m.json");

    // Mismatched frame counts, naming both folders and counts.
    std::fs::remove_file(sc.gt_depth.join("frame-000007.depth.png")).unwrap();
    let mut a = EvalArgs::new(&sc.run, &json);
    a.gt_depth = Some(sc.gt_depth.clone());
    assert_eq!(
        run(&a).unwrap_err().to_string(),
        format!(
            "frame count mismatch: {} has 8 predicted depth maps but {} has 7 ground-truth depth maps",
            sc.run.join("depth").display(),
            sc.gt_depth.display()
        )
    );

    // Poses: trajectory one frame short.
    let short = dir.join("short.txt");
    let text = std::fs::read_to_string(&sc.traj).unwrap();
    std::fs::write(&short, text.lines().take(8).collect::<Vec<_>>().join("\n")).unwrap(); // comment + 7 poses
    let mut a = EvalArgs::new(&sc.run, &json);
    a.gt_poses = Some(short.clone());
    assert_eq!(
        run(&a).unwrap_err().to_string(),
        format!("frame count mismatch: {} has 8 poses but {} has 7", sc.run.join("cameras.jsonl").display(), short.display())
    );

    // Nothing to do.
    assert_eq!(
        run(&EvalArgs::new(&sc.run, &json)).unwrap_err().to_string(),
        "nothing to evaluate: give --gt-cloud, --gt-depth and/or --gt-poses"
    );

    // Depth needs a run folder.
    let mut a = EvalArgs::new(sc.run.join("cloud.ply"), &json);
    a.gt_depth = Some(sc.gt_depth.clone());
    assert_eq!(
        run(&a).unwrap_err().to_string(),
        format!("--gt-depth needs --pred to be an `ivggt run` folder, {} is a file", sc.run.join("cloud.ply").display())
    );

    // Degenerate clouds: empty, NaN, single point.
    let bad = dir.join("bad.ply");
    let mut a = EvalArgs::new(&bad, &json);
    a.gt_cloud = Some(sc.gt_cloud.clone());
    write(&bad, &ply_bytes(&[], "binary_little_endian", None));
    assert_eq!(run(&a).unwrap_err().to_string(), format!("{}: point cloud is empty", bad.display()));
    write(&bad, &ply_bytes(&[[0.0, 0.0, 0.0], [f64::NAN, 1.0, 2.0], [1.0, 1.0, 1.0]], "ascii", None));
    assert_eq!(
        run(&a).unwrap_err().to_string(),
        format!("{}: 1 of 3 points are not finite (first at index 1); pass --drop-nonfinite to ignore them", bad.display())
    );
    write(&bad, &ply_bytes(&[[0.5, 0.5, 0.5]], "binary_little_endian", None));
    assert_eq!(
        run(&a).unwrap_err().to_string(),
        format!("{}: 1 point after preprocessing; at least 3 are needed to estimate normals and align", bad.display())
    );
    // --align gt-pose without its inputs.
    let mut a = EvalArgs::new(&sc.run, &json);
    a.gt_cloud = Some(sc.gt_cloud.clone());
    a.align = AlignMode::GtPose;
    assert_eq!(run(&a).unwrap_err().to_string(), "--align gt-pose needs --gt-depth, --gt-poses and --gt-intrinsics");
    // A missing file is named.
    let mut a = EvalArgs::new(&sc.run, &json);
    a.gt_cloud = Some(dir.join("nope.ply"));
    let e = run(&a).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: ", dir.join("nope.ply").display())), "{e}");
    assert!(!json.exists(), "no report is written when evaluation fails");
}

#[test]
fn notes_report_dropped_and_subsampled_points() {
    let dir = tmpdir("e2e-notes");
    let gt = room(0.1, 0.5);
    let mut pred = room(0.1, 0.25);
    pred.push([f64::NAN, 0.0, 0.0]);
    let (pp, gp) = (dir.join("pred.ply"), dir.join("gt.ply"));
    write(&pp, &ply_bytes(&pred, "binary_little_endian", None));
    write(&gp, &ply_bytes(&gt, "ascii", None));
    let mut a = EvalArgs::new(&pp, dir.join("m.json"));
    a.gt_cloud = Some(gp);
    a.drop_nonfinite = true;
    a.max_points = 1000;
    a.align = AlignMode::None;
    a.save_aligned = Some(dir.join("aligned.ply"));
    let rep = run(&a).unwrap();
    assert_eq!(read_cloud(&dir.join("aligned.ply")).unwrap().len(), 1000);
    assert_eq!(
        rep.notes,
        vec![
            format!("prediction: dropped 1 non-finite of {} points", pred.len()),
            format!(
                "prediction: {} points reduced to 1000 by preprocessing (--voxel-size, --outlier-neighbors, --equalize-counts, --max-points)",
                pred.len() - 1
            ),
            format!(
                "ground truth: {} points reduced to 1000 by preprocessing (--voxel-size, --outlier-neighbors, --equalize-counts, --max-points)",
                gt.len()
            ),
        ]
    );
    let c = rep.cloud.unwrap();
    assert_eq!((c.pred_points, c.gt_points, c.pred_points_read), (1000, 1000, pred.len()));
    assert!(c.icp.is_none() && c.alignment == Sim3::identity());
}

#[test]
fn clip_pred_max_reaches_the_depth_metrics() {
    // Depth only; the scene's depth is a few metres. Clipping the aligned prediction far below
    // that must change abs_rel, and the JSON must say the clip was applied.
    let dir = tmpdir("e2e-clip");
    let sc = build(&dir, 1);
    let mut a = EvalArgs::new(&sc.run, dir.join("a.json"));
    a.gt_depth = Some(sc.gt_depth.clone());
    let plain = run(&a).unwrap();
    a.clip_pred_max = Some(0.5);
    a.json = dir.join("b.json");
    let clipped = run(&a).unwrap();
    let (p, c) = (plain.depth.unwrap(), clipped.depth.unwrap());
    assert!(p.abs_rel < 0.01 && p.clip_pred_max.is_none(), "{p:?}");
    assert!(c.abs_rel > 0.3 && c.clip_pred_max == Some(0.5), "{c:?}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("b.json")).unwrap()).unwrap();
    assert_eq!(v["depth"]["clip_pred_max"], 0.5);
}
