//! Fuzz target: the cam parser must return Ok or Err on any input, never panic.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| vismvsnet_fuzz::cam(data));
