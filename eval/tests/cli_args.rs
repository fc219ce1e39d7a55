//! `EvalArgs` as the `ivggt` binary will embed it: `Eval(ivggt_eval::cli::EvalArgs)` in a clap
//! subcommand enum. Checks that the flags parse to the documented fields and defaults.

use clap::{CommandFactory, Parser, Subcommand};
use ivggt_eval::align::IcpMethod;
use ivggt_eval::cli::{AlignMode, CloudInit, EvalArgs};
use ivggt_eval::depth::DepthAlign;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "ivggt")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    Eval(EvalArgs),
}

fn parse(args: &[&str]) -> Result<EvalArgs, clap::Error> {
    let mut v = vec!["ivggt", "eval"];
    v.extend_from_slice(args);
    Cli::try_parse_from(v).map(|c| match c.cmd {
        Cmd::Eval(a) => a,
    })
}

#[test]
fn command_definition_is_consistent() {
    Cli::command().debug_assert();
}

#[test]
fn minimal_invocation_takes_documented_defaults() {
    let a = parse(&["--pred", "out", "--gt-cloud", "gt.ply", "--json", "m.json"]).unwrap();
    assert_eq!(a.pred, PathBuf::from("out"));
    assert_eq!(a.gt_cloud, Some(PathBuf::from("gt.ply")));
    assert_eq!(a.json, PathBuf::from("m.json"));
    assert_eq!(a.align, AlignMode::Auto);
    assert_eq!((a.cloud_init, a.clip_pred_max), (CloudInit::Global, None));
    assert_eq!(a.depth_align, DepthAlign::Median);
    assert_eq!(a.depth_scale, 1000.0);
    assert_eq!((a.icp_iters, a.icp_threshold, a.icp_method), (30, 0.1, None));
    assert_eq!((a.voxel_size, a.outlier_neighbors, a.outlier_std), (0.0, 0, 1.0));
    assert_eq!((a.max_points, a.normal_k, a.seed), (1_000_000, 30, 42));
    assert!(!a.equalize_counts && !a.drop_nonfinite && !a.quiet);
    // The library constructor has the same defaults (except `quiet`).
    let b = EvalArgs::new("out", "m.json");
    assert_eq!((b.cloud_init, b.clip_pred_max), (CloudInit::Global, None));
    assert_eq!((b.depth_scale, b.icp_iters, b.icp_threshold, b.max_points, b.normal_k), (1000.0, 30, 0.1, 1_000_000, 30));
}

#[test]
fn every_flag_parses() {
    let a = parse(&[
        "--pred", "out", "--gt-cloud", "dense_cloud_map.pcd", "--gt-depth", "seq/depth", "--depth-scale", "5000",
        "--max-depth", "70", "--clip-pred-max", "70", "--depth-align", "scale-shift", "--gt-poses", "traj.txt", "--gt-intrinsics", "585,585,320,240",
        "--json", "m.json", "--align", "gt-pose", "--cloud-init", "centroid", "--init-transform", "T.txt", "--voxel-size", "0.015",
        "--outlier-neighbors", "100", "--outlier-std", "1.0", "--equalize-counts", "--max-points", "0", "--icp-iters", "200",
        "--icp-threshold", "0.05", "--icp-method", "point-to-plane", "--normal-k", "20", "--drop-nonfinite", "--seed", "7",
        "--save-aligned", "aligned.ply", "--quiet",
    ])
    .unwrap();
    assert_eq!(a.gt_depth, Some(PathBuf::from("seq/depth")));
    assert_eq!((a.depth_scale, a.max_depth, a.depth_align), (5000.0, Some(70.0), DepthAlign::ScaleShift));
    assert_eq!(a.gt_intrinsics, Some([585.0, 585.0, 320.0, 240.0]));
    assert_eq!((a.align, a.cloud_init, a.clip_pred_max), (AlignMode::GtPose, CloudInit::Centroid, Some(70.0)));
    assert_eq!(a.init_transform, Some(PathBuf::from("T.txt")));
    assert_eq!((a.voxel_size, a.outlier_neighbors, a.equalize_counts, a.max_points), (0.015, 100, true, 0));
    assert_eq!((a.icp_iters, a.icp_threshold, a.icp_method), (200, 0.05, Some(IcpMethod::PointToPlane)));
    assert_eq!((a.normal_k, a.drop_nonfinite, a.seed, a.quiet), (20, true, 7, true));
    assert_eq!(a.save_aligned, Some(PathBuf::from("aligned.ply")));
    for (flag, v) in [("--align", "cameras"), ("--align", "first-camera"), ("--align", "cloud"), ("--align", "none"), ("--depth-align", "lstsq"), ("--depth-align", "none"), ("--depth-align", "scale"), ("--icp-method", "point-to-point"), ("--cloud-init", "global")] {
        parse(&["--pred", "p", "--json", "j", flag, v]).unwrap_or_else(|e| panic!("{flag} {v}: {e}"));
    }
}

#[test]
fn bad_flags_are_rejected_by_clap() {
    assert!(parse(&["--gt-cloud", "g", "--json", "j"]).is_err(), "--pred is required");
    assert!(parse(&["--pred", "p"]).is_err(), "--json is required");
    let e = parse(&["--pred", "p", "--json", "j", "--gt-intrinsics", "585,585,320"]).unwrap_err().to_string();
    assert!(e.contains("expected fx,fy,cx,cy with positive focal lengths"), "{e}");
    assert!(parse(&["--pred", "p", "--json", "j", "--gt-cloud", "g", "--clouds-from-maps"]).is_err());
    let m = parse(&["--pred", "p", "--json", "j", "--clouds-from-maps", "--center-crop", "224"]).unwrap();
    assert!(m.clouds_from_maps && m.center_crop == Some(224));
    let e = parse(&["--pred", "p", "--json", "j", "--align", "icp"]).unwrap_err().to_string();
    assert!(e.contains("gt-pose") && e.contains("cloud"), "{e}");
}
