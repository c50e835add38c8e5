//! `actor` — run fuzzynav simulators for a learner, on this host (shared memory) or any
//! other (gRPC). See `actor --help` and the crate docs of `actor::cli`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::Parser;

/// fuzzynav's actor: simulators and batched inference feeding a learner.
#[derive(Parser)]
#[command(name = "actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: actor::cli::ActorArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    actor::cli::init_logging();
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    actor::cli::run(cli.args, stop)
}
