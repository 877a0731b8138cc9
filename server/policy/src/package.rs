//! The package archive: a tar file (optionally gzip-compressed) holding `policy.toml` and the
//! ONNX model it names, both at the top level. Uploads and the example downloads use it.

use std::io::{Read, Seek, SeekFrom};

use crate::manifest::Manifest;
use crate::remote::{self, RemoteManifest};

const MAX_ENTRIES: usize = 16;
const MAX_MANIFEST_BYTES: u64 = 64 * 1024;

/// A package read from its archive.
#[derive(Debug, Clone)]
pub struct Package {
    pub manifest: Manifest,
    pub model: Vec<u8>,
}

/// Compressed packages may expand at most this many times: real ONNX weights barely compress,
/// while a bomb of zeros expands a thousandfold.
pub const MAX_EXPANSION: u64 = 100;
/// Below this unpacked size the expansion is not checked (small models of zeros are harmless).
const EXPANSION_FREE_BYTES: u64 = 64 << 20;
/// What besides the model a package may unpack to (the manifest, a readme, a licence).
const OTHER_FILES_BYTES: u64 = 4 << 20;

fn is_gzip<R: Read + Seek>(archive: &mut R) -> Result<bool, String> {
    let io = |e: std::io::Error| format!("reading the package: {e}");
    archive.seek(SeekFrom::Start(0)).map_err(io)?;
    let mut magic = [0u8; 2];
    let n = archive.read(&mut magic).map_err(io)?;
    archive.seek(SeekFrom::Start(0)).map_err(io)?;
    Ok(n == 2 && magic == [0x1f, 0x8b])
}

fn not_tar(e: std::io::Error) -> String {
    // The reader's error may quote the bytes it met: never echo them.
    let e = portal_protocol::text::printable(&e.to_string(), 200);
    let e: String = e.chars().filter(|c| c.is_ascii_graphic() || *c == ' ').collect();
    format!("the package is not a tar archive (.tar or .tar.gz): {e}")
}

/// An ONNX model (a protobuf `ModelProto`) begins with its `ir_version` (field 1, a small
/// varint) and then another of its fields: producer name, graph or opset imports.
fn looks_like_onnx(head: &[u8]) -> bool {
    matches!(head, [0x08, v, next, ..] if (3..=20).contains(v) && matches!(next, 0x12 | 0x1a | 0x3a | 0x42))
}

/// The refusal of an ONNX model sent where its package belongs: an easy mistake, said plainly.
const ONNX_NOT_PACKAGE: &str = "this is an ONNX model, not a policy package: put it in a tar archive beside its policy.toml \
     (`tar cf policy.tar policy.toml model.onnx`, or `portal_client.bc.write_package`; docs/policy-format.md) and send the archive";

/// Refuses, before any tar reading, a file that is an ONNX model instead of a package.
fn refuse_bare_model<R: Read + Seek>(archive: &mut R) -> Result<(), String> {
    let io = |e: std::io::Error| format!("reading the package: {e}");
    archive.seek(SeekFrom::Start(0)).map_err(io)?;
    let mut head = [0u8; 3];
    let n = archive.read(&mut head).map_err(io)?;
    archive.seek(SeekFrom::Start(0)).map_err(io)?;
    if looks_like_onnx(&head[..n]) { Err(ONNX_NOT_PACKAGE.into()) } else { Ok(()) }
}

/// What the first pass learnt: the manifest, and the declared size of the model it names.
struct Listing {
    manifest: Manifest,
    model_bytes: u64,
}

/// What a package holds: an ONNX model and its manifest, or a remote policy's manifest alone.
#[derive(Debug, Clone)]
pub enum Contents {
    Onnx(Package),
    Remote(RemoteManifest),
}

/// The first pass's finding: a model to read next, or a remote policy (nothing more to read).
enum Found {
    Onnx(Listing),
    Remote(RemoteManifest),
}

/// Reads a package; `max_model_bytes` bounds the model, the only large thing read into memory.
///
/// Two passes over the archive: the first reads `policy.toml` and checks every entry's kind,
/// name and declared size without reading model data (refusing an archive that would unpack
/// to more than the model limit allows, or that expands more than [`MAX_EXPANSION`] times);
/// the second reads only the model the manifest names. So a package of several huge `.onnx`
/// entries costs no memory, and one that lies about its sizes fails at the first. A plain tar
/// is read by seeking past every entry's data it does not need, so a package's other files
/// (and, in the first pass, the model) are never read at all; a compressed one must be
/// decompressed through.
pub fn read<R: Read + Seek>(archive: R, max_model_bytes: u64) -> Result<Package, String> {
    match read_any(archive, max_model_bytes)? {
        Contents::Onnx(p) => Ok(p),
        Contents::Remote(_) => Err("policy.toml declares a remote policy (format = 2): there is no model here to run".into()),
    }
}

/// [`read`] for either kind of package.
pub fn read_any<R: Read + Seek>(mut archive: R, max_model_bytes: u64) -> Result<Contents, String> {
    refuse_bare_model(&mut archive)?;
    let packed = archive.seek(SeekFrom::End(0)).map_err(|e| format!("reading the package: {e}"))?;
    if is_gzip(&mut archive)? {
        let listing = {
            let mut tar = tar::Archive::new(flate2::read::GzDecoder::new(std::io::BufReader::new(&mut archive)));
            match list(tar.entries().map_err(not_tar)?, max_model_bytes, packed, true)? {
                Found::Remote(m) => return Ok(Contents::Remote(m)),
                Found::Onnx(l) => l,
            }
        };
        archive.seek(SeekFrom::Start(0)).map_err(|e| format!("reading the package: {e}"))?;
        let mut tar = tar::Archive::new(flate2::read::GzDecoder::new(std::io::BufReader::new(&mut archive)));
        model(tar.entries().map_err(not_tar)?, listing).map(Contents::Onnx)
    } else {
        let listing = {
            let mut tar = tar::Archive::new(std::io::BufReader::new(&mut archive));
            match list(tar.entries_with_seek().map_err(not_tar)?, max_model_bytes, packed, false)? {
                Found::Remote(m) => return Ok(Contents::Remote(m)),
                Found::Onnx(l) => l,
            }
        };
        archive.seek(SeekFrom::Start(0)).map_err(|e| format!("reading the package: {e}"))?;
        let mut tar = tar::Archive::new(std::io::BufReader::new(&mut archive));
        model(tar.entries_with_seek().map_err(not_tar)?, listing).map(Contents::Onnx)
    }
}

/// A remote policy's manifest, or `None` for an ONNX package, from the first pass alone: the
/// model is neither read nor size-checked here (its check reads it).
pub fn remote_manifest<R: Read + Seek>(mut archive: R) -> Result<Option<RemoteManifest>, String> {
    refuse_bare_model(&mut archive)?;
    let packed = archive.seek(SeekFrom::End(0)).map_err(|e| format!("reading the package: {e}"))?;
    let found = if is_gzip(&mut archive)? {
        let mut tar = tar::Archive::new(flate2::read::GzDecoder::new(std::io::BufReader::new(&mut archive)));
        list(tar.entries().map_err(not_tar)?, u64::MAX / 4, packed, true)?
    } else {
        let mut tar = tar::Archive::new(std::io::BufReader::new(&mut archive));
        list(tar.entries_with_seek().map_err(not_tar)?, u64::MAX / 4, packed, false)?
    };
    Ok(match found {
        Found::Remote(m) => Some(m),
        Found::Onnx(_) => None,
    })
}

/// The first pass: every entry checked by its header, only `policy.toml` read.
fn list<'a, X: Read + 'a>(entries: tar::Entries<'a, X>, max_model_bytes: u64, packed: u64, gz: bool) -> Result<Found, String> {
    let max_unpacked = max_model_bytes.saturating_add(OTHER_FILES_BYTES);
    let mut manifest_text = None;
    let mut names: Vec<(String, u64)> = Vec::new();
    let mut unpacked = 0u64;
    for (n, entry) in entries.enumerate() {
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
        if names.iter().any(|(name, _)| *name == path) {
            return Err(format!("{path} appears twice in the package"));
        }
        // Skipped by seeking, a plain tar's entry is never read: its header must not claim
        // more data than the archive holds.
        if !gz && entry.raw_file_position().saturating_add(entry.size()) > packed {
            return Err(format!("{path} is cut short in the package"));
        }
        unpacked = unpacked.saturating_add(entry.size());
        if unpacked > max_unpacked {
            return Err(format!(
                "the package unpacks to more than {max_unpacked} bytes (the model limit of {max_model_bytes} and a little for other files); \
                 leave out everything but policy.toml and the model it names"
            ));
        }
        if gz && unpacked > EXPANSION_FREE_BYTES && unpacked > packed.saturating_mul(MAX_EXPANSION) {
            return Err(format!(
                "the package expands from {packed} to more than {unpacked} bytes, over {MAX_EXPANSION} times; real models do not compress like that"
            ));
        }
        names.push((path.clone(), entry.size()));
        if path == "policy.toml" {
            if entry.size() > MAX_MANIFEST_BYTES {
                return Err(format!("policy.toml is larger than {MAX_MANIFEST_BYTES} bytes"));
            }
            let mut text = String::new();
            entry.read_to_string(&mut text).map_err(|_| "policy.toml is not UTF-8 text".to_owned())?;
            manifest_text = Some(text);
        }
    }
    let text = manifest_text.ok_or("the package has no policy.toml at its top level")?;
    if remote::format_of(&text)? == 2 {
        let manifest = RemoteManifest::parse(&text)?;
        if let Some((other, _)) = names.iter().find(|(name, _)| name != "policy.toml") {
            return Err(format!("a remote policy's package holds only policy.toml; leave out {other}"));
        }
        return Ok(Found::Remote(manifest));
    }
    let manifest = Manifest::parse(&text)?;
    let wanted = &manifest.model.file;
    let model_bytes = names
        .iter()
        .find(|(name, _)| name == wanted)
        .map(|(_, size)| *size)
        .ok_or_else(|| format!("policy.toml names the model {wanted}, which is not in the package"))?;
    if model_bytes > max_model_bytes {
        return Err(format!("{wanted} is larger than {max_model_bytes} bytes"));
    }
    Ok(Found::Onnx(Listing { manifest, model_bytes }))
}

/// The second pass: the model the manifest names, and nothing else.
fn model<'a, X: Read + 'a>(entries: tar::Entries<'a, X>, listing: Listing) -> Result<Package, String> {
    let (wanted, size) = (&listing.manifest.model.file, listing.model_bytes);
    for entry in entries {
        let entry = entry.map_err(not_tar)?;
        if entry.path().map_err(not_tar)?.to_string_lossy().trim_start_matches("./") != wanted.as_str() {
            continue;
        }
        // Never more than the header declared (and was checked), whatever the data says.
        let mut bytes = Vec::with_capacity(size as usize);
        entry.take(size).read_to_end(&mut bytes).map_err(not_tar)?;
        if bytes.len() as u64 != size {
            return Err(format!("{wanted} is cut short in the package"));
        }
        return Ok(Package { manifest: listing.manifest, model: bytes });
    }
    Err(format!("{wanted} changed between two reads of the package"))
}

/// Writes a remote policy's package: `policy.toml` alone.
pub fn write_remote(manifest: &RemoteManifest) -> Vec<u8> {
    tar_of(&[("policy.toml", manifest.to_toml().as_bytes())])
}

/// Writes a package archive (uncompressed tar).
pub fn write(manifest: &Manifest, model: &[u8]) -> Vec<u8> {
    tar_of(&[("policy.toml", manifest.to_toml().as_bytes()), (&manifest.model.file, model)])
}

fn tar_of(files: &[(&str, &[u8])]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    let mut add = |name: &str, bytes: &[u8]| {
        let mut header = tar::Header::new_gnu();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_mtime(0);
        header.set_cksum();
        builder.append_data(&mut header, name, bytes).expect("writing to memory");
    };
    for (name, bytes) in files {
        add(name, bytes);
    }
    builder.into_inner().expect("writing to memory")
}
