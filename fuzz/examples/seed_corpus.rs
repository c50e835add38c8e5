//! Writes every target's seeds into `fuzz/corpus/<target>/seed-<i>`, the corpus `cargo fuzz`
//! starts from (files already there are kept).

use std::path::Path;

fn main() -> std::io::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    for (target, _) in fuzzynav_fuzz::TARGETS {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir)?;
        for (i, seed) in fuzzynav_fuzz::seeds(target).iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{i}")), seed)?;
        }
        println!("{}", dir.display());
    }
    Ok(())
}
