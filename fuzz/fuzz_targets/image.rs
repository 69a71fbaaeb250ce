#![no_main]
// odgpu's image loader (PNG, JPEG, their EXIF orientation) on arbitrary bytes: an error is fine,
// a panic, a hang or an allocation past the limits of io::image is a finding.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = odgpu::loaders::load("image", data);
});
