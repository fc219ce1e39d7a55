//! What the two AMX micro-kernels share: the tile configuration and the 2 × 2 tile loop over
//! the whole K (the configuration also serves the bf16 attention, `kernels::attention::amx_bf16`).
//!
//! Stable Rust (1.95) has no AMX intrinsics (`x86_amx_intrinsics` is nightly-only), so the
//! instructions are written with `asm!`; the compiler never uses tile registers itself (AMX
//! is no target feature of ours), so the configuration set by `ldtilecfg` in [`begin`]
//! survives until [`end`] on the same thread. Tiles: C = tmm0..3 (32 rows × 32 outputs of
//! f32/i32), A = tmm4/5 (16 rows × 64 bytes each, one contiguous kB: the driver's tile
//! layout), B = tmm6/7 (one packed panel each: 16 K groups × 16 outputs). Every tile is 16
//! rows × 64 bytes. The loop also asks for the block's output lines (`prefetchw`, two rows per
//! step), so the driver's write-out finds them in L1 without a burst of prefetches stalling it.

/// Palette 1, tiles 0..7 of 16 rows × 64 bytes (the `ldtilecfg` memory format).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

static CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// Loads the tile configuration on this thread.
///
/// # Safety
/// The CPU has AMX-TILE and the process was granted the tile state.
pub(crate) unsafe fn begin() {
    // SAFETY: the caller's contract; CONFIG is 64 valid bytes.
    unsafe { core::arch::asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly)) };
}

/// Releases the tile state (so the OS need not save it on a context switch).
///
/// # Safety
/// As for [`begin`].
pub(crate) unsafe fn end() {
    // SAFETY: the caller's contract.
    unsafe { core::arch::asm!("tilerelease", options(nostack, nomem)) };
}

/// Bytes of K per call: 0, the whole K, so C stays in its tiles from the first product to the
/// last (no store and reload per K chunk); A and B stream from L2, B prefetched into L1.
/// Measured against 512- and 1024-byte chunks (A chunk resident in L1, C reloaded): equal at
/// K = 1024, up to a quarter faster at K = 4096.
pub(super) const KC_BYTES: usize = 0;

/// How far ahead in each B panel the kernel prefetches into L1 (the B tiles come from L2).
pub(super) const PREFETCH_BYTES: usize = 2048;

/// One K chunk of one 32 × 32 block with the dot-product instruction `$insn` (`tdpbf16ps` or
/// `tdpbssd`): C = tmm0..3 loaded from `t.c` (or zeroed on the first chunk), then per 64 bytes
/// of K two A tiles (contiguous 1 kB each: the tile layout) and two B tiles, four products,
/// and the four C tiles stored back. The loads are interleaved with the products that need
/// them, so a product can start while the next tile loads.
macro_rules! amx_block {
    ($insn:literal, $t:expr, $elem:ty) => {{
        let t = $t;
        let steps = t.kc * core::mem::size_of::<$elem>() / 64;
        // SAFETY: the Tile contract in the tile layout (a 32-row block, two panel chunks,
        // 32 × 32 C) and `steps >= 1` (the driver never calls with an empty chunk); `begin`
        // configured the tiles on this thread.
        unsafe {
            core::arch::asm!(
                "test {acc}, {acc}",
                "jz 3f",
                "tileloadd tmm0, [{cl} + {sc}*1]",
                "tileloadd tmm1, [{cl} + {sc}*1 + 64]",
                "tileloadd tmm2, [{cl} + {sc}*1 + 2048]",
                "tileloadd tmm3, [{cl} + {sc}*1 + 2112]",
                "jmp 2f",
                "3:",
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "2:",
                "tileloadd tmm4, [{a} + {s64}*1]",
                "tileloadd tmm6, [{b0} + {s64}*1]",
                concat!($insn, " tmm0, tmm4, tmm6"),
                "tileloadd tmm7, [{b1} + {s64}*1]",
                "prefetcht0 [{b0} + {pd} + 0]",
                "prefetcht0 [{b0} + {pd} + 64]",
                "prefetcht0 [{b0} + {pd} + 128]",
                "prefetcht0 [{b0} + {pd} + 192]",
                "prefetcht0 [{b0} + {pd} + 256]",
                "prefetcht0 [{b0} + {pd} + 320]",
                "prefetcht0 [{b0} + {pd} + 384]",
                "prefetcht0 [{b0} + {pd} + 448]",
                "prefetcht0 [{b0} + {pd} + 512]",
                "prefetcht0 [{b0} + {pd} + 576]",
                "prefetcht0 [{b0} + {pd} + 640]",
                "prefetcht0 [{b0} + {pd} + 704]",
                "prefetcht0 [{b0} + {pd} + 768]",
                "prefetcht0 [{b0} + {pd} + 832]",
                "prefetcht0 [{b0} + {pd} + 896]",
                "prefetcht0 [{b0} + {pd} + 960]",
                concat!($insn, " tmm1, tmm4, tmm7"),
                "tileloadd tmm5, [{a} + {s64}*1 + 1024]",
                "prefetcht0 [{b1} + {pd} + 0]",
                "prefetcht0 [{b1} + {pd} + 64]",
                "prefetcht0 [{b1} + {pd} + 128]",
                "prefetcht0 [{b1} + {pd} + 192]",
                "prefetcht0 [{b1} + {pd} + 256]",
                "prefetcht0 [{b1} + {pd} + 320]",
                "prefetcht0 [{b1} + {pd} + 384]",
                "prefetcht0 [{b1} + {pd} + 448]",
                "prefetcht0 [{b1} + {pd} + 512]",
                "prefetcht0 [{b1} + {pd} + 576]",
                "prefetcht0 [{b1} + {pd} + 640]",
                "prefetcht0 [{b1} + {pd} + 704]",
                "prefetcht0 [{b1} + {pd} + 768]",
                "prefetcht0 [{b1} + {pd} + 832]",
                "prefetcht0 [{b1} + {pd} + 896]",
                "prefetcht0 [{b1} + {pd} + 960]",
                concat!($insn, " tmm2, tmm5, tmm6"),
                concat!($insn, " tmm3, tmm5, tmm7"),
                // Two output rows' lines (32 f32 from an unaligned start: at most three) per
                // step, until the block's rows are asked for.
                "test {pr}, {pr}",
                "jz 4f",
                "prefetchw [{po}]",
                "prefetchw [{po} + 64]",
                "prefetchw [{po} + 124]",
                "add {po}, {pl}",
                "prefetchw [{po}]",
                "prefetchw [{po} + 64]",
                "prefetchw [{po} + 124]",
                "add {po}, {pl}",
                "dec {pr}",
                "4:",
                "add {a}, 2048",
                "add {b0}, 1024",
                "add {b1}, 1024",
                "dec {n}",
                "jnz 2b",
                "tilestored [{cl} + {sc}*1], tmm0",
                "tilestored [{cl} + {sc}*1 + 64], tmm1",
                "tilestored [{cl} + {sc}*1 + 2048], tmm2",
                "tilestored [{cl} + {sc}*1 + 2112], tmm3",
                a = inout(reg) t.a => _,
                b0 = inout(reg) t.w => _,
                b1 = inout(reg) t.w.add(t.wpanel) => _,
                n = inout(reg) steps => _,
                po = inout(reg) t.out => _,
                pl = in(reg) t.out_ld,
                pr = inout(reg) if t.out.is_null() { 0 } else { t.out_rows.div_ceil(super::OUT_ROWS_PER_STEP) } => _,
                cl = in(reg) t.c,
                acc = in(reg) t.accumulate as usize,
                s64 = in(reg) 64usize,
                pd = in(reg) PREFETCH_BYTES,
                sc = in(reg) super::NR * 4,
                options(nostack),
            );
        }
    }};
}
pub(super) use amx_block;

