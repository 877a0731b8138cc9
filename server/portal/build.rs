// `static/` and `docs/` are embedded with `include_dir!`, which does not tell cargo about the files it
// reads: without this, an edited stylesheet or script is served stale until something else
// in the crate changes.
fn main() {
    println!("cargo:rerun-if-changed=../../static");
    println!("cargo:rerun-if-changed=../../docs");
}
