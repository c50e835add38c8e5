//! The `learner` command line, linked into this package so that its tests start it as a
//! process (`CARGO_BIN_EXE_fuzzynav-learner`): the same code as `learner/src/main.rs`.

fn main() -> anyhow::Result<()> {
    learner::cli::main()
}
