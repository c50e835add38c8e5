//! The README's two commands share one build of burn: every crate that `cargo run -p
//! learner` (command 1) compiles for the target has the features that `cargo test
//! --workspace` (command 2) gives it. A crate whose features differ is compiled twice, and
//! with it every crate above it — burn among them, ≈ 10 minutes on two cores.

use std::collections::BTreeSet;
use std::process::Command;

/// `cargo tree` lines "name version features" for the target's normal dependencies of the
/// selected packages, workspace members left out.
fn resolved(args: &[&str]) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let workspace = std::fs::canonicalize(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).unwrap();
    // Workspace members print their path.
    let member = format!(" ({}", workspace.display());
    let out = Command::new(cargo)
        .current_dir(workspace)
        .args(["tree", "--offline", "--locked", "--prefix", "none"])
        .args(["--format", "{p} {f}"])
        .args(args)
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter(|l| !l.contains(" feature \"") && !l.contains(&member))
        .map(|l| l.trim_end_matches(" (*)").trim().to_string())
        .filter(|l| !l.is_empty())
        .collect()
}

#[test]
fn command_1_compiles_burns_dependencies_with_command_2s_features() {
    let command_1 = resolved(&["-p", "learner", "-e", "normal,features"]);
    let command_2 = resolved(&["--workspace", "-e", "normal,dev,features"]);
    assert!(
        command_1.iter().any(|l| l.starts_with("burn-flex ")),
        "the tree has burn: {command_1:?}"
    );
    let differ: Vec<&String> = command_1.difference(&command_2).collect();
    assert!(
        differ.is_empty(),
        "resolved differently for `cargo run -p learner` than for `cargo test --workspace` \
         (pin the test build's features in learner/Cargo.toml): {differ:#?}"
    );
}
