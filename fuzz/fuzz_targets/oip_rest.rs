#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| unidwm::server::fuzzing::oip_rest(data));
