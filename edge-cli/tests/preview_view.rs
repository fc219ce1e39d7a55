//! `--preview` and `ivggt view` without a browser: the preview pixels are the colormaps of the
//! written maps over the documented range; the page holds exactly the subsampled points;
//! bad input is refused naming the file, and an existing page survives a failed `view`.

mod common;
use base64::Engine as _;
use common::{assert_fails_with, ivggt_p, scratch};
use ivggt_cli::output::npy;
use ivggt_cli::output::preview::{robust_range, Range};
use std::ffi::OsStr;
use std::path::Path;
use std::process::{Command, Output};

fn ivggt(args: &[&OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .args(args)
        .output()
        .unwrap()
}

fn demo(out: &Path, extra: &[&str]) {
    let mut a: Vec<&OsStr> = vec![
        "demo".as_ref(),
        "--preview".as_ref(),
        "--output".as_ref(),
        out.as_os_str(),
    ];
    a.extend(extra.iter().map(OsStr::new));
    let o = ivggt(&a);
    assert!(o.status.success(), "{}", common::stderr(&o));
}

/// The colour `t` in [0, 1] maps to through a 256-entry table of `g` (as the previews do).
fn lut(g: colorous::Gradient, t: f32) -> [u8; 3] {
    let c = g.eval_rational((t.clamp(0.0, 1.0) * 255.0).round() as usize, 256);
    [c.r, c.g, c.b]
}

fn unit(v: f32, r: Range) -> f32 {
    (v - r.lo) / (r.hi - r.lo)
}

#[test]
fn previews_are_the_maps_colormapped_over_a_range_fixed_by_the_first_frame() {
    let d = scratch("preview-auto");
    let out = d.join("out");
    demo(&out, &["--frames", "3"]);
    let (h, w) = (56, 84);
    let (_, d0) = npy::read_f32(&out.join("depth/000000.npy")).unwrap();
    let (_, c0) = npy::read_f32(&out.join("depth_conf/000000.npy")).unwrap();
    let mut s = vec![0.0; h * w];
    let dr = robust_range(&d0, &mut s).unwrap();
    let cr = robust_range(&c0, &mut s).unwrap();
    for i in 0..3 {
        let p = out.join(format!("preview/{i:06}.png"));
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(
            img.dimensions(),
            (3 * w as u32, h as u32),
            "{}",
            p.display()
        );
        let (_, dep) = npy::read_f32(&out.join(format!("depth/{i:06}.npy"))).unwrap();
        let (_, conf) = npy::read_f32(&out.join(format!("depth_conf/{i:06}.npy"))).unwrap();
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                // Depth: turbo, near (low) = the red end; the range is frame 0's, for every frame.
                let want = lut(colorous::TURBO, 1.0 - unit(dep[k], dr));
                assert_eq!(
                    img.get_pixel((w + x) as u32, y as u32).0,
                    want,
                    "frame {i} depth ({y},{x})"
                );
                let want = lut(colorous::VIRIDIS, unit(conf[k], cr));
                assert_eq!(
                    img.get_pixel((2 * w + x) as u32, y as u32).0,
                    want,
                    "frame {i} conf ({y},{x})"
                );
            }
        }
        // No temporary file left behind.
        assert!(!out.join(format!("preview/.{i:06}.png.tmp")).exists());
    }
}

#[test]
fn preview_range_fixes_the_depth_colours() {
    let d = scratch("preview-range");
    let out = d.join("out");
    demo(&out, &["--frames", "2", "--preview-range", "0.5,1.5"]);
    let r = Range { lo: 0.5, hi: 1.5 };
    let img = image::open(out.join("preview/000001.png"))
        .unwrap()
        .to_rgb8();
    let (_, dep) = npy::read_f32(&out.join("depth/000001.npy")).unwrap();
    for (k, &v) in dep.iter().enumerate() {
        let (x, y) = ((84 + k % 84) as u32, (k / 84) as u32);
        assert_eq!(
            img.get_pixel(x, y).0,
            lut(colorous::TURBO, 1.0 - unit(v, r)),
            "pixel {k}"
        );
    }
}

#[test]
fn preview_flags_are_checked() {
    let d = scratch("preview-flags");
    let out = d.join("out");
    for (args, needle) in [
        (&["--preview", "--preview-range", "3,1"][..], "MIN < MAX"),
        (
            &["--preview", "--preview-range", "x"][..],
            "is not a range MIN,MAX",
        ),
        (&["--preview-range", "1,3"][..], "--preview"),
    ] {
        let mut a: Vec<&OsStr> = vec!["demo".as_ref(), "--output".as_ref(), out.as_os_str()];
        a.extend(args.iter().map(OsStr::new));
        let o = ivggt(&a);
        let e = common::stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert!(e.contains(needle), "{args:?}: {e}");
        assert!(!out.exists(), "{args:?} wrote output");
    }
}

/// The page's data object.
fn page_data(page: &Path) -> serde_json::Value {
    let html = std::fs::read_to_string(page).unwrap();
    let start = "<script id=\"ivggt-data\" type=\"application/json\">";
    let a = html.find(start).unwrap() + start.len();
    let b = a + html[a..].find("</script>").unwrap();
    serde_json::from_str(&html[a..b]).unwrap()
}

fn b64(v: &serde_json::Value) -> Vec<u8> {
    base64::engine::general_purpose::STANDARD
        .decode(v.as_str().unwrap())
        .unwrap()
}

#[test]
fn view_holds_every_stride_th_point_with_its_input_colour() {
    let d = scratch("view-stride");
    let out = d.join("out");
    demo(&out, &["--frames", "4"]);
    // 1000: several points per frame; 3: a stride longer than a frame (frames without a point,
    // as on a long stream).
    for max in [1000u64, 3] {
        check_stride(&out, &d.join(format!("page{max}.html")), max);
    }
}

fn check_stride(out: &Path, page: &Path, max: u64) {
    let o = ivggt(&[
        "view".as_ref(),
        out.as_os_str(),
        "--output".as_ref(),
        page.as_os_str(),
        "--points".as_ref(),
        max.to_string().as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let v = page_data(page);
    let n_px = 56 * 84;
    let stride = (4 * n_px as u64).div_ceil(max);
    assert_eq!(v["stride"], stride);
    let pos = b64(&v["positions"]);
    let col = b64(&v["colors"]);
    let n = v["points"].as_u64().unwrap() as usize;
    assert!(
        n as u64 <= max && n == pos.len() / 12 && n * 3 == col.len(),
        "{n}"
    );
    let mut k = 0;
    for f in 0..4usize {
        let (_, pts) = npy::read_f32(&out.join(format!("points/{f:06}.npy"))).unwrap();
        let img = image::open(out.join(format!("preview/{f:06}.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(v["frame_start"][f], k as u64);
        for g in (f * n_px..(f + 1) * n_px).filter(|g| (*g as u64).is_multiple_of(stride)) {
            let i = g - f * n_px;
            let want: Vec<f32> = pts[3 * i..3 * i + 3].to_vec();
            let got: Vec<f32> = (0..3)
                .map(|c| f32::from_le_bytes(pos[12 * k + 4 * c..][..4].try_into().unwrap()))
                .collect();
            assert_eq!(got, want, "frame {f} pixel {i}");
            let px = img.get_pixel((i % 84) as u32, (i / 84) as u32).0;
            assert_eq!(col[3 * k..3 * k + 3], px, "colour of frame {f} pixel {i}");
            k += 1;
        }
    }
    assert_eq!(k, n);
    assert_eq!(v["frame_start"][4], n as u64);
    assert_eq!(v["cameras"].as_array().unwrap().len(), 4);
    assert_eq!(v["previews"].as_array().unwrap().len(), 4);
    assert_eq!(v["coloring"], "preview");
    assert_eq!(v["status"], "complete");
}

#[test]
fn view_of_a_live_run_reads_only_finished_frames() {
    let d = scratch("view-live");
    let out = d.join("out");
    demo(&out, &["--frames", "3"]);
    // A crash or a running stream: the last camera line is cut short, frame 2 not yet listed.
    let log = out.join("cameras.jsonl");
    let s = std::fs::read_to_string(&log).unwrap();
    let cut = s.trim_end().rfind('\n').unwrap() + 20;
    std::fs::write(&log, &s[..cut]).unwrap();
    std::fs::remove_file(out.join("points/000002.npy")).unwrap();
    let o = ivggt(&[
        "view".as_ref(),
        out.as_os_str(),
        "--previews".as_ref(),
        "1".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let v = page_data(&out.join("view.html"));
    assert_eq!(v["frames"].as_array().unwrap().len(), 2);
    assert_eq!(v["points"], 2 * 56 * 84);
    // One preview: the last finished frame's.
    assert_eq!(v["previews"].as_array().unwrap().len(), 1);
    assert_eq!(v["previews"][0]["frame"], 1);
}

#[test]
fn view_without_previews_colours_by_height_and_says_so() {
    let d = scratch("view-height");
    let out = d.join("out");
    let o = ivggt_p(&[
        "demo".as_ref(),
        "--frames".as_ref(),
        "2".as_ref(),
        "--output".as_ref(),
        out.as_path(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let o = ivggt(&["view".as_ref(), out.as_os_str()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(common::stderr(&o).contains("has no previews (run with --preview)"));
    let v = page_data(&out.join("view.html"));
    assert_eq!(v["coloring"], "height");
    assert!(v["previews"].as_array().unwrap().is_empty());
}

#[test]
fn view_refuses_bad_input_naming_the_file_and_keeps_the_old_page() {
    let d = scratch("view-bad");
    let out = d.join("out");
    demo(&out, &["--frames", "2"]);
    let o = ivggt(&["view".as_ref(), out.as_os_str()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let page = out.join("view.html");
    let good = std::fs::read(&page).unwrap();

    let missing = d.join("nothing");
    assert_fails_with(
        &ivggt(&["view".as_ref(), missing.as_os_str()]),
        &["nothing", "does not exist"],
    );
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert_fails_with(
        &ivggt(&["view".as_ref(), empty.as_os_str()]),
        &["empty", "no cameras.jsonl"],
    );
    let o = ivggt(&[
        "view".as_ref(),
        out.as_os_str(),
        "--points".as_ref(),
        "0".as_ref(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));

    // A map that is not what it claims: named, and the page from before is untouched.
    std::fs::write(out.join("points_conf/000001.npy"), b"\x93NUMPY garbage").unwrap();
    assert_fails_with(
        &ivggt(&["view".as_ref(), out.as_os_str()]),
        &["points_conf/000001.npy"],
    );
    let (_, pc) = npy::read_f32(&out.join("points_conf/000000.npy")).unwrap();
    npy::write_f32(&out.join("points_conf/000001.npy"), &[7, 3], &pc[..21]).unwrap();
    assert_fails_with(
        &ivggt(&["view".as_ref(), out.as_os_str()]),
        &["points_conf/000001.npy", "expected [56, 84]"],
    );
    npy::write_f32(&out.join("points_conf/000001.npy"), &[56, 84], &pc).unwrap();
    std::fs::write(out.join("preview/000001.png"), b"not a png").unwrap();
    assert_fails_with(
        &ivggt(&["view".as_ref(), out.as_os_str()]),
        &["preview/000001.png"],
    );
    std::fs::remove_file(out.join("points/000000.npy")).unwrap();
    assert_fails_with(
        &ivggt(&["view".as_ref(), out.as_os_str()]),
        &["points/000000.npy"],
    );
    assert_eq!(
        std::fs::read(&page).unwrap(),
        good,
        "a failed view changed the page"
    );
    assert!(!out.join(".view.html.tmp").exists());
}
