//! Pose encoding → camera matrices, as upstream's `pose_encoding_to_extri_intri`:
//! `[T, quaternion (x, y, z, w), fov_h, fov_w]` → camera-from-world `[R | T]` (OpenCV axes) and
//! pinhole intrinsics with the principal point at the image centre.

/// Extrinsic `[R | T]` (3x4) from a pose encoding.
pub fn extrinsic(pose: &[f32; 9]) -> [[f32; 4]; 3] {
    let [tx, ty, tz, i, j, k, r, ..] = *pose;
    let two_s = 2.0 / (i * i + j * j + k * k + r * r);
    [
        [1.0 - two_s * (j * j + k * k), two_s * (i * j - k * r), two_s * (i * k + j * r), tx],
        [two_s * (i * j + k * r), 1.0 - two_s * (i * i + k * k), two_s * (j * k - i * r), ty],
        [two_s * (i * k - j * r), two_s * (j * k + i * r), 1.0 - two_s * (i * i + j * j), tz],
    ]
}

/// Intrinsics (pixels) of an `h x w` image from a pose encoding's fields of view.
pub fn intrinsic(pose: &[f32; 9], h: usize, w: usize) -> [[f32; 3]; 3] {
    let (hf, wf) = (h as f32, w as f32);
    let fy = (hf / 2.0) / libm::tanf(pose[7] / 2.0);
    let fx = (wf / 2.0) / libm::tanf(pose[8] / 2.0);
    [[fx, 0.0, wf / 2.0], [0.0, fy, hf / 2.0], [0.0, 0.0, 1.0]]
}
