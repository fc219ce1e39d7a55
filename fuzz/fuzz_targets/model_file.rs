//! `ModelFile::open` on arbitrary file contents (safetensors or torch zip, by content): zip
//! parsing, storage lookup and every view must fail cleanly or give in-bounds tensors.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::PathBuf;

fn scratch() -> PathBuf {
    let dir = if std::path::Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
    dir.join(format!("ivggt-fuzz-model-{}", std::process::id()))
}

fuzz_target!(|data: &[u8]| {
    let p = scratch();
    if std::fs::write(&p, data).is_err() {
        return;
    }
    if let Ok(m) = ivggt_quant::ModelFile::open(&p) {
        for t in m.tensors() {
            let n: usize = t.shape.iter().product();
            assert_eq!(t.bytes.len(), n * t.dtype.size(), "{}", t.name);
            // Touch every byte: an out-of-bounds view would fault under ASan.
            std::hint::black_box(t.bytes.iter().fold(0u8, |a, &b| a ^ b));
        }
    }
});
