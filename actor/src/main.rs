//! `actor` — run fuzzynav simulators for a learner, on this host (shared memory) or any
//! other (gRPC). See `actor --help` and the crate docs of `actor::cli`.

fn main() -> anyhow::Result<()> {
    actor::cli::main()
}
