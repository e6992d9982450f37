#![no_main]

use std::path::Path;
use std::sync::OnceLock;

#[path = "../checks.rs"]
mod checks;

static HARNESS: OnceLock<checks::AbiHarness> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let h = HARNESS.get_or_init(|| {
        checks::AbiHarness::new(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny"))
    });
    let _ = checks::c_abi_infer(h, data);
});
