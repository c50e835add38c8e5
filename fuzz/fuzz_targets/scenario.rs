#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| fuzzynav_fuzz::scenario(data));
