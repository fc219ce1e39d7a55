//! Live inputs end to end: video files through ffmpeg, YUV4MPEG2 and PNG streams on stdin, a
//! folder filled while `--follow` watches it, pacing (`--stride`, `--realtime`), and every kind
//! of bad live input. The tests need Debian's `ffmpeg` on PATH (`.ci/media.sh` installs it) and
//! fail, naming it, when it is missing.

mod common;
use common::{assert_fails_with, golden, scratch, stderr};
use ivggt_cli::output::cameras::{self, Timestamp};
use ivggt_cli::output::npy;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

/// The golden stream with eviction (budget 1680): its frames are `tiny_frames_56x84`.
const REFERENCE: &str = "tiny_stream_evict.safetensors";
const BUDGET: &str = "1680";
const FRAMES: usize = 10;

fn ffmpeg(args: &[&str]) {
    let o = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y"])
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("ffmpeg is needed for this test (install Debian's ffmpeg; .ci/media.sh does): {e}"));
    assert!(o.status.success(), "ffmpeg {args:?} failed:\n{}", stderr(&o));
}

fn ivggt_cmd(input: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ivggt"));
    c.arg("run")
        .arg("--model")
        .arg(golden("tiny_model.safetensors"))
        .arg("--config")
        .arg(golden("tiny_config.json"))
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(out)
        .args(["--width", "84", "--kv", "f32", "--compute", "f32", "--budget", BUDGET, "--threads", "2"])
        .args(extra);
    c
}

fn run(input: &Path, out: &Path, extra: &[&str]) -> Output {
    ivggt_cmd(input, out, extra).output().unwrap()
}

/// `ivggt run --input -` with `data` piped into stdin.
fn run_stdin(data: Vec<u8>, out: &Path, extra: &[&str]) -> Output {
    let mut child = ivggt_cmd(Path::new("-"), out, extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut sin = child.stdin.take().unwrap();
    let w = std::thread::spawn(move || {
        // ivggt may stop reading early (a bad stream): a broken pipe is fine.
        let _ = sin.write_all(&data);
    });
    let o = child.wait_with_output().unwrap();
    w.join().unwrap();
    o
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

fn assert_ok(o: &Output) {
    assert!(o.status.success(), "ivggt run failed:\n{}", stderr(o));
}

/// Every map and camera of `out` against the golden reference, `|ours - ref| <= 1e-3 (1 + |ref|)`.
fn check_against_reference(out: &Path) {
    let gold = golden(REFERENCE);
    let (shape, depth) = common::tensor_f32(&gold, "depth");
    let (s, h, w) = (shape[0], shape[1], shape[2]);
    assert_eq!(s, FRAMES);
    let (_, points) = common::tensor_f32(&gold, "world_points");
    let (_, depth_conf) = common::tensor_f32(&gold, "depth_conf");
    let (_, pose) = common::tensor_f32(&gold, "pose_enc");
    let close = |what: &str, ours: &[f32], theirs: &[f32]| {
        assert_eq!(ours.len(), theirs.len(), "{what}");
        for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
            assert!((a - b).abs() <= 1e-3 * (1.0 + b.abs()), "{what}[{i}]: ours {a}, reference {b}");
        }
    };
    for i in 0..s {
        let f = format!("{i:06}.npy");
        for (dir, want, k) in [("depth", &depth, h * w), ("depth_conf", &depth_conf, h * w), ("points", &points, h * w * 3)] {
            let (_, v) = npy::read_f32(&out.join(dir).join(&f)).unwrap();
            close(&format!("{dir}/{f}"), &v, &want[i * k..(i + 1) * k]);
        }
    }
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.len(), s);
    for (i, c) in cams.iter().enumerate() {
        close(&format!("pose_enc {i}"), &c.pose_enc, &pose[i * 9..(i + 1) * 9]);
    }
    let sm = summary(out);
    assert_eq!(sm["status"], "complete");
    assert_eq!(sm["frames"], s as u64);
    assert_eq!(sm["dropped_frames"], 0);
    // An input of unknown length: the arena is sized by the budget.
    assert_eq!(sm["arena"]["bound"], "budget");
}

/// The maps of two runs are bit-identical.
fn assert_same_maps(a: &Path, b: &Path, frames: usize) {
    for i in 0..frames {
        for d in ivggt_cli::output::MAP_DIRS {
            let f = format!("{d}/{i:06}.npy");
            assert!(std::fs::read(a.join(&f)).unwrap() == std::fs::read(b.join(&f)).unwrap(), "{f} differs");
        }
    }
}

fn golden_frames() -> PathBuf {
    golden("tiny_frames_56x84")
}

fn timestamps(out: &Path) -> Vec<Timestamp> {
    cameras::read(&out.join("cameras.jsonl")).unwrap().into_iter().map(|c| c.timestamp).collect()
}

#[test]
fn lossless_video_of_the_golden_frames_matches_the_reference_and_the_folder() {
    let d = scratch("live_video");
    let v = d.join("v.mkv");
    let pattern = golden_frames().join("%06d.png");
    ffmpeg(&["-framerate", "10", "-i", pattern.to_str().unwrap(), "-c:v", "ffv1", "-pix_fmt", "bgr0", v.to_str().unwrap()]);
    let out = d.join("out_video");
    assert_ok(&run(&v, &out, &[]));
    check_against_reference(&out);
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    for (i, c) in cams.iter().enumerate() {
        assert_eq!(c.file, format!("v.mkv#{i:06}"));
        assert_eq!(c.timestamp, Timestamp::Seconds(i as f64 / 10.0), "the pts of frame {i}");
    }
    let folder = d.join("out_folder");
    assert_ok(&run(&golden_frames(), &folder, &[]));
    assert_same_maps(&out, &folder, FRAMES);
    // The folder's timestamps are its file names.
    assert_eq!(timestamps(&folder)[3], Timestamp::Name("000003.png".into()));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn png_stream_on_stdin_matches_the_reference() {
    let d = scratch("live_png_stdin");
    let mut data = Vec::new();
    for i in 0..FRAMES {
        data.extend(std::fs::read(golden_frames().join(format!("{i:06}.png"))).unwrap());
    }
    let out = d.join("out");
    let o = run_stdin(data, &out, &[]);
    assert_ok(&o);
    assert!(stderr(&o).contains("stdin: a stream of PNG images"), "{}", stderr(&o));
    check_against_reference(&out);
    assert_eq!(timestamps(&out)[2], Timestamp::Name("stdin#000002".into()));
    std::fs::remove_dir_all(&d).unwrap();
}

/// A Y4M stream of the golden frames runs through (4:4:4 full range keeps them within a level
/// of the PNGs), with the header's frame rate as the clock, and `--stride` takes every Nth.
#[test]
fn y4m_on_stdin_with_stride() {
    let d = scratch("live_y4m_stdin");
    let y = d.join("v.y4m");
    let pattern = golden_frames().join("%06d.png");
    ffmpeg(&["-framerate", "5", "-i", pattern.to_str().unwrap(), "-pix_fmt", "yuv444p", "-color_range", "pc", "-f", "yuv4mpegpipe", "-strict", "-1", y.to_str().unwrap()]);
    let data = std::fs::read(&y).unwrap();
    assert!(data.starts_with(b"YUV4MPEG2 W84 H56 F5:1"), "{:?}", String::from_utf8_lossy(&data[..60]));
    let out = d.join("out");
    let o = run_stdin(data, &out, &["--stride", "3"]);
    assert_ok(&o);
    let e = stderr(&o);
    assert!(e.contains("stdin: YUV4MPEG2 84x56 C444, Bt601 Full range"), "{e}");
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    let names: Vec<&str> = cams.iter().map(|c| c.file.as_str()).collect();
    assert_eq!(names, ["stdin#000000", "stdin#000003", "stdin#000006", "stdin#000009"]);
    let ts: Vec<Timestamp> = cams.iter().map(|c| c.timestamp.clone()).collect();
    assert_eq!(ts, [0.0, 0.6, 1.2, 1.8].map(Timestamp::Seconds));
    assert_eq!(summary(&out)["frames"], 4);
    std::fs::remove_dir_all(&d).unwrap();
}

/// Our Y4M → RGB conversion against ffmpeg's own (`-pix_fmt rgb24`) on `lavfi testsrc2`, for
/// 4:2:0 and 4:4:4, BT.601 and BT.709, limited and full range. 4:4:4: at most 1 level apart,
/// mean < 0.01 (measured 1 / 0.001). 4:2:0: at most 3 levels, mean < 0.75 (measured 3 / 0.69:
/// ffmpeg's 4:2:0 converter rounds through 8-bit tables; ours is the exact formula). A wrong
/// matrix, range or chroma siting is off by tens of levels.
#[test]
fn y4m_conversion_matches_ffmpeg() {
    use ivggt_cli::source::{y4m::Y4mFrames, DecodedFrame, DecodedFrames};
    let d = scratch("live_y4m_convert");
    let mut worst = Vec::new();
    for (pix, range, space) in [
        ("yuv420p", "tv", "bt470bg"),
        ("yuv420p", "pc", "bt470bg"),
        ("yuv444p", "tv", "bt709"),
        ("yuv444p", "pc", "bt709"),
        ("yuv420p", "tv", "bt709"),
    ] {
        let y = d.join(format!("{pix}-{range}-{space}.y4m"));
        let vf = format!("scale=out_color_matrix={space}:out_range={range},format={pix}");
        ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=96x64:rate=10", "-frames:v", "3", "-vf", &vf, "-color_range", range, "-colorspace", space, "-strict", "-1", "-f", "yuv4mpegpipe", y.to_str().unwrap()]);
        // ffmpeg writes XCOLORRANGE; the matrix tag is ours to add (ffmpeg writes none).
        let mut data = std::fs::read(&y).unwrap();
        if space == "bt709" {
            let nl = data.iter().position(|&b| b == b'\n').unwrap();
            data.splice(nl..nl, *b" XCOLORSPACE=BT709");
            std::fs::write(&y, &data).unwrap();
        }
        let rgb = d.join("ref.rgb");
        ffmpeg(&["-i", y.to_str().unwrap(), "-vf", &format!("scale=in_color_matrix={space}:in_range={range}"), "-pix_fmt", "rgb24", "-f", "rawvideo", rgb.to_str().unwrap()]);
        let want = std::fs::read(&rgb).unwrap();
        let (mut frames, info) = Y4mFrames::open(std::io::Cursor::new(data), "test").unwrap();
        assert_eq!((info.width, info.height), (96, 64));
        let mut f = DecodedFrame::default();
        let mut got = Vec::new();
        while frames.read_frame(&mut f).unwrap() {
            got.extend_from_slice(&f.rgb);
        }
        assert_eq!(got.len(), want.len(), "{pix} {range} {space}");
        let diffs: Vec<u32> = got.iter().zip(&want).map(|(a, b)| a.abs_diff(*b) as u32).collect();
        let max = diffs.iter().max().copied().unwrap_or(0);
        let mean = diffs.iter().sum::<u32>() as f64 / diffs.len() as f64;
        eprintln!("{pix} {range} {space}: max {max}, mean {mean:.3} levels from ffmpeg");
        // 4:4:4 goes through swscale's exact path; its 4:2:0 fast path rounds in 8-bit tables.
        let (max_ok, mean_ok) = if pix == "yuv444p" { (1, 0.01) } else { (3, 0.75) };
        if !(max <= max_ok && mean < mean_ok) {
            worst.push(format!("{pix} {range} {space}: max {max}, mean {mean:.3}"));
        }
    }
    assert!(worst.is_empty(), "{worst:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// A folder filled by a writer while `--follow` watches it: files renamed into place and files
/// written in place in two halves, slower than the stream. The result equals the reference.
#[test]
fn follow_a_folder_while_it_is_filled() {
    let d = scratch("live_follow");
    let inbox = d.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let out = d.join("out");
    let child = ivggt_cmd(&inbox, &out, &["--follow", "--idle-timeout", "3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let src = golden_frames();
    let writer = std::thread::spawn(move || {
        for i in 0..FRAMES {
            let name = format!("{i:06}.png");
            let bytes = std::fs::read(src.join(&name)).unwrap();
            if i % 2 == 0 {
                // Written elsewhere, renamed into place (a hidden temporary name is never a frame).
                let tmp = inbox.join(format!(".{name}.part"));
                std::fs::write(&tmp, &bytes).unwrap();
                std::fs::rename(&tmp, inbox.join(&name)).unwrap();
            } else {
                // Written in place with a pause: half a file must not be taken.
                let mut f = std::fs::File::create(inbox.join(&name)).unwrap();
                f.write_all(&bytes[..bytes.len() / 2]).unwrap();
                f.flush().unwrap();
                std::thread::sleep(Duration::from_millis(100));
                f.write_all(&bytes[bytes.len() / 2..]).unwrap();
            }
            std::thread::sleep(Duration::from_millis(150));
        }
    });
    writer.join().unwrap();
    let o = child.wait_with_output().unwrap();
    assert_ok(&o);
    check_against_reference(&out);
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams[7].file, "000007.png");
    assert_eq!(cams[7].timestamp, Timestamp::Name("000007.png".into()));
    std::fs::remove_dir_all(&d).unwrap();
}

/// `--realtime` on a stream that arrives faster than inference: frames are dropped, the latest
/// is always taken (so the last one is processed), and taken + dropped = every frame.
#[test]
fn realtime_drops_frames_and_keeps_the_latest() {
    let d = scratch("live_realtime");
    let y = d.join("v.y4m");
    ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=25", "-frames:v", "60", "-pix_fmt", "yuv420p", "-f", "yuv4mpegpipe", y.to_str().unwrap()]);
    let out = d.join("out");
    let o = run_stdin(std::fs::read(&y).unwrap(), &out, &["--realtime"]);
    assert_ok(&o);
    let s = summary(&out);
    let (frames, dropped) = (s["frames"].as_u64().unwrap(), s["dropped_frames"].as_u64().unwrap());
    assert!(dropped > 0, "{s}");
    assert_eq!(frames + dropped, 60, "{s}");
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.last().unwrap().file, "stdin#000059");
    let idx: Vec<u64> = cams.iter().map(|c| c.file[6..].parse().unwrap()).collect();
    assert!(idx.windows(2).all(|w| w[0] < w[1]), "{idx:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// SIGINT while `--follow` waits for a file: exit 130, status `interrupted`, every file complete.
#[test]
fn interrupt_while_following() {
    let d = scratch("live_follow_sigint");
    let inbox = d.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    for i in 0..2 {
        let f = format!("{i:06}.png");
        std::fs::copy(golden_frames().join(&f), inbox.join(&f)).unwrap();
    }
    let out = d.join("out");
    let child = ivggt_cmd(&inbox, &out, &["--follow"]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    // Wait until both frames are done (their camera lines are written), then interrupt.
    let cams = out.join("cameras.jsonl");
    let t = std::time::Instant::now();
    while std::fs::read_to_string(&cams).map(|s| s.lines().count()).unwrap_or(0) < 2 {
        assert!(t.elapsed() < Duration::from_secs(60), "the two frames never finished");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(200));
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    let s = summary(&out);
    assert_eq!(s["status"], "interrupted");
    assert_eq!(s["frames"], 2);
    assert_eq!(cameras::read(&cams).unwrap().len(), 2);
    ivggt_cli::output::ply::read(&out.join("cloud.ply")).unwrap();
    std::fs::remove_dir_all(&d).unwrap();
}

// ---- bad live input ------------------------------------------------------------------------

fn tiny_video(d: &Path) -> PathBuf {
    let v = d.join("t.mkv");
    ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=10", "-frames:v", "3", "-c:v", "ffv1", v.to_str().unwrap()]);
    v
}

#[test]
fn ffmpeg_missing() {
    let d = scratch("live_no_ffmpeg");
    let v = tiny_video(&d);
    let out = d.join("out");
    assert_fails_with(
        &run(&v, &out, &["--ffmpeg", "/nonexistent/ffmpeg"]),
        &["video", "t.mkv", "ffmpeg not found (no program /nonexistent/ffmpeg)", "--ffmpeg PATH"],
    );
    let o = ivggt_cmd(&v, &out, &[]).env("PATH", d.join("empty")).output().unwrap();
    assert_fails_with(&o, &["ffmpeg not found (no `ffmpeg` on PATH)", "apt-get install ffmpeg"]);
    assert!(!out.exists(), "nothing is written before the input opens");
}

#[test]
fn a_file_that_is_not_a_video() {
    let d = scratch("live_not_video");
    let f = d.join("notes.mp4");
    std::fs::write(&f, b"these are not frames\n").unwrap();
    let out = d.join("out");
    assert_fails_with(
        &run(&f, &out, &[]),
        &["video", "notes.mp4", "ffmpeg cannot decode it", "Invalid data found"],
    );
    assert!(!out.exists());
}

/// ffmpeg dying mid-stream (a camera unplugged, a network stream cut): simulated by a stand-in
/// ffmpeg that delivers two frames and fails. The error names the stream and ffmpeg's last
/// words; the two frames already written stay valid.
#[test]
fn the_source_disappears_mid_stream() {
    let d = scratch("live_disappears");
    let v = tiny_video(&d);
    let fake = d.join("fake-ffmpeg");
    let frame = 84 * 56 * 3;
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\nfor n in 0 1; do\n  echo \"[Parsed_showinfo_0 @ 0x1] n: $n pts: $n pts_time:0.$n pos: -1 fmt:rgb24 sar:1/1 s:84x56 i:P\" >&2\n  head -c {frame} /dev/zero\ndone\necho '[video4linux2,v4l2 @ 0x2] ioctl(VIDIOC_DQBUF): No such device' >&2\nexit 1\n"
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = d.join("out");
    let o = run(&v, &out, &["--ffmpeg", fake.to_str().unwrap()]);
    assert_fails_with(&o, &["t.mkv", "ffmpeg stopped with an error after 2 frame(s)", "No such device"]);
    let s = summary(&out);
    assert_eq!((s["status"].as_str(), s["frames"].as_u64()), (Some("failed"), Some(2)));
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.len(), 2);
    assert_eq!(cams[1].timestamp, Timestamp::Seconds(0.1));
    npy::read_f32(&out.join("depth/000001.npy")).unwrap();
}

#[test]
fn y4m_stream_ends_mid_frame() {
    let d = scratch("live_y4m_cut");
    let y = d.join("v.y4m");
    ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=10", "-frames:v", "3", "-pix_fmt", "yuv420p", "-f", "yuv4mpegpipe", y.to_str().unwrap()]);
    let data = std::fs::read(&y).unwrap();
    let out = d.join("out");
    let o = run_stdin(data[..data.len() - 1000].to_vec(), &out, &[]);
    assert_fails_with(&o, &["stdin: the stream ended mid-frame (frame 2"]);
    let s = summary(&out);
    assert_eq!((s["status"].as_str(), s["frames"].as_u64()), (Some("failed"), Some(2)));
    assert_eq!(cameras::read(&out.join("cameras.jsonl")).unwrap().len(), 2);
}

#[test]
fn y4m_header_that_lies() {
    let d = scratch("live_y4m_lies");
    let y = d.join("v.y4m");
    ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=10", "-frames:v", "3", "-pix_fmt", "yuv420p", "-f", "yuv4mpegpipe", y.to_str().unwrap()]);
    let data = std::fs::read(&y).unwrap();
    // Claims 4:4:4 over 4:2:0 data: the first "frame" swallows the next FRAME marker.
    let nl = data.iter().position(|&b| b == b'\n').unwrap();
    let header = String::from_utf8(data[..nl].to_vec()).unwrap();
    assert!(header.contains(" C420jpeg"), "{header}");
    let mut bad = header.replacen(" C420jpeg", " C444", 1).into_bytes();
    bad.extend_from_slice(&data[nl..]);
    let out = d.join("out");
    assert_fails_with(&run_stdin(bad, &out, &[]), &["stdin", "the header does not match the data"]);
    // A header without a size.
    assert_fails_with(&run_stdin(b"YUV4MPEG2 F25:1 C420\nFRAME\n".to_vec(), &d.join("out2"), &[]), &["stdin: YUV4MPEG2 header"]);
    assert!(!d.join("out2").exists());
}

#[test]
fn stdin_that_is_no_known_stream() {
    let d = scratch("live_stdin_garbage");
    let out = d.join("out");
    assert_fails_with(
        &run_stdin(b"\x1a\x45\xdf\xa3 matroska? no".to_vec(), &out, &[]),
        &["stdin: neither a YUV4MPEG2 stream nor JPEG/PNG images (it starts with 1a 45 df a3"],
    );
    assert_fails_with(&run_stdin(Vec::new(), &out, &[]), &["stdin: empty stream"]);
    // A PNG stream cut inside its second image.
    let png = std::fs::read(golden_frames().join("000000.png")).unwrap();
    let mut cut = png.clone();
    cut.extend_from_slice(&png[..png.len() / 2]);
    let o = run_stdin(cut, &out, &[]);
    assert_fails_with(&o, &["stdin: the stream ended mid-image (image 1"]);
    assert_eq!(summary(&out)["frames"], 1);
}

#[test]
fn options_that_do_not_fit_the_input() {
    let d = scratch("live_bad_options");
    let out = d.join("out");
    let v = tiny_video(&d);
    assert_fails_with(&run(&v, &out, &["--follow"]), &["--follow watches a folder"]);
    assert_fails_with(&run(&golden_frames(), &out, &["--realtime"]), &["--realtime", "add --follow"]);
    assert_fails_with(&run(&golden_frames(), &out, &["--idle-timeout", "2"]), &["--idle-timeout", "add --follow"]);
    assert_fails_with(&run(Path::new("/dev/video97"), &out, &[]), &["camera /dev/video97 does not exist"]);
    let o = run(&golden_frames(), &out, &["--stride", "0"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // An unreachable stream URL: ffmpeg's refusal, naming the URL.
    assert_fails_with(&run(Path::new("http://127.0.0.1:9/live.mp4"), &out, &[]), &["stream http://127.0.0.1:9/live.mp4", "ffmpeg cannot decode it"]);
    assert!(!out.exists());
}

#[test]
fn stride_on_a_video_and_on_a_folder() {
    let d = scratch("live_stride");
    let v = d.join("v.mkv");
    let pattern = golden_frames().join("%06d.png");
    ffmpeg(&["-framerate", "10", "-i", pattern.to_str().unwrap(), "-c:v", "ffv1", "-pix_fmt", "bgr0", v.to_str().unwrap()]);
    let (a, b) = (d.join("video"), d.join("folder"));
    assert_ok(&run(&v, &a, &["--stride", "4"]));
    assert_ok(&run(&golden_frames(), &b, &["--stride", "4"]));
    let files = |o: &Path| cameras::read(&o.join("cameras.jsonl")).unwrap().into_iter().map(|c| c.file).collect::<Vec<_>>();
    assert_eq!(files(&a), ["v.mkv#000000", "v.mkv#000004", "v.mkv#000008"]);
    assert_eq!(files(&b), ["000000.png", "000004.png", "000008.png"]);
    assert_same_maps(&a, &b, 3);
    assert_eq!(timestamps(&a), [0.0, 0.4, 0.8].map(Timestamp::Seconds));
    std::fs::remove_dir_all(&d).unwrap();
}

/// `--realtime` on a video file: ffmpeg reads it at its frame rate (400 frames/s here, far
/// faster than inference), so frames are dropped; the latest is always taken.
#[test]
fn realtime_video_is_read_at_its_frame_rate() {
    let d = scratch("live_realtime_video");
    let v = d.join("fast.mkv");
    ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=400", "-frames:v", "200", "-c:v", "ffv1", v.to_str().unwrap()]);
    let out = d.join("out");
    assert_ok(&run(&v, &out, &["--realtime"]));
    let s = summary(&out);
    let (frames, dropped) = (s["frames"].as_u64().unwrap(), s["dropped_frames"].as_u64().unwrap());
    assert!(dropped > 0 && frames + dropped == 200, "{s}");
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.last().unwrap().file, "fast.mkv#000199");
    // Matroska keeps milliseconds: frame 199 at 497.5 ms is stored as 498.
    assert_eq!(cams.last().unwrap().timestamp, Timestamp::Seconds(0.498));
    std::fs::remove_dir_all(&d).unwrap();
}

/// `--follow --realtime` on a folder that already holds settled files: only the newest is
/// taken, the others count as dropped.
#[test]
fn follow_realtime_takes_the_newest_file() {
    let d = scratch("live_follow_realtime");
    let inbox = d.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    for i in 0..5 {
        let f = format!("{i:06}.png");
        std::fs::copy(golden_frames().join(&f), inbox.join(&f)).unwrap();
    }
    std::thread::sleep(Duration::from_millis(700)); // past the settle time (0.5 s)
    let out = d.join("out");
    assert_ok(&run(&inbox, &out, &["--follow", "--realtime", "--idle-timeout", "1"]));
    let s = summary(&out);
    assert_eq!((s["frames"].as_u64(), s["dropped_frames"].as_u64()), (Some(1), Some(4)), "{s}");
    assert_eq!(cameras::read(&out.join("cameras.jsonl")).unwrap()[0].file, "000004.png");
    std::fs::remove_dir_all(&d).unwrap();
}

/// SIGINT while `--follow` still waits for its first file: exit 130, nothing written.
#[test]
fn interrupt_before_the_first_frame() {
    let d = scratch("live_sigint_first");
    let inbox = d.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let out = d.join("out");
    let child = ivggt_cmd(&inbox, &out, &["--follow"]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    assert!(stderr(&o).contains("interrupted while waiting for the first frame in"), "{}", stderr(&o));
    assert!(!out.exists(), "nothing is written before the first frame");
    std::fs::remove_dir_all(&d).unwrap();
}

/// An endless-style live stream keeps memory flat: a Y4M stream of 100 frames on stdin ends with
/// the same KV arena and, within allocator noise, the same peak resident set as one of 10.
#[test]
fn live_stream_memory_is_flat() {
    let d = scratch("live_flat");
    let mut seen = Vec::new();
    for n in [10, 100] {
        let y = d.join(format!("{n}.y4m"));
        ffmpeg(&["-f", "lavfi", "-i", "testsrc2=size=84x56:rate=25", "-frames:v", &n.to_string(), "-pix_fmt", "yuv420p", "-f", "yuv4mpegpipe", y.to_str().unwrap()]);
        let out = d.join(format!("out{n}"));
        assert_ok(&run_stdin(std::fs::read(&y).unwrap(), &out, &["--cloud-points", "3000", "--no-progress-bar"]));
        let s = summary(&out);
        assert_eq!(s["frames"], n);
        assert_eq!(s["arena"]["bound"], "budget");
        seen.push((s["arena"]["kv_bytes"].as_u64().unwrap(), s["peak_rss_bytes"].as_u64().unwrap()));
    }
    assert_eq!(seen[0].0, seen[1].0, "the KV arena depends on the stream length");
    assert!(seen[1].1 < seen[0].1 + (8 << 20), "peak RSS grew from {} to {} bytes", seen[0].1, seen[1].1);
    std::fs::remove_dir_all(&d).unwrap();
}

/// A stream URL: the golden frames' lossless video served over HTTP by a small server here
/// (every request gets the whole file, not seekable, like a live stream) reproduces the
/// reference.
#[test]
fn http_stream_url_matches_the_reference() {
    use std::io::Read;
    let d = scratch("live_http");
    let v = d.join("v.mkv");
    let pattern = golden_frames().join("%06d.png");
    ffmpeg(&["-framerate", "10", "-i", pattern.to_str().unwrap(), "-c:v", "ffv1", "-pix_fmt", "bgr0", v.to_str().unwrap()]);
    let body = std::fs::read(&v).unwrap();
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut c) = conn else { return };
            let mut req = [0u8; 4096];
            let _ = c.read(&mut req);
            let head = format!("HTTP/1.0 200 OK\r\nContent-Type: video/x-matroska\r\nContent-Length: {}\r\n\r\n", body.len());
            let _ = c.write_all(head.as_bytes()).and_then(|_| c.write_all(&body));
        }
    });
    let url = format!("http://127.0.0.1:{port}/v.mkv");
    let out = d.join("out");
    assert_ok(&run(Path::new(&url), &out, &[]));
    check_against_reference(&out);
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams[4].file, format!("{url}#000004"));
    assert_eq!(cams[4].timestamp, Timestamp::Seconds(0.4));
    std::fs::remove_dir_all(&d).unwrap();
}
