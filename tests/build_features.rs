//! The README's two commands share one build: the test build must resolve the same features
//! for every crate as the binary's, or `cargo test --release` after the main job compiles
//! Burn's tree a second time (a dev-dependency that turns on a feature of a shared crate is
//! enough, as `tempfile` once did). Compares `cargo tree` with and without the
//! dev-dependencies: the same crates, each with the same features.

use std::collections::BTreeSet;
use std::process::Command;

fn tree(extra: &[&str]) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    // Offline first (everything the build needed is cached); where the cache lacks a
    // manifest `cargo tree` reads (an optional dependency's), the same with the registry.
    let run = |offline: bool| {
        Command::new(&cargo)
            .args(["tree", "--locked", "--manifest-path", manifest])
            .args(if offline { &["--offline"][..] } else { &[][..] })
            .args(["--prefix", "none", "-f", "{p} {f}"])
            .args(extra)
            .output()
            .expect("cargo tree runs")
    };
    let out = match run(true) {
        out if out.status.success() => out,
        _ => run(false),
    };
    assert!(out.status.success(), "cargo tree failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        // `(*)` marks a crate printed before; the root differs only by its dev-dependencies.
        .map(|l| l.trim_end_matches(" (*)").to_string())
        .filter(|l| !l.is_empty() && !l.starts_with("[dev-dependencies]"))
        .collect()
}

#[test]
fn dev_dependencies_change_no_feature_of_the_binarys_crates() {
    let binary = tree(&["-e", "no-dev"]);
    let tests = tree(&[]);
    let only_tests: Vec<_> = tests.difference(&binary).collect();
    let only_binary: Vec<_> = binary.difference(&tests).collect();
    // The dev-dependencies themselves may appear only in the test tree, but only if they add
    // no features to a crate the binary also builds.
    let names = |v: &BTreeSet<String>| -> BTreeSet<String> {
        v.iter().map(|l| l.split(' ').take(2).collect::<Vec<_>>().join(" ")).collect()
    };
    let binary_crates = names(&binary);
    let changed: Vec<_> = only_tests
        .iter()
        .filter(|l| binary_crates.contains(&l.split(' ').take(2).collect::<Vec<_>>().join(" ")))
        .collect();
    assert!(
        changed.is_empty() && only_binary.is_empty(),
        "the test build resolves other features than the binary's, so `cargo test --release` \
         would rebuild these crates after the main job; make the dev-dependency match the \
         binary's features or drop it.\nfeatures only in the test build: {changed:?}\n\
         only in the binary's build: {only_binary:?}"
    );
}
