//! Helpers for tests that need a GPU (used by `tests/*.rs`; not for production code).
//!
//! [`context_or_skip`] gives a [`GpuContext`] with the adapter's full limits. Without an
//! adapter the test prints `skipping <test>: <reason>` and returns early, unless the env var
//! [`REQUIRE_GPU_ENV`] is `1` (CI on lavapipe), in which case it panics with the reason.

use super::context::{GpuContext, GpuOptions};
use std::sync::Once;

/// Env var that turns a missing adapter into a test failure.
pub const REQUIRE_GPU_ENV: &str = "DENSA_REQUIRE_GPU";

static PRINT_ADAPTER: Once = Once::new();

/// True when [`REQUIRE_GPU_ENV`] is `1`.
pub fn gpu_required() -> bool {
    std::env::var(REQUIRE_GPU_ENV).is_ok_and(|v| v.trim() == "1")
}

/// A context with default options (full adapter limits), or None after printing why.
///
/// # Panics
/// When no context can be created and [`REQUIRE_GPU_ENV`] is `1`: in tests, a required GPU
/// that is missing is a failure.
pub fn context_or_skip(test_name: &str) -> Option<GpuContext> {
    context_with_options_or_skip(test_name, &GpuOptions::default())
}

/// Like [`context_or_skip`] with explicit options (e.g. downlevel limits).
///
/// # Panics
/// As [`context_or_skip`].
pub fn context_with_options_or_skip(test_name: &str, options: &GpuOptions) -> Option<GpuContext> {
    match GpuContext::new(options) {
        Ok(ctx) => {
            PRINT_ADAPTER.call_once(|| {
                eprintln!("densa GPU tests run on: {}", ctx.report().short());
            });
            Some(ctx)
        }
        Err(e) if gpu_required() => {
            panic!("{test_name}: {REQUIRE_GPU_ENV}=1 but no GPU context: {e}")
        }
        Err(e) => {
            eprintln!("skipping {test_name}: {e}");
            None
        }
    }
}
