//! The state-dict unpickler on arbitrary bytes: it must never panic, and every tensor it
//! returns must lie inside its storage.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(sd) = ivggt_quant::pickle::read_state_dict(data) {
        for t in &sd.tensors {
            assert_eq!(t.shape.len(), t.stride.len());
            let n = t.numel();
            if n > 0 {
                let last = t.offset + t.shape.iter().zip(&t.stride).map(|(d, s)| (d - 1) * s).sum::<usize>();
                assert!(last < t.storage.numel);
            }
        }
    }
});
