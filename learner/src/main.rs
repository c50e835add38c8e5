//! `learner` — train a navigation policy with PPO, evaluate it, serve it ([`learner::cli`]).

fn main() -> anyhow::Result<()> {
    learner::cli::main()
}
