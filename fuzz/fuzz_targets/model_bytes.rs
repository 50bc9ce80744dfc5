//! The safetensors model reader (`Model::from_bytes`) and the model's birth prior on arbitrary
//! bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = fireflakes_nn::Model::from_bytes(data, std::path::Path::new("fuzz.safetensors")) {
        if let Ok(Some(p)) = fireflakes::neural::model_prior(&m) {
            assert!(p > 0.0 && p < 1.0);
        }
    }
});
