//! AMX-BF16 micro-kernel: `tdpbf16ps` on 2 × 2 tiles, 32 rows × 32 outputs per call (Sapphire
//! Rapids and later). Intel specifies the products of a K pair are added like `vdpbf16ps`'s,
//! but not how the hardware orders its internal sums, so it is tested against an exact-sum
//! error bound and exactly on inputs where the order cannot matter (see `tests/kernels_lowp.rs`).

use super::amx::{amx_block, begin, end, KC_BYTES, PREFETCH_BYTES};
use super::{Bf16Kernel, Tile};

pub(super) const KERNEL: Bf16Kernel = Bf16Kernel { name: "amx-bf16", mr: 32, kgroup: 2, tile, begin, end, tiled: true, prefetches_out: true, kc_bytes: KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for 32 rows, `kc >= 32`; tiles configured by [`begin`].
unsafe fn tile(t: &Tile<u16, f32>) {
    amx_block!("tdpbf16ps", t, u16)
}
