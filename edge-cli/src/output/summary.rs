//! `summary.json`: what a run did and what it cost, rewritten atomically now and then and at
//! the end. Per-frame latencies are kept in a fixed log-scale histogram, so the median costs
//! no memory per frame.

use serde::Serialize;

/// Latency statistics in constant memory: exact min/max/mean, median from 1%-wide log bins.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    bins: Vec<u64>,
    n: u64,
    min: f64,
    max: f64,
    sum: f64,
}

const BIN_LO_MS: f64 = 1e-3;
const BIN_RATIO: f64 = 1.01;
const BINS: usize = 2400; // 1e-3 ms .. ~2e7 ms

impl Default for LatencyStats {
    fn default() -> Self {
        LatencyStats {
            bins: vec![0; BINS],
            n: 0,
            min: f64::INFINITY,
            max: 0.0,
            sum: 0.0,
        }
    }
}

impl LatencyStats {
    pub fn add(&mut self, ms: f64) {
        let b = if ms <= BIN_LO_MS {
            0
        } else {
            ((ms / BIN_LO_MS).ln() / BIN_RATIO.ln()) as usize
        };
        self.bins[b.min(BINS - 1)] += 1;
        self.n += 1;
        self.min = self.min.min(ms);
        self.max = self.max.max(ms);
        self.sum += ms;
    }
    pub fn count(&self) -> u64 {
        self.n
    }
    /// The median, to within 1% (the geometric centre of its bin, clamped to [min, max]).
    pub fn median(&self) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let half = self.n.div_ceil(2);
        let mut acc = 0;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += c;
            if acc >= half {
                let v = BIN_LO_MS * BIN_RATIO.powf(i as f64 + 0.5);
                return v.clamp(self.min, self.max);
            }
        }
        self.max
    }
    pub fn summary(&self) -> Latency {
        if self.n == 0 {
            return Latency {
                min_ms: 0.0,
                median_ms: 0.0,
                max_ms: 0.0,
                mean_ms: 0.0,
            };
        }
        Latency {
            min_ms: self.min,
            median_ms: self.median(),
            max_ms: self.max,
            mean_ms: self.sum / self.n as f64,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub min_ms: f64,
    /// Within 1% (log-scale histogram).
    pub median_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Arena {
    /// Bytes allocated for the aggregator's KV arena.
    pub kv_bytes: u64,
    /// Bytes allocated for the camera head's KV arena.
    pub camera_bytes: u64,
    /// Token capacity of the KV arena.
    pub kv_capacity_tokens: u64,
    /// Which bound sized it: "budget" (the token budget) or "stream_length" (the stream is known
    /// to be too short to fill the budget).
    pub bound: &'static str,
    /// KV bytes the budget alone would have needed.
    pub kv_bytes_for_budget: u64,
    pub workspace_bytes: u64,
    /// Tokens cached at the end, in all layers.
    pub kv_tokens: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub frames: u64,
    pub skipped_frames: u64,
    /// Frames a live source left out because the pipeline fell behind (`--realtime`).
    pub dropped_frames: u64,
    pub height: usize,
    pub width: usize,
    pub model: String,
    pub model_bytes: u64,
    pub total_budget: u64,
    /// `--kv-memory` when the budget was derived from it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kv_memory_limit: Option<u64>,
    pub camera_budget: u64,
    pub kv_dtype: &'static str,
    /// The dense layers' arithmetic (`--compute`, resolved): f32, bf16 or int8.
    pub compute: &'static str,
    /// The kernels that ran each operation.
    pub kernels: crate::compute::Kernels,
    pub threads: usize,
    pub latency: Latency,
    pub arena: Arena,
    pub peak_rss_bytes: Option<u64>,
    /// What the stream was planned to hold resident (`ivggt info` prints the same parts).
    pub memory_forecast: crate::memory::Forecast,
    /// Whether `--prefault` touched the arenas and workspace before frame 1.
    pub prefaulted: bool,
    /// Per-layer token budgets of the last frame.
    pub final_layer_budgets: Vec<u64>,
    /// Per-layer KV cache lengths after the last frame.
    pub final_cache_len: Vec<usize>,
    /// Frames where a layer budget fell below the anchor and was raised (upstream fails there).
    pub budget_tightened: u64,
    pub cloud_points: usize,
    pub cloud_voxel_size: f32,
    /// Per-stage times, with `--profile`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stages: Option<crate::profile::StageReport>,
}

/// Peak resident set size (`VmHWM` of /proc/self/status), where the system reports it.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = l.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    #[test]
    fn median_within_one_percent() {
        let mut s = super::LatencyStats::default();
        for v in [5.0, 1.0, 100.0, 7.0, 6.0] {
            s.add(v);
        }
        let m = s.median();
        assert!((m - 6.0).abs() < 0.06, "{m}");
        let l = s.summary();
        assert_eq!((l.min_ms, l.max_ms), (1.0, 100.0));
        assert!(super::peak_rss_bytes().unwrap_or(1) > 0);
    }
}
