//! wgpu's log on stderr, through env_logger (filtered by `RUST_LOG`; wgpu's and naga's warnings
//! and errors when it is unset), and the Vulkan validation layer's errors turned into odgpu
//! errors. wgpu hands the layer's messages to the `log` crate; with no logger they were dropped
//! unread. Here every error the layer reports (`VALIDATION [...]` from `wgpu_hal`, a misuse of
//! the API or, with synchronization validation, a hazard) is kept, and the next `Gpu::sync`
//! returns the first one as its error: a test that syncs fails, and so does a command.
//!
//! The layer runs where it is installed (Debian's `vulkan-validationlayers`) and asked for:
//! always in builds with debug assertions (`cargo test`), and in a release binary with
//! `WGPU_VALIDATION=1`.

use std::sync::{Mutex, Once};

use log::{Level, LevelFilter, Log, Metadata, Record};

/// What `RUST_LOG` unset means: wgpu's and naga's warnings and errors, and odgpu's own.
const DEFAULT_FILTER: &str = "warn";

static INIT: Once = Once::new();
static FIRST_VALIDATION_ERROR: Mutex<Option<String>> = Mutex::new(None);

struct Logger {
    inner: env_logger::Logger,
}

/// Whether a record is an error the Vulkan validation layer reported (wgpu_hal's debug-utils
/// callback writes the message type first: VALIDATION, PERFORMANCE or GENERAL).
fn is_validation_error(record: &Record) -> bool {
    record.level() == Level::Error
        && record.target().starts_with("wgpu_hal")
        && record.args().to_string().starts_with("VALIDATION")
}

impl Log for Logger {
    fn enabled(&self, metadata: &Metadata) -> bool {
        self.inner.enabled(metadata) || (metadata.level() == Level::Error && metadata.target().starts_with("wgpu_hal"))
    }

    fn log(&self, record: &Record) {
        if is_validation_error(record) {
            if let Ok(mut first) = FIRST_VALIDATION_ERROR.lock() {
                first.get_or_insert_with(|| record.args().to_string());
            }
        }
        if self.inner.matches(record) {
            self.inner.log(record);
        }
    }

    fn flush(&self) {
        self.inner.flush();
    }
}

fn install(for_tests: bool) {
    INIT.call_once(|| {
        let mut b = env_logger::Builder::new();
        b.parse_filters(DEFAULT_FILTER);
        if let Ok(filters) = std::env::var("RUST_LOG") {
            b.parse_filters(&filters);
        }
        // Through print!, which the test harness captures and shows with a failing test.
        b.is_test(for_tests);
        let inner = b.build();
        let max = inner.filter().max(LevelFilter::Error);
        if log::set_boxed_logger(Box::new(Logger { inner })).is_ok() {
            log::set_max_level(max);
        }
    });
}

/// Installs the logger (once per process; later calls do nothing). Call it before the first
/// Vulkan instance: wgpu asks the validation layer only for the severities the log passes.
pub fn init() {
    install(false);
}

/// The same for test binaries: the log goes through the test harness's capture.
pub fn init_for_tests() {
    install(true);
}

/// The first validation-layer error since the last call, if any.
pub fn take_validation_error() -> Option<String> {
    FIRST_VALIDATION_ERROR.lock().ok().and_then(|mut first| first.take())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_layer_s_errors_count_as_validation_errors() {
        init_for_tests();
        log::error!(target: "wgpu_hal::vulkan::instance", "VALIDATION [VUID-x (0x1)]\n\tsomething is wrong");
        log::warn!(target: "wgpu_hal::vulkan::instance", "VALIDATION [a warning]");
        log::error!(target: "wgpu_hal::vulkan::instance", "GENERAL [not a validation message]");
        log::error!(target: "odgpu", "VALIDATION of something else");
        let first = take_validation_error().expect("the layer's error");
        assert!(first.contains("something is wrong"), "{first}");
        assert_eq!(take_validation_error(), None, "taken once");
    }
}
