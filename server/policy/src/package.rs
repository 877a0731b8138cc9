//! The package archive: a tar file (optionally gzip-compressed) holding `policy.toml` and the
//! ONNX model it names, both at the top level. Uploads and the example downloads use it.

use std::io::Read;

use crate::manifest::Manifest;

const MAX_ENTRIES: usize = 16;
const MAX_MANIFEST_BYTES: u64 = 64 * 1024;

/// A package read from its archive.
#[derive(Debug, Clone)]
pub struct Package {
    pub manifest: Manifest,
    pub model: Vec<u8>,
}

/// Reads a package; `max_model_bytes` bounds what is read into memory.
pub fn read(archive: impl Read, max_model_bytes: u64) -> Result<Package, String> {
    let mut archive = std::io::BufReader::new(archive);
    let gz = {
        use std::io::BufRead;
        let head = archive.fill_buf().map_err(|e| format!("reading the package: {e}"))?;
        head.starts_with(&[0x1f, 0x8b])
    };
    let reader: Box<dyn Read> = if gz { Box::new(flate2::read::GzDecoder::new(archive)) } else { Box::new(archive) };
    let mut tar = tar::Archive::new(reader);
    let not_tar = |e: std::io::Error| format!("the package is not a tar archive (.tar or .tar.gz): {e}");
    let mut manifest_text = None;
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    let mut names = Vec::new();
    for (n, entry) in tar.entries().map_err(not_tar)?.enumerate() {
        let mut entry = entry.map_err(not_tar)?;
        if n >= MAX_ENTRIES {
            return Err(format!("the package holds more than {MAX_ENTRIES} files; it needs only policy.toml and the model"));
        }
        let path = entry.path().map_err(not_tar)?.to_string_lossy().trim_start_matches("./").to_owned();
        let kind = entry.header().entry_type();
        if kind.is_dir() {
            continue;
        }
        if !kind.is_file() {
            return Err(format!("{path}: only regular files are allowed in a package (no links or devices)"));
        }
        if path.is_empty() || path.contains('/') || path.contains('\\') || path == ".." {
            return Err(format!("{path}: files must be at the top of the package, not in folders"));
        }
        if names.contains(&path) {
            return Err(format!("{path} appears twice in the package"));
        }
        names.push(path.clone());
        if path == "policy.toml" {
            if entry.size() > MAX_MANIFEST_BYTES {
                return Err(format!("policy.toml is larger than {MAX_MANIFEST_BYTES} bytes"));
            }
            let mut text = String::new();
            entry.read_to_string(&mut text).map_err(|_| "policy.toml is not UTF-8 text".to_owned())?;
            manifest_text = Some(text);
        } else if path.ends_with(".onnx") {
            if entry.size() > max_model_bytes {
                return Err(format!("{path} is larger than {max_model_bytes} bytes"));
            }
            let mut bytes = Vec::with_capacity(entry.size() as usize);
            entry.read_to_end(&mut bytes).map_err(not_tar)?;
            files.push((path, bytes));
        }
    }
    let text = manifest_text.ok_or("the package has no policy.toml at its top level")?;
    let manifest = Manifest::parse(&text)?;
    let model = files
        .into_iter()
        .find(|(name, _)| *name == manifest.model.file)
        .map(|(_, bytes)| bytes)
        .ok_or_else(|| format!("policy.toml names the model {}, which is not in the package", manifest.model.file))?;
    Ok(Package { manifest, model })
}

/// Writes a package archive (uncompressed tar).
pub fn write(manifest: &Manifest, model: &[u8]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    let mut add = |name: &str, bytes: &[u8]| {
        let mut header = tar::Header::new_gnu();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_mtime(0);
        header.set_cksum();
        builder.append_data(&mut header, name, bytes).expect("writing to memory");
    };
    add("policy.toml", manifest.to_toml().as_bytes());
    add(&manifest.model.file, model);
    builder.into_inner().expect("writing to memory")
}
