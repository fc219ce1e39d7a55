//! The cache update split over tasks by head (`update_layer_par`: appends and evictions) leaves
//! every stored key, value and int8 scale, the cache length and the score bit-identical to the
//! one-task update, on 2, 3 and 4 tasks (head counts that do not divide evenly), in f32, f16 and
//! int8 arenas, and with scratch for fewer tasks than the executor offers.

use ivggt_core::kernels::attention::{KvBlocks, KvData};
use ivggt_core::kv::arena::{arena_bytes, pool_pages, KvArena, PAGE_TOKENS};
use ivggt_core::kv::evict::{evict_scratch_len, evict_scratch_len_par, update_layer, update_layer_par, NewTokens, Update};
use ivggt_core::kv::KvDtype;
use ivggt_core::Parallel;
use ivggt_suite::threads::OsThreads;

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Every stored element of `layer` (keys, values, int8 scales) as bits, in token order.
fn contents(arena: &KvArena<'_>, layer: usize) -> Vec<u32> {
    let mut out = Vec::new();
    arena.blocks(layer).for_each_block(&mut |b| {
        for data in [&b.k, &b.v] {
            match data {
                KvData::F32(s) => out.extend(s.iter().map(|v| v.to_bits())),
                KvData::F16(s) => out.extend(s.iter().map(|v| v.to_bits() as u32)),
                KvData::I8 { q, scale } => {
                    out.extend(q.iter().map(|v| *v as u8 as u32));
                    out.extend(scale.iter().map(|v| v.to_bits()));
                }
            }
        }
        out.push(b.len as u32);
    });
    out
}

/// Runs 10 frames through layer 1 of an arena with `par`, `scratch_tasks` tasks' scratch;
/// returns each frame's update and the layer's contents after it.
fn stream(par: &dyn Parallel, dtype: KvDtype, scratch_tasks: usize) -> Vec<(Option<u32>, bool, usize, Vec<u32>)> {
    // 5 heads: uneven over 2, 3 and 4 tasks. 300-token frames are large enough to split appends.
    let (heads, d, frame) = (5, 16, 300);
    let cap = 2000u64;
    let mut region = vec![0u8; arena_bytes(2, heads, d, cap, dtype) as usize];
    let mut arena = KvArena::new(&mut region, 2, heads, d, cap, dtype).unwrap();
    let max_len = pool_pages(2, cap) as usize * PAGE_TOKENS;
    let mut scratch = vec![0f32; evict_scratch_len_par(max_len, frame, d, scratch_tasks)];
    let stride = 3 * heads * d;
    let mut rng = Lcg(11);
    let mut out = Vec::new();
    for f in 0..10 {
        // Appends (frames 0-2), then evictions to budgets that shrink and grow across pages.
        let budget = [1200, 1200, 1200, 700, 800, 640, 900, 850, 1100, 1500][f];
        let data: Vec<f32> = (0..frame * stride).map(|_| rng.next()).collect();
        let new = NewTokens { data: &data, n: frame, stride, k_off: heads * d, v_off: 2 * heads * d };
        let Update { score, tightened } = update_layer_par(par, &mut arena, 1, frame, &new, budget, &mut scratch).unwrap();
        out.push((score.map(f32::to_bits), tightened, arena.len(1), contents(&arena, 1)));
    }
    assert_eq!(arena.len(0), 0, "another layer was touched");
    out
}

#[test]
fn split_updates_are_bit_identical_to_one_task() {
    for dtype in [KvDtype::F32, KvDtype::F16, KvDtype::I8] {
        let base = stream(&ivggt_core::Sequential, dtype, 1);
        assert!(base.iter().filter(|u| u.0.is_some()).count() >= 6, "{dtype:?}: too few evictions to test");
        for threads in [2, 3, 4] {
            let got = stream(&OsThreads(threads), dtype, threads);
            for (f, (a, b)) in base.iter().zip(&got).enumerate() {
                assert_eq!(a, b, "{dtype:?}, {threads} tasks: frame {f} differs from one task");
            }
        }
        // Scratch for 2 tasks under a 4-thread executor: 2 tasks run, same result.
        assert_eq!(stream(&OsThreads(4), dtype, 2), base, "{dtype:?}: short scratch");
    }
}

#[test]
fn scratch_below_one_task_is_refused() {
    let (heads, d, frame) = (2, 8, 40);
    let cap = 400u64;
    let mut region = vec![0u8; arena_bytes(1, heads, d, cap, KvDtype::F32) as usize];
    let mut arena = KvArena::new(&mut region, 1, heads, d, cap, KvDtype::F32).unwrap();
    let data = vec![0.5f32; frame * 3 * heads * d];
    let new = NewTokens { data: &data, n: frame, stride: 3 * heads * d, k_off: heads * d, v_off: 2 * heads * d };
    let mut scratch = vec![0f32; evict_scratch_len(frame, frame, d) - 1];
    update_layer(&mut arena, 0, frame, &new, 60, &mut scratch).unwrap();
    let err = update_layer_par(&OsThreads(2), &mut arena, 0, frame, &new, 60, &mut scratch).unwrap_err();
    assert_eq!(err.to_string(), format!("eviction scratch too small: needs {}, got {}", evict_scratch_len(frame, frame, d), scratch.len()));
}
