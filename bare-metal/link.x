/* The image's memory map on QEMU `virt` (RAM from 0x4000_0000). QEMU puts the device tree at
 * the start of RAM for an ELF kernel, so the image starts 2 MiB in; boot.rs leaves those first
 * 2 MiB unmapped, which makes them the stack's guard: the stack comes first and grows down
 * into them, so an overflow faults instead of corrupting the model's data.
 *
 * RAM's LENGTH bounds code and data together (the linker refuses an image that does not fit);
 * src/memory_map.rs asserts the data regions against their own limit at compile time. */
ENTRY(_start)

MEMORY
{
    RAM (rwx) : ORIGIN = 0x40200000, LENGTH = 24M
}

SECTIONS
{
    .stack (NOLOAD) : ALIGN(16) {
        KEEP(*(.bss.boot_stack))
    } > RAM

    .text : ALIGN(4096) {
        KEEP(*(.text.boot))
        *(.text .text.*)
    } > RAM

    .rodata : ALIGN(4096) {
        *(.rodata .rodata.*)
    } > RAM

    .data : ALIGN(64) {
        *(.data .data.*)
    } > RAM

    .bss (NOLOAD) : ALIGN(64) {
        __bss_start = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(16);
        __bss_end = .;
    } > RAM

    /DISCARD/ : {
        *(.eh_frame .eh_frame_hdr)
    }
}
