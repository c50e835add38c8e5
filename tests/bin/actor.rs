//! The `actor` command line, linked into this package so that its tests can put it in an
//! image (`CARGO_BIN_EXE_fuzzynav-actor`): the same code as `actor/src/main.rs`.

fn main() -> anyhow::Result<()> {
    actor::cli::main()
}
