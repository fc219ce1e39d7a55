//! `ivggt view` pages opened in a real browser: Debian's chromium, headless, with SwiftShader's
//! software WebGL. Each test takes a screenshot, counts the canvas pixels that are not the
//! background, and reads the page's console: the only message allowed is the page's own
//! "ivggt view: drew ..." line (an error, a warning, an uncaught exception or a WebGL complaint
//! fails the test).
//!
//! Needs `chromium` on PATH (`.ci/browser.sh` installs it) or `IVGGT_CHROMIUM`; without it
//! these tests fail, naming what is missing.

mod common;
use common::{ivggt_p, scratch};
use ivggt_cli::output::cameras::{CameraLine, CameraLog, Timestamp};
use ivggt_cli::output::npy;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const WINDOW: (u32, u32) = (1000, 700);
/// The canvas: the window less the 300 px side panel and the 48 px timeline (viewer.html).
const CANVAS: (u32, u32) = (WINDOW.0 - 300, WINDOW.1 - 48);
/// The canvas's clear colour (viewer.js).
const BACKGROUND: [u8; 3] = [24, 24, 32];

fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("IVGGT_CHROMIUM") {
        return PathBuf::from(p);
    }
    let found = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("chromium"))
            .find(|p| p.is_file())
    });
    found.unwrap_or_else(|| {
        panic!("chromium not found on PATH: these tests need a real browser (run .ci/browser.sh, which installs Debian's chromium, or set IVGGT_CHROMIUM)")
    })
}

/// What the browser showed and said.
struct Shot {
    image: image::RgbImage,
    console: Vec<String>,
}

impl Shot {
    /// Canvas pixels that differ from the background (by more than 10 in a channel).
    fn drawn(&self) -> u64 {
        let mut n = 0;
        for y in 0..CANVAS.1 {
            for x in 0..CANVAS.0 {
                let p = self.image.get_pixel(x, y).0;
                if (0..3).any(|c| p[c].abs_diff(BACKGROUND[c]) > 10) {
                    n += 1;
                }
            }
        }
        n
    }
    fn share(&self) -> f64 {
        self.drawn() as f64 / (CANVAS.0 * CANVAS.1) as f64
    }
}

/// The quoted messages of chromium's `INFO:CONSOLE` log lines.
fn console_messages(stderr: &str) -> Vec<String> {
    stderr
        .lines()
        .filter(|l| l.contains(":CONSOLE"))
        .map(|l| {
            let m = l.split_once("] \"").map_or(l, |(_, m)| m);
            m.rsplit_once("\", source:")
                .map_or(m, |(m, _)| m)
                .to_string()
        })
        .collect()
}

/// Opens `page` (with an optional `#fragment`) headless and screenshots it.
fn open(page: &Path, fragment: &str, tag: &str) -> Shot {
    let dir = page.parent().unwrap().join(format!("browser-{tag}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("shot.png");
    let url = format!(
        "file://{}{fragment}",
        page.canonicalize().unwrap().display()
    );
    let mut child = Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            // Software WebGL: SwiftShader through ANGLE (no GPU on CI).
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--hide-scrollbars",
            // Console messages to stderr, without the rest of chromium's verbose log.
            "--enable-logging=stderr",
            "--v=0",
            "--vmodule=console*=1",
        ])
        .arg(format!("--user-data-dir={}", dir.join("profile").display()))
        .arg(format!("--window-size={},{}", WINDOW.0, WINDOW.1))
        .arg(format!("--screenshot={}", png.display()))
        .arg(&url)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", chromium().display()));
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || std::io::read_to_string(stderr).unwrap_or_default());
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            panic!("chromium did not finish {url} within 120 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = reader.join().unwrap();
    assert!(
        status.success(),
        "chromium failed on {url}: {status}\n{log}"
    );
    let image = image::open(&png)
        .unwrap_or_else(|e| panic!("no screenshot {} of {url}: {e}\n{log}", png.display()))
        .to_rgb8();
    assert_eq!(image.dimensions(), WINDOW, "screenshot size");
    Shot {
        image,
        console: console_messages(&log),
    }
}

/// The page's one console line, and nothing else.
fn assert_clean_console(s: &Shot, points: usize, cameras: usize, frames: usize) {
    let want = format!("ivggt view: drew {points} points, {cameras} cameras, {frames} frames");
    assert_eq!(s.console, vec![want], "console messages");
}

fn view(out: &Path, extra: &[&str]) -> PathBuf {
    let page = out.join("view.html");
    let mut args: Vec<&std::ffi::OsStr> = vec!["view".as_ref(), out.as_os_str()];
    args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
    let o = Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .args(&args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", common::stderr(&o));
    page
}

#[test]
fn demo_page_draws_its_points_and_logs_no_error() {
    let d = scratch("browser-demo");
    let out = d.join("out");
    let o = ivggt_p(&[
        "demo".as_ref(),
        "--preview".as_ref(),
        "--output".as_ref(),
        out.as_path(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let page = view(&out, &[]);
    let with = open(&page, "", "points");
    assert_clean_console(&with, 8 * 56 * 84, 8, 8);
    let without = open(&page, "#points=0", "cameras-only");
    assert_clean_console(&without, 0, 8, 8);
    // The points cover a good part of the canvas, and it is the points that do.
    let (a, b) = (with.share(), without.share());
    eprintln!(
        "demo: {:.1}% of the canvas drawn with the points, {:.1}% without",
        a * 100.0,
        b * 100.0
    );
    assert!(a >= 0.15, "only {:.1}% of the canvas drawn", a * 100.0);
    assert!(
        a - b >= 0.12,
        "points add only {:.1}% (with {a:.3}, without {b:.3})",
        (a - b) * 100.0
    );
}

#[test]
fn demo_page_controls_change_what_is_drawn() {
    // The controls' starting values come from the fragment (viewer.js), so each is one page load.
    let d = scratch("browser-controls");
    let out = d.join("out");
    let o = ivggt_p(&["demo".as_ref(), "--preview".as_ref(), "--output".as_ref(), out.as_path()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let page = view(&out, &[]);
    let n = 8 * 56 * 84;
    let all = open(&page, "#cameras=0", "all").drawn();
    let drawn = |fragment: &str, tag: &str| {
        let s = open(&page, fragment, tag);
        assert_clean_console(&s, n, 8, 8);
        s.drawn()
    };
    let confident = drawn("#cameras=0&conf=90", "conf90");
    let first_frame = drawn("#cameras=0&upto=1&frame=0", "upto0");
    let small = drawn("#cameras=0&size=1", "size1");
    eprintln!("pixels drawn: all {all}, 10% most confident {confident}, frame 0 only {first_frame}, 1 px points {small}");
    for (what, v) in [("conf=90", confident), ("upto frame 0", first_frame), ("size=1", small)] {
        assert!(v > 0 && v < all * 3 / 4, "{what}: {v} pixels of {all}");
    }
}

#[test]
fn zero_frame_page_loads_and_draws_nothing() {
    // A run that has not finished a frame yet: an empty cameras.jsonl.
    let d = scratch("browser-zero");
    let out = d.join("out");
    std::fs::create_dir_all(&out).unwrap();
    CameraLog::create(&out.join("cameras.jsonl")).unwrap();
    let page = view(&out, &[]);
    let s = open(&page, "", "zero");
    assert_clean_console(&s, 0, 0, 0);
    assert_eq!(s.drawn(), 0);
}

/// A run of one frame with one pixel, one point at `(0, 0, 2)` in front of an identity camera.
fn one_point_run(out: &Path) {
    for d in ["points", "points_conf", "depth", "depth_conf"] {
        std::fs::create_dir_all(out.join(d)).unwrap();
    }
    npy::write_f32(&out.join("points/000000.npy"), &[1, 1, 3], &[0.0, 0.0, 2.0]).unwrap();
    npy::write_f32(&out.join("points_conf/000000.npy"), &[1, 1], &[1.5]).unwrap();
    let mut log = CameraLog::create(&out.join("cameras.jsonl")).unwrap();
    log.append(&CameraLine {
        frame: 0,
        file: "one.png".into(),
        pose_enc: [0.0; 9],
        extrinsic: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
        intrinsic: [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]],
        timestamp: Timestamp::Name("one.png".into()),
    })
    .unwrap();
}

#[test]
fn one_point_page_draws_the_point() {
    let d = scratch("browser-one");
    let out = d.join("out");
    one_point_run(&out);
    let page = view(&out, &[]);
    let with = open(&page, "", "one");
    assert_clean_console(&with, 1, 1, 1);
    let without = open(&page, "#points=0", "one-cameras-only");
    assert_clean_console(&without, 0, 1, 1);
    // One round point of 3 px (SwiftShader rasterises it as 4 pixels): at least 3 pixels more
    // than the camera alone.
    eprintln!(
        "one point: {} pixels drawn, {} without the point",
        with.drawn(),
        without.drawn()
    );
    assert!(
        with.drawn() >= without.drawn() + 3,
        "with the point {} pixels, without {}",
        with.drawn(),
        without.drawn()
    );
}

#[test]
fn console_check_catches_a_broken_page() {
    // The check above must be able to fail: a page with an error and an uncaught exception.
    let d = scratch("browser-broken");
    let page = d.join("broken.html");
    std::fs::write(
        &page,
        "<!doctype html><html><body style=\"background:rgb(24,24,32)\"><script>console.error('deliberate'); null.x;</script></body></html>",
    )
    .unwrap();
    let s = open(&page, "", "broken");
    assert_eq!(s.console.len(), 2, "{:?}", s.console);
    assert_eq!(s.console[0], "deliberate");
    assert!(
        s.console[1].starts_with("Uncaught TypeError"),
        "{:?}",
        s.console
    );
    assert_eq!(s.drawn(), 0, "an empty page has nothing drawn");
}
