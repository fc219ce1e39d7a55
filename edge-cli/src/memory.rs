//! Memory a stream needs, planned before frame 1: the forecast `ivggt info` prints and `ivggt
//! run` records in summary.json (weights, arenas, workspace, output buffers, the program
//! itself), allocation of the big buffers without touching their pages, and `--prefault` /
//! `--lock-memory`, which make a box without the memory fail at start rather than hours later.

use crate::error::{Error, Result};
use serde::Serialize;
use std::sync::OnceLock;

/// Bytes a stream will hold resident, by part.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
pub struct Forecast {
    /// The model's weight tensors (memory-mapped from the file: resident once frame 1 has read
    /// them all).
    pub weights: u64,
    /// The transformer's weights packed at load for bf16 or int8 compute (0 for f32).
    pub packed_weights: u64,
    pub kv_arena: u64,
    pub camera_arena: u64,
    pub workspace: u64,
    /// Per-frame maps, the decoded frame, and the point cloud's fixed voxel grid.
    pub outputs: u64,
    /// The program itself before any of the above: code, libraries, heap (this process's
    /// resident size when it started the plan, measured).
    pub program: u64,
    pub total: u64,
}

impl Forecast {
    pub fn new(weights: u64, kv_arena: u64, camera_arena: u64, workspace: u64, outputs: u64, program: u64) -> Self {
        let total = [weights, kv_arena, camera_arena, workspace, outputs, program].iter().fold(0u64, |a, b| a.saturating_add(*b));
        Forecast { weights, packed_weights: 0, kv_arena, camera_arena, workspace, outputs, program, total }
    }

    /// The same with `bytes` of packed weights, packed from `released` bytes of the mapped
    /// weights, whose pages `run` releases after packing (`ModelFile::release_mapped_pages`).
    /// The total is the larger of the steady state (packed copy, the rest of the file) and the
    /// moment of packing (the whole file and the packed copy, before the release).
    pub fn with_packed_weights(self, bytes: u64, released: u64) -> Self {
        let released = released.min(self.weights);
        let steady = (self.total - released).saturating_add(bytes);
        let packing = self.weights.saturating_add(bytes).saturating_add(self.program);
        Forecast { weights: self.weights - released, packed_weights: bytes, total: steady.max(packing), ..self }
    }

    /// The lines `ivggt info` prints.
    pub fn lines(&self) -> String {
        let rows = [
            ("weights (mapped)", self.weights),
            // (without the repacked layers, whose mapped pages are released after packing)
            ("packed weights", self.packed_weights),
            ("KV arena", self.kv_arena),
            ("camera arena", self.camera_arena),
            ("workspace", self.workspace),
            ("output buffers", self.outputs),
            ("program (now)", self.program),
            ("total", self.total),
        ];
        let mut s = String::from("memory forecast (resident once frame 1 has run; all of it at start with --prefault):\n");
        for (name, b) in rows {
            s.push_str(&format!("  {name:<17}{b:>14} bytes ({:.2} GiB)\n", b as f64 / (1u64 << 30) as f64));
        }
        s
    }
}

/// Bytes of the buffers `run` allocates per stream besides the workspace and arenas: depth,
/// depth confidence, points, point confidence, a confidence scratch and the CHW frame (f32), the
/// RGB frame (u8), and the cloud's voxel grid.
pub fn output_bytes(h: usize, w: usize, cloud_points: usize) -> u64 {
    let n = (h as u64) * (w as u64);
    10 * 4 * n + 3 * n + crate::output::cloud::VoxelCloud::bytes_for(cloud_points) as u64
}

/// This process's resident bytes when first asked (`VmRSS`; 0 where there is no /proc): what
/// the program costs before a stream's buffers. Asked first thing by `run` and `info`.
pub fn program_bytes() -> u64 {
    static AT_START: OnceLock<u64> = OnceLock::new();
    *AT_START.get_or_init(|| status_kb("VmRSS:").unwrap_or(0) * 1024)
}

/// A `kB` field of /proc/self/status.
fn status_kb(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find(|l| l.starts_with(field))?.split_whitespace().nth(1)?.parse().ok()
}

/// `n` zeroed values whose pages are not touched yet (fresh anonymous memory reads as zero, so
/// nothing is resident until used, unless `--prefault` touches it). A clear error, not an
/// abort, when the allocator refuses.
pub fn zeroed<T: bytemuck::Zeroable>(n: usize, what: &str) -> Result<Vec<T>> {
    let size = std::mem::size_of::<T>();
    let too_big = || Error::new(format!("cannot allocate {} bytes for the {what}", (n as u128) * size as u128));
    let layout = std::alloc::Layout::array::<T>(n).map_err(|_| too_big())?;
    if layout.size() == 0 {
        return Ok(Vec::new());
    }
    // SAFETY: the layout has a non-zero size; all-zero bytes are a valid T (Zeroable); the
    // pointer comes from the global allocator with exactly this layout, which is what
    // `Vec::from_raw_parts` needs for capacity n.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout) as *mut T;
        if p.is_null() {
            return Err(too_big());
        }
        Ok(Vec::from_raw_parts(p, n, n))
    }
}

/// What the box can still give this process: `MemAvailable` of /proc/meminfo, or the cgroup's
/// `memory.max − memory.current` (a container's limit) if smaller. `None` without /proc.
pub fn available() -> Option<(u64, String)> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let avail = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024;
    let mut best = (avail, format!("MemAvailable in /proc/meminfo is {avail} bytes"));
    let read = |p: &str| std::fs::read_to_string(p).ok().and_then(|s| s.trim().parse::<u64>().ok());
    if let (Some(max), Some(cur)) = (read("/sys/fs/cgroup/memory.max"), read("/sys/fs/cgroup/memory.current")) {
        let left = max.saturating_sub(cur);
        if left < best.0 {
            best = (left, format!("the cgroup allows {max} bytes (/sys/fs/cgroup/memory.max) and holds {cur}"));
        }
    }
    Some(best)
}

/// Fails, before anything is allocated, when the forecast exceeds what the box has left.
pub fn check_fits(f: &Forecast) -> Result<()> {
    let resident = status_kb("VmRSS:").unwrap_or(0) * 1024;
    let more = f.total.saturating_sub(resident);
    match available() {
        Some((avail, why)) if more > avail => Err(Error::new(format!(
            "--prefault: this stream needs {} bytes ({:.2} GiB) in all, {more} more than this process holds, but {why}; \
             lower --budget (or use --kv-memory, --kv int8, an int8 model)",
            f.total,
            f.total as f64 / (1u64 << 30) as f64
        ))),
        _ => Ok(()),
    }
}

fn page_size() -> usize {
    // SAFETY: sysconf has no preconditions.
    let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if p > 0 {
        p as usize
    } else {
        4096
    }
}

/// Writes one zero byte into every page of `buf` (already zero: the contents do not change), so
/// the kernel backs all of it now.
pub fn prefault(buf: &mut [u8]) {
    let step = page_size();
    let mut i = 0;
    while i < buf.len() {
        // SAFETY: i < buf.len(); volatile so the store of an unchanged zero is not elided.
        unsafe { std::ptr::write_volatile(buf.as_mut_ptr().add(i), 0) };
        i += step;
    }
}

/// [`prefault`] split over `par`'s threads, each a contiguous share of whole pages (the core's
/// row split, a page a row); the last partial page on this thread.
pub fn prefault_on(par: &dyn ivggt_core::Parallel, buf: &mut [u8]) {
    let page = page_size();
    ivggt_core::parallel::for_row_chunks(par, buf, page, &|_, pages| prefault(pages));
    let whole = buf.len() / page * page;
    prefault(&mut buf[whole..]);
}

/// Locks `buf` into RAM (`mlock`: never swapped out; faults it in). `what` names it in errors.
pub fn lock(buf: &[u8], what: &str) -> Result<()> {
    if buf.is_empty() {
        return Ok(());
    }
    // SAFETY: the range is one live allocation.
    let r = unsafe { libc::mlock(buf.as_ptr() as *const libc::c_void, buf.len()) };
    if r != 0 {
        let e = std::io::Error::last_os_error();
        return Err(Error::new(format!(
            "--lock-memory: cannot lock the {what} ({} bytes) in RAM: {e} (the limit is `ulimit -l`, RLIMIT_MEMLOCK; raise it or run without --lock-memory)",
            buf.len()
        )));
    }
    Ok(())
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    /// `prefault_on` backs every page of the buffer (checked page by page with `mincore`,
    /// before anything reads it) and leaves the zeros, for sizes from none to a ragged 64 MB
    /// (above glibc's largest mmap threshold, so its pages start out unbacked) over two threads.
    #[test]
    fn prefault_on_backs_every_page_and_keeps_the_zeros() {
        let par = crate::exec::executor(2).unwrap();
        let page = super::page_size();
        for len in [0usize, 1, page + 1, (64 << 20) + 5] {
            let mut buf: Vec<u8> = super::zeroed(len, "test buffer").unwrap();
            super::prefault_on(&*par, &mut buf);
            if len > 0 {
                let start = buf.as_ptr() as usize / page * page;
                let pages = (buf.as_ptr() as usize + len - start).div_ceil(page);
                let mut resident = vec![0u8; pages];
                // SAFETY: [start, start + pages·page) covers the live buffer, page-aligned;
                // `resident` has one byte per page.
                let r = unsafe { libc::mincore(start as *mut libc::c_void, pages * page, resident.as_mut_ptr().cast()) };
                assert_eq!(r, 0, "mincore: {}", std::io::Error::last_os_error());
                let missing = resident.iter().filter(|&&b| b & 1 == 0).count();
                assert_eq!(missing, 0, "{len} bytes: {missing} of {pages} pages not resident");
            }
            assert!(buf.iter().all(|&b| b == 0), "{len} bytes: contents changed");
        }
    }
}
