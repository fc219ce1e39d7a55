//! What the image carries in its read-only data: the model file and its tensor table, the
//! golden frames and upstream's outputs for them (all prepared by build.rs), and the
//! [`WeightSource`] that lends the model's tensors to the core straight from the image.

use ivggt_core::weights::{DType, TensorRef, WeightSource};

/// Bytes aligned for any element type the model or the golden vectors use (and for NEON
/// loads), so that they can be viewed in place as f32, f16, i8 or u32.
#[repr(C, align(64))]
pub struct Aligned<T: ?Sized>(pub T);

/// One tensor of the embedded model file: `start..end` are byte offsets in [`MODEL`].
pub struct EmbeddedTensor {
    pub name: &'static str,
    pub dtype: DType,
    pub shape: &'static [usize],
    pub start: usize,
    pub end: usize,
}

include!(concat!(env!("OUT_DIR"), "/embedded.rs"));

/// The embedded model file as the core's weight source (tensors sorted by name, build.rs).
pub struct EmbeddedModel;

impl WeightSource<'static> for EmbeddedModel {
    fn tensor(&self, name: &str) -> Option<TensorRef<'static>> {
        let t = &TENSORS[TENSORS.binary_search_by(|t| t.name.cmp(name)).ok()?];
        Some(TensorRef { dtype: t.dtype, shape: t.shape, bytes: MODEL.0.get(t.start..t.end)? })
    }
}

/// 4-byte little-endian values embedded by build.rs, viewed in place.
pub fn values<T: bytemuck::AnyBitPattern>(bytes: &'static [u8]) -> &'static [T] {
    // Cannot fail: `Aligned` gives 64-byte alignment and build.rs writes whole values; an
    // empty view would fail the parity check loudly rather than pass.
    bytemuck::try_cast_slice(bytes).unwrap_or(&[])
}
