#!/usr/bin/env bash
# ARM CI: the core on bare metal (aarch64-unknown-none, and 32-bit thumbv7em-none-eabihf), the
# core's and the golden parity tests cross-compiled for aarch64 Linux and run under user-mode
# qemu (QEMU_CPU=max: NEON, and dotprod for the SDOT path), and `ivggt` cross-built in release
# and smoke-tested under qemu. Idempotent: installs only what is missing.
#
# Speed under emulation means nothing; nothing here measures it.
#
# Knobs: ARM_TESTS=parity (default: the core's tests and the golden parity suites) or all (every
# test of the workspace; not yet timed, and tests/memory_bound.rs streams 10,000 frames, slow
# under emulation); CARGO_TARGET_DIR as usual (default: ./target).
set -euo pipefail
cd "$(dirname "$0")/.."

T0=$(date +%s)
TRIPLE=aarch64-unknown-linux-gnu
SYSROOT=/usr/aarch64-linux-gnu
TGT=${CARGO_TARGET_DIR:-$PWD/target}
ARM_TESTS=${ARM_TESTS:-parity}
export CARGO_TERM_COLOR=${CARGO_TERM_COLOR:-never}
# The optional extensions (dotprod, fp16, ...) of the emulated CPU, for the runner.
export QEMU_CPU=max
# mozjpeg-sys (cc crate); .cargo/config.toml sets the same, repeated for cargo invocations
# that run from elsewhere.
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar

step() {
    local name=$1
    shift
    echo "==> [arm] $name: $*"
    local s
    s=$(date +%s)
    "$@"
    echo "<== [arm] $name: $(($(date +%s) - s))s"
}

# 1. Cross toolchain and qemu (Debian packages), installed once.
need_pkgs=()
for p in gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need_pkgs+=("$p")
done
if ((${#need_pkgs[@]})); then
    export DEBIAN_FRONTEND=noninteractive
    step apt-update apt-get update -qq
    step apt-install apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}"
else
    echo "==> [arm] apt: gcc-aarch64-linux-gnu, libc6-dev-arm64-cross, qemu-user already installed"
fi
command -v aarch64-linux-gnu-gcc >/dev/null
command -v qemu-aarch64 >/dev/null

# 2. Rust targets.
targets=(aarch64-unknown-linux-gnu aarch64-unknown-none thumbv7em-none-eabihf)
installed=$(rustup target list --installed)
missing=()
for t in "${targets[@]}"; do
    grep -qx "$t" <<<"$installed" || missing+=("$t")
done
if ((${#missing[@]})); then
    step rustup-targets rustup target add "${missing[@]}"
else
    echo "==> [arm] rustup: ${targets[*]} already installed"
fi

# 3. Bare metal: the no_std probe (own panic handler, no alloc) links the core for a 64-bit and
# a 32-bit target; its const assertions check the published arena size (> 4 GiB, in u64) there.
for t in aarch64-unknown-none thumbv7em-none-eabihf; do
    step "probe-$t" env CARGO_TARGET_DIR="$TGT/probe" \
        cargo build --release --manifest-path probe/Cargo.toml --target "$t"
done
step probe-host env CARGO_TARGET_DIR="$TGT/probe" cargo build --release --manifest-path probe/Cargo.toml

# 4. Tests on aarch64 under qemu. The kernel suites run every path the emulated CPU has (the
# scalar reference, NEON GEMM and attention) against the references; tests/arm_paths.rs fails
# if a NEON path is missing on aarch64. tests/kernels_lowp.rs runs the low-precision kernels
# (sdot, smmla, bfmmla, fmlal: detected at run time, no extra build) bit-exact against their
# definitions, and fails if QEMU_CPU=max does not offer all of them.
cross_test() {
    cargo test --release --target "$TRIPLE" "$@"
}
step core-tests-aarch64 cross_test -p ivggt-core
if [ "$ARM_TESTS" = all ]; then
    step workspace-tests-aarch64 cross_test --workspace
else
    step parity-tests-aarch64 cross_test -p ivggt-suite \
        --test model_parity --test kv_rolling_memory \
        --test kernels_gemm --test kernels_attention --test kernels_attention_bf16 --test kernels_misc --test kernels_lowp \
        --test dpt_convs_packed --test arm_paths --test kv_int8_kernels
fi
# The same core tests built with the dot-product instructions enabled at compile time
# (`+dotprod`, as for a Cortex-A55/A76 or newer), so the SDOT int8 path, where there is one, is
# what they run. A separate target dir: the flags differ for every crate.
step core-tests-aarch64-dotprod env CARGO_TARGET_DIR="$TGT/dotprod" \
    CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C target-feature=+dotprod" \
    cargo test --release --target "$TRIPLE" -p ivggt-core

# 5. The `ivggt` binary, cross-built in release as deployed, smoke-tested under qemu.
step ivggt-release-aarch64 cargo build --release --target "$TRIPLE" -p ivggt-cli --bin ivggt
BIN="$TGT/$TRIPLE/release/ivggt"
file "$BIN" 2>/dev/null || true
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
step ivggt-demo-qemu qemu-aarch64 -L "$SYSROOT" "$BIN" demo --output "$OUT/demo"
test -s "$OUT/demo/summary.json"
echo "==> [arm] demo wrote: $(cd "$OUT/demo" && ls | head -5 | tr '\n' ' ')"

echo "==> [arm] all ARM checks passed in $(($(date +%s) - T0))s"
