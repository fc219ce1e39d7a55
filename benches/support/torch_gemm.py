"""torch's rate on the ViT-L GEMM shapes, for comparison with `benches/gemm.rs` and `benches/gemm_lowp.rs`.

Runs `a @ w.T` in f32 (MKL's sgemm) and in bf16 (oneDNN: AMX tiles where the CPU has them), and `torch._int_mm` (int8 x int8 -> int32) on
M = 1041 tokens, 1 and 2 threads; prints GFLOP/s (GOPS) per call and per core, by thread CPU
time (1 thread) / process CPU time / threads (2), median of repeats, so that a shared machine
does not count others' time. Usage: /tmp/venv/bin/python benches/support/torch_gemm.py
"""
import statistics
import sys
import time

import torch

M = 1041
SHAPES = [(1024, 3072), (1024, 1024), (1024, 4096), (4096, 1024)]  # (K, N): qkv, proj, fc1, fc2


def clock(threads):
    return time.thread_time() if threads == 1 else time.process_time() / threads


def measure(fn, threads, reps=15, inner=3):
    for _ in range(3):
        fn()
    times = []
    for _ in range(reps):
        t0 = clock(threads)
        for _ in range(inner):
            fn()
        times.append((clock(threads) - t0) / inner)
    return statistics.median(times)


def main():
    torch.manual_seed(0)
    threads_list = [int(t) for t in sys.argv[1:]] or [1, 2]
    for threads in threads_list:
        torch.set_num_threads(threads)
        for k, n in SHAPES:
            flop = 2 * M * n * k
            a, w = torch.randn(M, k), torch.randn(n, k)
            t = measure(lambda: a @ w.T, threads)
            print(f"torch f32  t{threads} {M}x{k}x{n}: {flop / t / 1e9:7.0f} GFLOP/s"
                  f" ({flop / t / 1e9 / threads:6.0f} per core)", flush=True)
            a = torch.randn(M, k).bfloat16()
            w = torch.randn(n, k).bfloat16()
            t = measure(lambda: a @ w.T, threads)
            print(f"torch bf16 t{threads} {M}x{k}x{n}: {flop / t / 1e9:7.0f} GFLOP/s"
                  f" ({flop / t / 1e9 / threads:6.0f} per core)", flush=True)
            # _int_mm wants M > 16 and K, N multiples of 8: all hold.
            qa = torch.randint(-127, 128, (M, k), dtype=torch.int8)
            qw = torch.randint(-127, 128, (k, n), dtype=torch.int8)
            t = measure(lambda: torch._int_mm(qa, qw), threads)
            print(f"torch int8 t{threads} {M}x{k}x{n}: {flop / t / 1e9:7.0f} GOPS"
                  f"    ({flop / t / 1e9 / threads:6.0f} per core)", flush=True)


if __name__ == "__main__":
    main()
