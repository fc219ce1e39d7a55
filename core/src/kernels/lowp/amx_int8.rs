//! AMX-INT8 micro-kernel: `tdpbssd` (signed × signed bytes, i32 sums) on 2 × 2 tiles, 32 rows
//! × 32 outputs per call. The sums are exact, so it agrees with the scalar reference bit for bit.

use super::amx::{amx_block, begin, end, KC_BYTES, PREFETCH_BYTES};
use super::{I8Kernel, Tile};

pub(super) const KERNEL: I8Kernel = I8Kernel { name: "amx-int8", mr: 32, kgroup: 4, tile, begin, end, tiled: true, prefetches_out: true, kc_bytes: KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for 32 rows, `kc >= 64`; tiles configured by [`begin`].
unsafe fn tile(t: &Tile<i8, i32>) {
    amx_block!("tdpbssd", t, i8)
}
