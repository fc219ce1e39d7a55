//! Preprocessing against upstream's `load_and_preprocess_images` on the real photos.

mod common;
use ivggt_cli::preprocess::{geometry, load_frame, Mode};

fn check(mode: Mode, key: &str) {
    let gold = common::golden("building_preprocessed.safetensors");
    let (shape, want) = common::tensor_f32(&gold, key);
    let (s, h, w) = (shape[0], shape[2], shape[3]);
    let dir = common::shared().join("images/building");
    let mut total = 0usize;
    let mut within = 0usize;
    let mut exact = 0usize;
    let mut max_diff = 0f32;
    let mut canvas = vec![0u8; h * w * 3];
    for i in 0..s {
        let path = dir.join(format!("{i}.jpg"));
        let g = load_frame(&path, 518, mode, h, w, &mut canvas).unwrap();
        assert_eq!((g.frame_h, g.frame_w), (h, w));
        for c in 0..3 {
            for p in 0..h * w {
                let ours = canvas[p * 3 + c] as f32;
                let theirs = want[((i * 3 + c) * h * w) + p];
                let d = (ours - theirs).abs();
                max_diff = max_diff.max(d);
                total += 1;
                within += (d <= 1.0) as usize;
                exact += (d == 0.0) as usize;
            }
        }
    }
    let frac = within as f64 / total as f64;
    eprintln!(
        "preprocess {key}: {within}/{total} = {:.5}% within one level, {:.3}% exact, max diff {max_diff}",
        100.0 * frac,
        100.0 * exact as f64 / total as f64
    );
    assert!(
        frac >= 0.999,
        "{key}: only {:.4}% within one 8-bit level",
        100.0 * frac
    );
}

#[test]
fn building_crop_matches_upstream() {
    check(Mode::Crop, "crop");
}

#[test]
fn building_pad_matches_upstream() {
    check(Mode::Pad, "pad");
}

#[test]
fn golden_tiny_frames_pass_through_unchanged() {
    // The tiny streams' PNGs are already 84 wide: preprocessing at width 84 must give back
    // exactly the reference tensor `images` (8-bit values / 255).
    let gold = common::golden("tiny_stream_full.safetensors");
    let (shape, want) = common::tensor_f32(&gold, "images");
    let (s, h, w) = (shape[0], shape[2], shape[3]);
    let mut canvas = vec![0u8; h * w * 3];
    let mut chw = vec![0f32; 3 * h * w];
    for i in 0..s {
        let p = common::golden(&format!("tiny_frames_56x84/{i:06}.png"));
        load_frame(&p, 84, Mode::Crop, h, w, &mut canvas).unwrap();
        ivggt_cli::preprocess::to_chw(&canvas, h, w, &mut chw);
        let r = &want[i * 3 * h * w..(i + 1) * 3 * h * w];
        assert_eq!(&chw[..], r, "frame {i}");
    }
    assert!(geometry(84, 56, 84, Mode::Crop).is_ok());
}
