#![no_main]
// odgpu's tuning loader on arbitrary bytes: an error is fine, a panic or a hang is a finding.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = odgpu::loaders::load("tuning", data);
});
