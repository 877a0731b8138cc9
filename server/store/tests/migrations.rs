//! Committed migrations never change: a database that already ran one would refuse the edited
//! file (sqlx keeps its checksum), so every change to the schema is a new migration. The
//! SHA-256 of every migration is listed in `migrations/CHECKSUMS`; a new migration adds its
//! line there, and an edited one fails here.

use std::collections::BTreeMap;
use std::path::Path;

use sha2::{Digest, Sha256};

fn migrations_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../migrations")
}

fn actual() -> BTreeMap<String, String> {
    let mut files = BTreeMap::new();
    for backend in ["sqlite", "postgres"] {
        for entry in std::fs::read_dir(migrations_dir().join(backend)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "sql") {
                let name = format!("{backend}/{}", path.file_name().unwrap().to_string_lossy());
                files.insert(name, hex::encode(Sha256::digest(std::fs::read(&path).unwrap())));
            }
        }
    }
    files
}

#[test]
fn committed_migrations_are_never_edited() {
    let listed: BTreeMap<String, String> = std::fs::read_to_string(migrations_dir().join("CHECKSUMS"))
        .expect("migrations/CHECKSUMS")
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (sum, name) = l.split_once("  ").expect("`<sha256>  <backend>/<file>` lines");
            (name.trim().to_owned(), sum.trim().to_owned())
        })
        .collect();
    let actual = actual();
    for (name, sum) in &listed {
        match actual.get(name) {
            Some(now) => assert_eq!(now, sum, "{name} was edited after it was committed: add a new migration instead"),
            None => panic!("{name} is listed in migrations/CHECKSUMS but gone: committed migrations stay"),
        }
    }
    for (name, sum) in &actual {
        assert!(listed.contains_key(name), "{name} is new: add `{sum}  {name}` to migrations/CHECKSUMS");
    }
    // Both backends have the same migrations, in the same order.
    let versions =
        |backend: &str| actual.keys().filter_map(|k| k.strip_prefix(&format!("{backend}/"))).map(str::to_owned).collect::<Vec<_>>();
    assert_eq!(versions("sqlite"), versions("postgres"));
}
