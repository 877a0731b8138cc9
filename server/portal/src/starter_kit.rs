//! The Python starter kit (`clients/python`), compiled into the binary and served as a source
//! archive pip installs from its URL, so a researcher needs nothing but the portal's address
//! (`docs/get-started.md`). Built once, on first request, from the files in the repository;
//! caches and build leftovers of a developer's checkout are left out.

use include_dir::{Dir, DirEntry, include_dir};

static KIT: Dir<'_> = include_dir!("$CARGO_MANIFEST_DIR/../../clients/python");

/// The kit's version, from its `pyproject.toml`.
pub fn version() -> &'static str {
    static VERSION: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
        let pyproject = KIT.get_file("pyproject.toml").and_then(|f| f.contents_utf8()).unwrap_or_default();
        pyproject.lines().find_map(|l| l.strip_prefix("version = \"")?.strip_suffix('"').map(str::to_owned)).unwrap_or_else(|| "0".into())
    });
    &VERSION
}

/// The archive's file name, as pip expects of a source distribution.
pub fn file_name() -> String {
    format!("portal_client-{}.tar.gz", version())
}

fn wanted(path: &std::path::Path) -> bool {
    !path.components().any(|c| {
        let c = c.as_os_str().to_string_lossy();
        c == "__pycache__" || c == ".pytest_cache" || c.ends_with(".egg-info") || c == "build" || c == "dist"
    }) && path.extension().is_none_or(|e| e != "pyc")
}

fn add(tar: &mut tar::Builder<impl std::io::Write>, dir: &Dir<'_>, prefix: &str) -> std::io::Result<()> {
    for entry in dir.entries() {
        if !wanted(entry.path()) {
            continue;
        }
        match entry {
            DirEntry::Dir(d) => add(tar, d, prefix)?,
            DirEntry::File(f) => {
                let mut header = tar::Header::new_gnu();
                header.set_size(f.contents().len() as u64);
                header.set_mode(0o644);
                header.set_mtime(0);
                header.set_cksum();
                tar.append_data(&mut header, format!("{prefix}/{}", f.path().display()), f.contents())?;
            }
        }
    }
    Ok(())
}

/// The gzip-compressed tar of the kit, under `portal_client-<version>/`.
pub fn archive() -> &'static [u8] {
    static ARCHIVE: std::sync::LazyLock<Vec<u8>> = std::sync::LazyLock::new(|| {
        let gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        let mut tar = tar::Builder::new(gz);
        add(&mut tar, &KIT, &format!("portal_client-{}", version())).expect("writing to memory");
        tar.into_inner().and_then(|gz| gz.finish()).expect("writing to memory")
    });
    &ARCHIVE
}
