//! Every file of the fuzz corpora (`fuzz/corpus/<loader>/`, minimised by `cargo fuzz cmin`, and
//! the inputs that once crashed a loader) through the loader it was found for, on the stable
//! toolchain: a loader may refuse a file, never panic on one. A regression of a fixed finding
//! fails here, in CI, without a fuzzer.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use odgpu::loaders::{load, LOADERS};

#[test]
fn every_corpus_file_loads_or_is_refused_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let mut panics = Vec::new();
    for name in LOADERS {
        let dir = root.join(name);
        let files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e} (every loader has a corpus)", dir.display()))
            .map(|e| e.unwrap().path())
            .collect();
        assert!(!files.is_empty(), "{}: an empty corpus replays nothing", dir.display());
        for f in &files {
            let bytes = std::fs::read(f).unwrap();
            if catch_unwind(AssertUnwindSafe(|| load(name, &bytes))).is_err() {
                panics.push(f.display().to_string());
            }
        }
    }
    assert!(panics.is_empty(), "loaders panicked on:\n{}", panics.join("\n"));
}

/// The image corpus's bombs (sizes past `io::image`'s limits, from a header's claim alone or a
/// real decompression bomb, and files too small to hold the size they claim) are refused from
/// their headers, before their pixels are allocated.
#[test]
fn every_image_bomb_is_refused_from_its_header() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/image");
    let mut bombs = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let f = e.unwrap().path();
        if f.file_name().unwrap().to_string_lossy().starts_with("bomb_") {
            bombs += 1;
            let err = load("image", &std::fs::read(&f).unwrap()).expect_err(&f.display().to_string());
            let msg = format!("{err:#}");
            let too_large = msg.contains("image too large") && msg.contains("100 megapixels");
            let cannot_hold = msg.contains("truncated or a decompression bomb") && msg.contains("cannot hold");
            assert!(too_large || cannot_hold, "{}: {msg}", f.display());
        }
    }
    assert!(
        bombs >= 7,
        "{}: {bombs} bomb_* files (tools/make_fuzz_seeds.py writes five, the fuzzer found two)",
        dir.display()
    );
}

#[test]
fn the_seed_files_load() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    for name in LOADERS {
        let mut seeds = 0;
        for e in std::fs::read_dir(root.join(name)).unwrap() {
            let f = e.unwrap().path();
            if f.file_name().unwrap().to_string_lossy().starts_with("seed_") {
                seeds += 1;
                let bytes = std::fs::read(&f).unwrap();
                // safetensors seeds are partial checkpoints: refused by the model check, after
                // the header has parsed (the message names what is missing, not a bad header).
                match (name, load(name, &bytes)) {
                    (_, Ok(())) => {}
                    ("safetensors", Err(e)) if !format!("{e:#}").contains("not a valid safetensors") => {}
                    (_, Err(e)) => panic!("{}: {e:#}", f.display()),
                }
            }
        }
        assert!(seeds > 0, "{name}: no seed_* file (tools/make_fuzz_seeds.py writes them)");
    }
}
