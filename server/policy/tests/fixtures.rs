//! The committed ONNX fixtures (tests/fixtures/policies, made by make_fixtures.py) through the
//! same checks an upload gets.

use portal_policy::{Manifest, Policy, package};
use portal_protocol::Task;

fn fixture(name: &str) -> Vec<u8> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policies/");
    std::fs::read(format!("{path}{name}")).unwrap()
}

fn check(name: &str) -> Result<portal_policy::Validation, String> {
    Policy::load(&Manifest::example(Task::Pouring), &fixture(name))?.validate()
}

#[test]
fn the_valid_policy_validates_and_holds_the_joints() {
    let v = check("valid.onnx").unwrap();
    assert!(v.latency_ms_median > 0.0 && v.latency_ms_median <= v.latency_ms_max);
    let policy = Policy::load(&Manifest::example(Task::Pouring), &fixture("valid.onnx")).unwrap();
    let joints = [0.1, 0.2, 0.3, -1.0, 0.5, 1.0, 0.7];
    let image = policy.image_input(&vec![255u8; 16 * 12 * 3], 16, 12);
    let actions = policy.infer(image, joints).unwrap();
    assert_eq!(actions.len(), 8, "one chunk of 8");
    for a in &actions {
        assert!(a[..6].iter().zip(&joints).all(|(x, y)| (x - y).abs() < 1e-6), "{a:?}");
        assert!((a[6] - (0.7 + 0.01)).abs() < 1e-5, "the image is used: {a:?}");
    }
}

#[test]
fn each_broken_fixture_gets_its_own_clear_error() {
    for (name, says) in [
        ("wrong_input_shape.onnx", r#"input "image" has shape [1, 3, 32, 32]; for a 64×64 RGB NCHW image it must be [1, 3, 64, 64]"#),
        ("wrong_output_shape.onnx", r#"output "actions" has shape [1, 32, 2]; with action.chunk = 8 it must be [1, 8, 8]"#),
        ("nan_output.onnx", "the policy produced NaN at step 0, value 3"),
        ("not_onnx.onnx", "not a readable ONNX file"),
    ] {
        let err = check(name).err().unwrap_or_else(|| panic!("{name} passed validation"));
        assert!(err.contains(says), "{name}: {err}");
    }
    // A manifest naming inputs the model lacks.
    let mut m = Manifest::example(Task::Pouring);
    m.observation.image.input = "rgb".into();
    let err = Policy::load(&m, &fixture("valid.onnx")).err().unwrap();
    assert!(err.contains(r#"no input named "rgb""#) && err.contains("image"), "{err}");
    let mut m = Manifest::example(Task::Pouring);
    m.action.chunk = 4;
    assert!(Policy::load(&m, &fixture("valid.onnx")).err().unwrap().contains("chunk = 4"));
}

#[test]
fn packages_round_trip_and_malformed_ones_are_refused() {
    let manifest = Manifest::example(Task::Scooping);
    let archive = package::write(&manifest, &fixture("valid.onnx"));
    let p = package::read(std::io::Cursor::new(&archive), 1 << 20).unwrap();
    assert_eq!(p.manifest, manifest);
    assert_eq!(p.model, fixture("valid.onnx"));
    // gzip works too.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &archive).unwrap();
    assert!(package::read(std::io::Cursor::new(gz.finish().unwrap()), 1 << 20).is_ok());

    let toml = manifest.to_toml();
    let model = fixture("valid.onnx");
    for (what, archive, says) in [
        ("not tar", b"hello, this is not an archive at all, just some words".repeat(20), "not a tar archive"),
        ("no manifest", tar_of(&[("model.onnx", &model)]), "no policy.toml"),
        ("no model", tar_of(&[("policy.toml", toml.as_bytes())]), "not in the package"),
        ("nested", tar_of(&[("policy.toml", toml.as_bytes()), ("dir/model.onnx", &model)]), "not in folders"),
        ("bad manifest", tar_of(&[("policy.toml", b"format = 1\n"), ("model.onnx", &model)]), "policy.toml"),
        ("too big", tar_of(&[("policy.toml", toml.as_bytes()), ("model.onnx", &model)]), "larger than 100 bytes"),
    ] {
        let limit = if what == "too big" { 100 } else { 1 << 20 };
        let err = package::read(std::io::Cursor::new(&archive), limit).err().unwrap_or_else(|| panic!("{what} was accepted"));
        assert!(err.contains(says), "{what}: {err}");
    }
}

fn tar_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut b = tar::Builder::new(Vec::new());
    for (name, bytes) in entries {
        let mut h = tar::Header::new_gnu();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, name, *bytes).unwrap();
    }
    b.into_inner().unwrap()
}

/// A tar with each entry's data streamed from a reader (so gigabytes cost no memory here).
fn streamed_tar(out: impl std::io::Write, entries: Vec<(&str, u64, Box<dyn std::io::Read>)>) {
    let mut b = tar::Builder::new(out);
    for (name, size, data) in entries {
        let mut h = tar::Header::new_gnu();
        h.set_size(size);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, name, data).unwrap();
    }
    b.into_inner().unwrap();
}

#[test]
fn archives_that_unpack_to_more_than_a_model_are_refused_before_they_are_read() {
    use std::io::Read;
    let manifest = Manifest::example(Task::Pouring);
    let toml = manifest.to_toml().into_bytes();
    let model = fixture("valid.onnx");
    let zeros = |n: u64| -> Box<dyn std::io::Read> { Box::new(std::io::repeat(0).take(n)) };
    let entries = |extra: u64, each: u64| {
        let mut v: Vec<(&str, u64, Box<dyn std::io::Read>)> = vec![
            ("policy.toml", toml.len() as u64, Box::new(std::io::Cursor::new(toml.clone()))),
            ("model.onnx", model.len() as u64, Box::new(std::io::Cursor::new(model.clone()))),
        ];
        for name in ["a.onnx", "b.onnx", "c.onnx", "d.onnx", "e.onnx"].into_iter().take(extra as usize) {
            v.push((name, each, zeros(each)));
        }
        v
    };

    // Five unused 2 MiB models in a plain tar, with a 4 MiB model limit: too much to unpack.
    let mut plain = Vec::new();
    streamed_tar(&mut plain, entries(5, 2 << 20));
    let err = package::read(std::io::Cursor::new(&plain), 4 << 20).unwrap_err();
    assert!(err.contains("unpacks to more than"), "{err}");
    // One unused model is fine, and only the named one is read.
    let mut one = Vec::new();
    streamed_tar(&mut one, entries(1, 2 << 20));
    assert_eq!(package::read(std::io::Cursor::new(&one), 4 << 20).unwrap().model, model);

    // A .tar.gz of 450 MiB of zeros (about half a megabyte packed) is a bomb, not a model, even
    // within the 512 MiB limit.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    streamed_tar(&mut gz, entries(1, 450 << 20));
    let bomb = gz.finish().unwrap();
    assert!(bomb.len() < 4 << 20, "{}", bomb.len());
    let err = package::read(std::io::Cursor::new(&bomb), 512 << 20).unwrap_err();
    assert!(err.contains("over 100 times"), "{err}");

    // The manifest may come after the model.
    let reversed = tar_of(&[("model.onnx", &model), ("policy.toml", &toml)]);
    assert_eq!(package::read(std::io::Cursor::new(&reversed), 1 << 20).unwrap().manifest, manifest);
}

#[test]
fn a_plain_tar_is_read_past_its_unused_files_and_a_cut_short_one_is_refused() {
    let manifest = Manifest::example(Task::Pouring);
    let toml = manifest.to_toml().into_bytes();
    let model = fixture("valid.onnx");
    let filler = vec![7u8; 3 << 20];
    let archive = tar_of(&[("policy.toml", &toml), ("weights.bin", &filler), ("model.onnx", &model)]);
    // Counts the bytes read: the filler is seeked past, never read.
    struct Counting<R>(R, u64);
    impl<R: std::io::Read> std::io::Read for Counting<R> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.0.read(buf)?;
            self.1 += n as u64;
            Ok(n)
        }
    }
    impl<R: std::io::Seek> std::io::Seek for Counting<R> {
        fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
            self.0.seek(pos)
        }
    }
    let mut counting = Counting(std::io::Cursor::new(&archive), 0);
    assert_eq!(package::read(&mut counting, 8 << 20).unwrap().model, model);
    assert!(counting.1 < 1 << 20, "read {} bytes of a {} byte archive", counting.1, archive.len());

    // Cut inside the filler: its header claims more than the archive holds.
    let header_end = archive.windows(11).position(|w| w == b"weights.bin").unwrap() + 512;
    let cut = &archive[..header_end + (1 << 20)];
    let err = package::read(std::io::Cursor::new(cut), 8 << 20).unwrap_err();
    assert!(err.contains("weights.bin is cut short"), "{err}");
}
