#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| toch_fuzz::ply(data));
