#![no_main]
// odgpu's metrics loader on arbitrary bytes: an error is fine, a panic or a hang is a finding.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = odgpu::loaders::load("metrics", data);
});
