//! The Python starter kit (`clients/python`), compiled into the binary and served as a source
//! archive pip installs from its URL, so a researcher needs nothing but the portal's address
//! (`docs/get-started.md`). Built once, on first request, from the files in the repository;
//! caches and build leftovers of a developer's checkout are left out. Its version carries a
//! digest of its files, so two kits that differ never share a version.

use include_dir::{Dir, DirEntry, include_dir};

static KIT: Dir<'_> = include_dir!("$CARGO_MANIFEST_DIR/../../clients/python");

/// The kit's version as served: its `pyproject.toml` version with a local label naming its
/// contents (`0.1.0+k1a2b3c4d5e6f`), so a kit whose files changed is a different version.
pub fn version() -> &'static str {
    static VERSION: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| format!("{}+k{}", base_version(), &digest()[..12]));
    &VERSION
}

fn base_version() -> &'static str {
    KIT.get_file("pyproject.toml")
        .and_then(|f| f.contents_utf8())
        .and_then(|p| p.lines().find_map(|l| l.strip_prefix(VERSION_LINE)?.strip_suffix('"')))
        .unwrap_or("0")
}

const VERSION_LINE: &str = "version = \"";

/// The archive's address under `/downloads/`. Fixed, and without a version in it on purpose:
/// pip keeps the wheel it builds from a URL ending in `name-version.tar.gz` in its cache for
/// good, keyed by that URL, and would install a portal's old kit after an upgrade.
pub fn file_name() -> &'static str {
    "portal_client.tar.gz"
}

/// SHA-256 (hex) of the kit's files and their paths: the version label and the HTTP `ETag`.
pub fn digest() -> &'static str {
    static DIGEST: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        for (path, contents) in files() {
            for part in [path.as_bytes(), contents] {
                h.update((part.len() as u64).to_le_bytes());
                h.update(part);
            }
        }
        hex::encode(h.finalize())
    });
    &DIGEST
}

/// The kit's files to serve, by path.
fn files() -> Vec<(String, &'static [u8])> {
    let mut files = Vec::new();
    collect(&KIT, &mut files);
    files.sort_by(|a, b| a.0.cmp(&b.0));
    files
}

fn collect<'a>(dir: &'a Dir<'a>, out: &mut Vec<(String, &'a [u8])>) {
    for entry in dir.entries() {
        match entry {
            _ if !wanted(entry.path()) => {}
            DirEntry::Dir(d) => collect(d, out),
            DirEntry::File(f) => out.push((f.path().display().to_string(), f.contents())),
        }
    }
}

fn wanted(path: &std::path::Path) -> bool {
    !path.components().any(|c| {
        let c = c.as_os_str().to_string_lossy();
        c == "__pycache__" || c == ".pytest_cache" || c.ends_with(".egg-info") || c == "build" || c == "dist"
    }) && path.extension().is_none_or(|e| e != "pyc")
}

/// A file as served: `pyproject.toml` carries the served version, so pip's metadata names it.
fn served<'a>(path: &str, contents: &'a [u8]) -> std::borrow::Cow<'a, [u8]> {
    if path != "pyproject.toml" {
        return contents.into();
    }
    let text = String::from_utf8_lossy(contents);
    let old = format!("{VERSION_LINE}{}\"", base_version());
    text.replacen(&old, &format!("{VERSION_LINE}{}\"", version()), 1).into_bytes().into()
}

/// The gzip-compressed tar of the kit, under `portal_client-<version>/`.
pub fn archive() -> &'static [u8] {
    static ARCHIVE: std::sync::LazyLock<Vec<u8>> = std::sync::LazyLock::new(|| {
        let gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        let mut tar = tar::Builder::new(gz);
        for (path, contents) in files() {
            let contents = served(&path, contents);
            let mut header = tar::Header::new_gnu();
            header.set_size(contents.len() as u64);
            header.set_mode(0o644);
            header.set_mtime(0);
            header.set_cksum();
            tar.append_data(&mut header, format!("portal_client-{}/{path}", version()), &contents[..]).expect("writing to memory");
        }
        tar.into_inner().and_then(|gz| gz.finish()).expect("writing to memory")
    });
    &ARCHIVE
}
