#!/usr/bin/env bash
# Bare-metal CI: the tiny golden model streaming on aarch64-unknown-none under qemu-system
# (QEMU `virt`, no OS, no allocator; bare-metal/README.md). Builds the image, boots it, and
# requires exit status 0 (parity with the golden vectors), the summary line and no allocator in
# its symbols, and the same of the int8 image; then builds the self-test image (each frame checked against the next frame's
# reference) and requires it to fail with status 1, so a check that cannot fail would be
# caught; then an image with too small a stack, which must report the overflow (status 3).
# Idempotent: installs only what is missing.
#
# Speed under emulation means nothing; the guest times it prints are not checked.
#
# Knobs: CARGO_TARGET_DIR as usual (default: ./target); IVGGT_BARE_METAL_FRAMES (default 3) and
# IVGGT_BARE_METAL_WEIGHTS (f16 default, or int8) for the image that must pass.
set -euo pipefail
cd "$(dirname "$0")/.."

T0=$(date +%s)
TGT=${CARGO_TARGET_DIR:-$PWD/target}
export CARGO_TARGET_DIR=$TGT
export CARGO_TERM_COLOR=${CARGO_TERM_COLOR:-never}
IMAGE="$TGT/aarch64-unknown-none/release/ivggt-bare-metal"
# Emulation is ~50x slower than native; 3 frames take about 10 s of CPU. The timeout only
# guards against a hang (a guest that neither exits nor faults).
QEMU=(timeout 600 qemu-system-aarch64 -M virt -cpu max -m 256M -semihosting -nographic -nic none -kernel)

step() {
    local name=$1
    shift
    echo "==> [bare-metal] $name: $*"
    local s rc=0
    s=$(date +%s)
    "$@" || rc=$?
    echo "<== [bare-metal] $name: $(($(date +%s) - s))s (status $rc)"
    return "$rc"
}

# 1. qemu-system-aarch64 (Debian's qemu-system-arm) and the Rust target, installed once.
if ! dpkg-query -W -f='${Status}' qemu-system-arm 2>/dev/null | grep -q "install ok installed"; then
    export DEBIAN_FRONTEND=noninteractive
    step apt-update apt-get update -qq
    step apt-install apt-get install -y -qq --no-install-recommends qemu-system-arm
else
    echo "==> [bare-metal] apt: qemu-system-arm already installed"
fi
command -v qemu-system-aarch64 >/dev/null
if ! rustup target list --installed | grep -qx aarch64-unknown-none; then
    step rustup-target rustup target add aarch64-unknown-none
fi

build() {
    (cd bare-metal && cargo build --release --locked)
}

# 2. The image that must pass.
step build build
out=$(mktemp)
trap 'rm -f "$out"' EXIT
set +e
step boot "${QEMU[@]}" "$IMAGE" 2>&1 | tee "$out"
status=${PIPESTATUS[0]}
set -e
if [ "$status" -ne 0 ]; then
    echo "==> [bare-metal] FAILED: the image exited with status $status" >&2
    exit 1
fi
grep -Eq "^bare metal: [0-9]+ frames, worst rel error " "$out"
# No allocator at all: neither the alloc crate's entry points nor a global allocator's shims.
if nm "$IMAGE" | grep -E "__rust_alloc|__rg_alloc|__rust_alloc_error_handler|__rdl_alloc"; then
    echo "==> [bare-metal] FAILED: the image links an allocator" >&2
    exit 1
fi

# 2b. The same with the int8 model file (its own, wider bounds).
step build-int8 env IVGGT_BARE_METAL_WEIGHTS=int8 bash -c 'cd bare-metal && cargo build --release --locked'
status=0
step boot-int8 "${QEMU[@]}" "$IMAGE" >"$out" 2>&1 || status=$?
grep "^bare metal" "$out" || true
if [ "$status" -ne 0 ]; then
    cat "$out"
    echo "==> [bare-metal] FAILED: the int8 image exited with status $status" >&2
    exit 1
fi

# 3. The self-test image must fail parity, with status 1.
step build-mismatch env IVGGT_BARE_METAL_MISMATCH=1 bash -c 'cd bare-metal && cargo build --release --locked'
status=0
step boot-mismatch "${QEMU[@]}" "$IMAGE" >"$out" 2>&1 || status=$?
grep "^bare metal" "$out" || true
if [ "$status" -ne 1 ] || ! grep -q "parity FAILED" "$out"; then
    echo "==> [bare-metal] FAILED: the mismatched image exited with status $status, expected 1 (parity FAILED)" >&2
    exit 1
fi
echo "==> [bare-metal] the mismatched image failed parity, as it must"

# 4. An image whose stack is too small (loading needs 573 KiB) must fault into the unmapped
# guard below the stack and report it, with status 3, rather than corrupt memory or hang.
step build-small-stack env IVGGT_BARE_METAL_STACK_KIB=256 bash -c 'cd bare-metal && cargo build --release --locked'
status=0
step boot-small-stack "${QEMU[@]}" "$IMAGE" >"$out" 2>&1 || status=$?
grep "^bare metal" "$out" || true
if [ "$status" -ne 3 ] || ! grep -q "stack overflow into the guard region" "$out"; then
    echo "==> [bare-metal] FAILED: the small-stack image exited with status $status, expected 3 (stack overflow)" >&2
    exit 1
fi
echo "==> [bare-metal] the small-stack image reported its stack overflow, as it must"

# Leave the passing image in place for whoever runs it next.
step rebuild build
echo "==> [bare-metal] all bare-metal checks passed in $(($(date +%s) - T0))s"
