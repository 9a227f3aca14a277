//! Writes the targets' seeds (`fuzz/seeds/TARGET/NAME`): real messages of a standing car,
//! from `driftless::server::fuzz::seeds`.

fn main() -> std::io::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds");
    for (target, name, bytes) in driftless::server::fuzz::seeds() {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(&name), bytes)?;
        println!("{target}/{name}");
    }
    Ok(())
}
