//! The safetensors header parser on arbitrary bytes: it must never panic, every range it
//! accepts must lie inside the input, and whatever it accepts the reference parser accepts.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(h) = ivggt_quant::header::parse(data) {
        let data_len = data.len() - h.data_start;
        let mut covered = 0;
        for t in &h.tensors {
            assert!(t.start <= t.end && t.end <= data_len);
            assert_eq!(t.start, covered, "accepted a gap or an overlap");
            covered = t.end;
            let n: usize = t.shape.iter().product();
            assert_eq!(n * t.dtype.size(), t.end - t.start);
        }
        assert_eq!(covered, data_len);
        if let Err(e) = safetensors::SafeTensors::deserialize(data) {
            panic!("accepted a header the reference parser refuses: {e}");
        }
    }
});
