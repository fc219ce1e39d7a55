//! From reset to Rust: the entry point, the FP/SIMD enable, an identity-mapped MMU, `.bss`,
//! the stack, and what happens on an unexpected exception.
//!
//! Order matters. Rust code uses the FP/SIMD registers everywhere (f32 arithmetic, and the
//! compiler's own 16-byte copies), so `CPACR_EL1.FPEN` is set before the first Rust
//! instruction. The MMU comes next: with it off every data access is Device memory, where an
//! unaligned NEON load faults and exclusive loads/stores (atomics) are not guaranteed, and
//! nothing is cached; the core assumes ordinary memory.

use core::arch::global_asm;

/// Bytes of the boot stack: 1 MiB by default (loading needs 573 KiB, measured by
/// `stack_high_water`; README), `IVGGT_BARE_METAL_STACK_KIB` at build time.
pub const STACK_BYTES: usize = crate::embedded::STACK_KIB * 1024;

/// What the stack is painted with before Rust runs, to measure how deep it was used.
const STACK_PAINT: u64 = 0x5AA5_5AA5_5AA5_5AA5;

#[repr(C, align(16))]
pub struct Stack([u8; STACK_BYTES]);

/// The boot stack, first in RAM (link.x): it grows down into the unmapped first 2 MiB of RAM.
#[link_section = ".bss.boot_stack"]
static mut BOOT_STACK: Stack = Stack([0; STACK_BYTES]);

/// A small stack of its own for the exception handler, so that a stack overflow is reported
/// rather than faulting again.
pub const EXCEPTION_STACK_BYTES: usize = 16 * 1024;
#[repr(C, align(16))]
struct ExceptionStack([u8; EXCEPTION_STACK_BYTES]);
static mut EXCEPTION_STACK: ExceptionStack = ExceptionStack([0; EXCEPTION_STACK_BYTES]);

// Translation tables, identity mapping, 4 KiB granule, 39-bit addresses (TCR_EL1.T0SZ = 25,
// so the walk starts at level 1 with 1 GiB entries):
//   0x0000_0000..0x4000_0000  Device-nGnRnE, never executable (flash, GIC, PL011 UART, ...)
//   0x4000_0000..0x4020_0000  unmapped: the device tree QEMU loaded, and the stack's guard
//   0x4020_0000..0x8000_0000  Normal memory, write-back cacheable, inner shareable (the image)
// MAIR_EL1: attribute 0 = 0x00 (Device-nGnRnE), attribute 1 = 0xFF (Normal, WB RW-allocate).
global_asm!(
    r#"
    .section .rodata.page_tables, "a"
    .balign 4096
ivggt_l1_table:
    .quad 0x0060000000000401            // block 0 GiB: AF | Device (attr 0) | UXN | PXN
    .quad ivggt_l2_table + 3            // table: RAM's first GiB in 2 MiB blocks
    .fill 510, 8, 0
    .balign 4096
ivggt_l2_table:
    .quad 0                             // 0x4000_0000: unmapped (device tree, stack guard)
    .set ivggt_block, 0x40200000
    .rept 511
    .quad ivggt_block + 0x705           // block: AF | inner shareable | Normal (attr 1)
    .set ivggt_block, ivggt_block + 0x200000
    .endr

    .section .text.boot, "ax"
    .global _start
_start:
    // Only the first core runs the program; any other parks.
    mrs     x0, mpidr_el1
    and     x0, x0, #0xff
    cbnz    x0, ivggt_park
    // QEMU's virt board starts the kernel at EL1 unless EL2/EL3 are emulated.
    mrs     x0, CurrentEL
    cmp     x0, #(1 << 2)
    b.ne    ivggt_wrong_el

    // FP/SIMD at EL1 and EL0: CPACR_EL1.FPEN = 0b11, before any Rust code.
    mov     x0, #(3 << 20)
    msr     cpacr_el1, x0
    isb

    adrp    x0, ivggt_vectors
    add     x0, x0, :lo12:ivggt_vectors
    msr     vbar_el1, x0

    // MMU: attributes, translation control, tables, then SCTLR_EL1.M | C | I, with alignment
    // checking (A) off so that ordinary unaligned accesses behave as on any OS.
    mov     x0, #0xff00
    msr     mair_el1, x0
    ldr     x0, =0x803519                // T0SZ 25, IRGN0/ORGN0 WB-WA, SH0 inner, TG0 4K, EPD1
    msr     tcr_el1, x0
    adrp    x0, ivggt_l1_table
    msr     ttbr0_el1, x0
    isb
    tlbi    vmalle1
    dsb     nsh
    isb
    mrs     x0, sctlr_el1
    ldr     x1, =((1 << 0) | (1 << 2) | (1 << 12))
    orr     x0, x0, x1
    bic     x0, x0, #(1 << 1)
    msr     sctlr_el1, x0
    isb

    // Zero .bss (16-byte aligned at both ends, link.x).
    ldr     x0, =__bss_start
    ldr     x1, =__bss_end
1:  cmp     x0, x1
    b.hs    2f
    stp     xzr, xzr, [x0], #16
    b       1b
2:
    // Paint the stack, then point sp at its top.
    adrp    x0, {stack}
    add     x0, x0, :lo12:{stack}
    ldr     x1, ={stack_bytes}
    add     x1, x0, x1
    ldr     x2, ={paint}
3:  cmp     x0, x1
    b.hs    4f
    stp     x2, x2, [x0], #16
    b       3b
4:  mov     sp, x1
    bl      {main}
ivggt_park:
    wfe
    b       ivggt_park

ivggt_wrong_el:
    // Semihosting SYS_EXIT (0x18), ADP_Stopped_ApplicationExit with status 3: no Rust yet.
    adr     x1, ivggt_exit_block
    mov     x0, #0x18
    hlt     #0xf000
    b       ivggt_park
    .balign 8
ivggt_exit_block:
    .quad 0x20026, 3

    // The exception vector table: 16 entries of 128 bytes. Nothing is expected to trap, so
    // every entry reports what happened and exits.
    .balign 2048
ivggt_vectors:
    .set ivggt_vector, 0
    .rept 16
    .balign 128
    mov     x0, #ivggt_vector
    b       ivggt_exception
    .set ivggt_vector, ivggt_vector + 1
    .endr
ivggt_exception:
    adrp    x1, {exception_stack}
    add     x1, x1, :lo12:{exception_stack}
    ldr     x2, ={exception_stack_bytes}
    add     sp, x1, x2
    mrs     x1, esr_el1
    mrs     x2, elr_el1
    mrs     x3, far_el1
    bl      {exception}
    b       ivggt_park
"#,
    stack = sym BOOT_STACK,
    stack_bytes = const STACK_BYTES,
    paint = const STACK_PAINT,
    exception_stack = sym EXCEPTION_STACK,
    exception_stack_bytes = const EXCEPTION_STACK_BYTES,
    main = sym crate::main,
    exception = sym exception,
);

/// Reports an unexpected exception (vector index, syndrome, return and fault addresses) and
/// exits with status 3.
extern "C" fn exception(vector: u64, esr: u64, elr: u64, far: u64) -> ! {
    let guard = (0x4000_0000..0x4020_0000).contains(&far);
    semihosting::eprintln!(
        "bare metal: unexpected exception (vector {vector}, ESR_EL1 {esr:#x}, ELR_EL1 {elr:#x}, FAR_EL1 {far:#x}){}",
        if guard { ": a stack overflow into the guard region" } else { "" }
    );
    semihosting::process::exit(3)
}

/// Deepest the boot stack has been so far, in bytes: the painted words the program never
/// overwrote lie at its bottom.
pub fn stack_high_water() -> usize {
    let base = core::ptr::addr_of!(BOOT_STACK) as *const u64;
    let words = STACK_BYTES / 8;
    let mut untouched = 0;
    // SAFETY: reads the stack's own bytes below the live frames (nothing else writes there), as
    // u64 through a raw pointer into the static; volatile, since the compiler cannot know the
    // program's calls wrote them.
    while untouched < words && unsafe { core::ptr::read_volatile(base.add(untouched)) } == STACK_PAINT {
        untouched += 1;
    }
    STACK_BYTES - untouched * 8
}

/// Paints the unused part of the stack again (below the caller's frame), so that
/// [`stack_high_water`] then measures what runs after this call.
#[inline(never)]
pub fn repaint_stack() {
    let sp: usize;
    // SAFETY: reads the stack pointer.
    unsafe { core::arch::asm!("mov {}, sp", out(reg) sp, options(nomem, nostack)) };
    let base = core::ptr::addr_of_mut!(BOOT_STACK) as *mut u64;
    // Leave a margin below sp: this function's own callees (none) and interrupts (none) aside,
    // nothing lives there.
    let words = (sp.saturating_sub(base as usize + 256)) / 8;
    for i in 0..words.min(STACK_BYTES / 8) {
        // SAFETY: the words lie in the boot stack below the live frames.
        unsafe { core::ptr::write_volatile(base.add(i), STACK_PAINT) };
    }
}

/// Guest time in microseconds, from the generic timer's virtual counter.
pub fn micros() -> u64 {
    let (count, freq): (u64, u64);
    // SAFETY: reading the counter and its frequency has no side effect; EL1 may read both.
    unsafe {
        core::arch::asm!("isb", "mrs {c}, cntvct_el0", "mrs {f}, cntfrq_el0", c = out(reg) count, f = out(reg) freq, options(nomem, nostack));
    }
    if freq == 0 {
        return 0;
    }
    (count as u128 * 1_000_000 / freq as u128) as u64
}
