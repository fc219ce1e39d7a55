//! Preprocessing against upstream's `load_and_preprocess_images` on the real photos.

mod common;
use ivggt_cli::preprocess::{geometry, load_frame, Mode};

fn check(mode: Mode, key: &str) {
    let gold = common::golden("building_preprocessed.safetensors");
    let (shape, want) = common::tensor_f32(&gold, key);
    let (s, h, w) = (shape[0], shape[2], shape[3]);
    let dir = common::data("images/building");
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

/// Small fixtures written by Pillow 13 (tests/data/pillow: grayscale, 4:4:4, 4:2:2, progressive
/// 4:2:0 and odd-sized JPEGs; RGBA, palette and portrait PNGs), preprocessed by upstream's
/// `load_and_preprocess_images` logic with Pillow at two target sizes (upscale and downscale) in
/// both modes: FNV-1a hashes of the resulting 8-bit HWC frames. Bit-exact.
#[test]
fn pillow_fixtures_bit_exact() {
    use ivggt_cli::preprocess::{load_frame, Mode};
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pillow"));
    #[rustfmt::skip]
    let cases = [
        ("gray.jpg", 518, Mode::Crop, 392, 518, 0x2bac6a6592f9b613u64),
        ("gray.jpg", 518, Mode::Pad, 518, 518, 0xd984b5e31df180cb),
        ("gray.jpg", 84, Mode::Crop, 56, 84, 0x684c92a7b08376cb),
        ("gray.jpg", 84, Mode::Pad, 84, 84, 0xab9e29155a73c0fb),
        ("odd_size.jpg", 518, Mode::Crop, 350, 518, 0xdc49369ebfa12e99),
        ("odd_size.jpg", 518, Mode::Pad, 518, 518, 0xe86f3544b273c799),
        ("odd_size.jpg", 84, Mode::Crop, 56, 84, 0xa09437c1ff60a333),
        ("odd_size.jpg", 84, Mode::Pad, 84, 84, 0x90f5d4c1e7042a93),
        ("palette.png", 518, Mode::Crop, 392, 518, 0x7a08b2f84f788235),
        ("palette.png", 518, Mode::Pad, 518, 518, 0xf8319369283aa98d),
        ("palette.png", 84, Mode::Crop, 56, 84, 0x81eb244746aa2765),
        ("palette.png", 84, Mode::Pad, 84, 84, 0xb9eafe75ce810e75),
        ("portrait.png", 518, Mode::Crop, 518, 518, 0x7f69afd13faa02e4),
        ("portrait.png", 518, Mode::Pad, 518, 518, 0x84a4051660db2fce),
        ("portrait.png", 84, Mode::Crop, 84, 84, 0xbe75f1e1cccc6af0),
        ("portrait.png", 84, Mode::Pad, 84, 84, 0x8b1d8bf8c2a2e24d),
        ("rgba.png", 518, Mode::Crop, 392, 518, 0x664a59b2863d529f),
        ("rgba.png", 518, Mode::Pad, 518, 518, 0x5d05f9a180d2056f),
        ("rgba.png", 84, Mode::Crop, 56, 84, 0x054a9f4fd6feeb22),
        ("rgba.png", 84, Mode::Pad, 84, 84, 0x30e1067d2f7d96e2),
        ("s420_progressive.jpg", 518, Mode::Crop, 392, 518, 0xfa9dacff863cc9d3),
        ("s420_progressive.jpg", 518, Mode::Pad, 518, 518, 0xc993e17928652c73),
        ("s420_progressive.jpg", 84, Mode::Crop, 56, 84, 0x6d1d21c5018197c1),
        ("s420_progressive.jpg", 84, Mode::Pad, 84, 84, 0xcca371a2a06c36c1),
        ("s422.jpg", 518, Mode::Crop, 392, 518, 0x133eeb4ddd224dc2),
        ("s422.jpg", 518, Mode::Pad, 518, 518, 0x4ac98abb2e86cffe),
        ("s422.jpg", 84, Mode::Crop, 56, 84, 0xf130423b0e43c473),
        ("s422.jpg", 84, Mode::Pad, 84, 84, 0x1f24d6b30d45cfa3),
        ("s444.jpg", 518, Mode::Crop, 392, 518, 0x6db99afc8101c4c4),
        ("s444.jpg", 518, Mode::Pad, 518, 518, 0xe6952fc16a155a88),
        ("s444.jpg", 84, Mode::Crop, 56, 84, 0x671ff9c282a1c225),
        ("s444.jpg", 84, Mode::Pad, 84, 84, 0xb7b35e220dec7d25),
    ];
    let fnv = |b: &[u8]| b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x0100_0000_01b3));
    let mut failed = Vec::new();
    for (name, target, mode, h, w, hash) in cases {
        let mut canvas = vec![0u8; h * w * 3];
        let g = load_frame(&dir.join(name), target, mode, h, w, &mut canvas).unwrap();
        assert_eq!((g.frame_h, g.frame_w), (h, w), "{name} {target} {mode:?}");
        if fnv(&canvas) != hash {
            failed.push(format!("{name} {target} {mode:?}"));
        }
    }
    assert!(failed.is_empty(), "differ from Pillow: {failed:?}");
}
