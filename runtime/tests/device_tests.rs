//! `--device` names: what parses, and the errors for what does not.

use pthink_runtime::device::{name, parse, Device};

#[test]
fn cpu_parses_and_reads_back() {
    let d = parse("cpu").unwrap();
    assert!(d.is_cpu());
    assert_eq!(name(&d), "cpu");
    assert_eq!(name(&Device::Cpu), "cpu");
}

#[test]
fn bad_names_say_what_is_wrong() {
    let msg = |s: &str| parse(s).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(
        msg("tpu").contains("unknown device kind `tpu`"),
        "{}",
        msg("tpu")
    );
    assert!(
        msg("cuda:x").contains("`x` is not a device number"),
        "{}",
        msg("cuda:x")
    );
    assert!(
        msg("cpu:1").contains("takes no device number"),
        "{}",
        msg("cpu:1")
    );
    assert!(msg("tpu").starts_with("device `tpu`"), "{}", msg("tpu"));
}

/// Without the `cuda` / `metal` features, naming a GPU is refused with how to get one.
#[cfg(not(feature = "cuda"))]
#[test]
fn cuda_needs_the_feature() {
    let e = parse("cuda:0").err().unwrap().to_string();
    assert!(e.contains("--features cuda"), "{e}");
}

#[cfg(not(feature = "metal"))]
#[test]
fn metal_needs_the_feature() {
    let e = parse("metal").err().unwrap().to_string();
    assert!(e.contains("--features metal"), "{e}");
}
