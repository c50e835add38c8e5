//! The fuzz targets on stable, in the suite: every file of the committed corpus
//! (`fuzz/corpus/<target>/`, seeds and what coverage-guided runs kept) and a seeded run of
//! mutations of it — bit flips, truncations, insertions, repeated slices, boundary bytes and
//! splices of two inputs — through every target. A panic anywhere fails the test with the
//! target and the input's number; re-run that input under `cargo fuzz` to minimise it.

use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// Mutations per corpus input and target.
const MUTATIONS: usize = 2_000;

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(target);
    let mut inputs = fuzzynav_fuzz::seeds(target);
    if let Ok(entries) = std::fs::read_dir(&dir) {
        let mut files: Vec<_> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        files.sort();
        inputs.extend(files.iter().filter_map(|f| std::fs::read(f).ok()));
    }
    inputs
}

fn mutate(input: &[u8], other: &[u8], rng: &mut Pcg64Mcg) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let at = |rng: &mut Pcg64Mcg, len: usize| rng.random_range(0..=len);
        match rng.random_range(0..6) {
            0 if !out.is_empty() => {
                let i = rng.random_range(0..out.len());
                out[i] ^= 1 << rng.random_range(0..8);
            }
            1 => out.truncate(at(rng, out.len())),
            2 => {
                let i = at(rng, out.len());
                let bytes: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                out.splice(i..i, bytes);
            }
            3 if !out.is_empty() => {
                let (a, b) = (at(rng, out.len()), at(rng, out.len()));
                let slice = out[a.min(b)..a.max(b)].to_vec();
                let i = at(rng, out.len());
                out.splice(i..i, slice.iter().copied().cycle().take(slice.len() * 3));
            }
            4 if !out.is_empty() => {
                let i = rng.random_range(0..out.len());
                out[i] = [0x00, 0x7F, 0x80, 0xFF][rng.random_range(0..4)];
            }
            _ => {
                let cut = at(rng, out.len());
                out.truncate(cut);
                out.extend_from_slice(&other[at(rng, other.len())..]);
            }
        }
    }
    out
}

#[test]
fn every_target_survives_its_corpus_and_mutations_of_it() {
    for (target, run) in fuzzynav_fuzz::TARGETS {
        let inputs = corpus(target);
        assert!(!inputs.is_empty(), "{target}: no corpus");
        let mut rng = Pcg64Mcg::seed_from_u64(0xF022);
        for (i, input) in inputs.iter().enumerate() {
            run(input);
            for m in 0..MUTATIONS {
                let other = &inputs[rng.random_range(0..inputs.len())];
                let mutated = mutate(input, other, &mut rng);
                let outcome = std::panic::catch_unwind(|| run(&mutated));
                assert!(
                    outcome.is_ok(),
                    "{target}: mutation {m} of input {i} panicked ({} bytes)",
                    mutated.len()
                );
            }
        }
    }
}
