//! Policy upload throughput and peak memory for a 1 GiB package, against copying the same
//! file on the same disk in the same run.
//!
//! `cargo bench -p portal --bench upload` (sizes in MiB as arguments, default 1024; three
//! rounds each of the copy, the multipart form upload and the raw-body upload, alternated,
//! medians). The package holds the valid fixture model
//! plus a large `weights.bin` the validation seeks past, so the run measures the upload path
//! (streaming, hashing, the tar scan, moving it into the blob store), not inference. Peak
//! memory is the process's VmHWM before the first upload and after each size (server and
//! client are in this process). With `PORTAL_BENCH_SYNC=1` every timing also waits until its
//! result is on the disk (`fsync` of the copy, and of the stored blob after the upload's
//! answer), so the copy and the uploads are compared as writes that reached the disk.

mod common;
use common::vm_hwm_mib;

use std::io::Write;
use std::time::Instant;

use portal_protocol::{Role, Task};
use reqwest::multipart::{Form, Part};

fn make_package(path: &std::path::Path, mib: u64) {
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policies/valid.onnx")).unwrap();
    let manifest = portal_policy::Manifest::example(Task::Pouring).to_toml();
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut tar = tar::Builder::new(file);
    for (name, bytes) in [("policy.toml", manifest.as_bytes()), ("model.onnx", &model[..])] {
        let mut h = tar::Header::new_gnu();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        tar.append_data(&mut h, name, bytes).unwrap();
    }
    // Incompressible-looking filler, written in blocks.
    let size = mib << 20;
    let mut h = tar::Header::new_gnu();
    h.set_size(size);
    h.set_mode(0o644);
    h.set_cksum();
    struct Filler(u64, u64);
    impl std::io::Read for Filler {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = buf.len().min((self.1 - self.0) as usize);
            for (i, b) in buf[..n].iter_mut().enumerate() {
                *b = ((self.0 + i as u64).wrapping_mul(2654435761) >> 11) as u8;
            }
            self.0 += n as u64;
            Ok(n)
        }
    }
    tar.append_data(&mut h, "weights.bin", Filler(0, size)).unwrap();
    tar.into_inner().unwrap().flush().unwrap();
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[tokio::main]
async fn main() {
    let mut sizes: Vec<u64> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    if sizes.is_empty() {
        sizes.push(1024);
    }
    sizes.sort_unstable();
    let rounds = 3;
    let sync = std::env::var("PORTAL_BENCH_SYNC").is_ok_and(|v| v == "1");
    let on_disk = |path: &std::path::Path| {
        if sync {
            std::fs::File::open(path).unwrap().sync_all().unwrap();
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path().join("data"));
    // The checks run in the real `portal`, with room for a 1 GiB model.
    config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
    config.validation_memory_mib = 16 << 10;
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    config.max_package_bytes = (sizes[sizes.len() - 1] << 20) + (1 << 20);
    // Every round is an upload by the same account.
    config.uploads_per_hour = 1000;
    config.submissions_per_day = 1000;
    let blob_root = config.storage.data_dir.join("blobs");
    let server = portal::start(config).await.unwrap();
    let base = format!("http://{}", server.addr);
    let input = portal::accounts::SignUp {
        email: "bench@example.org".into(),
        display_name: "bench".into(),
        password: "a long bench password".into(),
    };
    let user = portal::accounts::sign_up(server.state.store.as_ref(), input, Role::Admin, None).await.ok().unwrap();
    let token = portal::accounts::issue_api_token(server.state.store.as_ref(), user.id, "bench", None).await.ok().unwrap().1;
    let client = reqwest::Client::new();
    let start_rss = vm_hwm_mib();

    println!("| package | raw copy | form upload | ratio (time) | raw-body upload | ratio (time) | peak RSS growth |");
    println!("|---|---|---|---|---|---|---|");
    for mib in sizes {
        let package = dir.path().join("package.tar");
        make_package(&package, mib);
        let bytes = std::fs::metadata(&package).unwrap().len();
        // Alternated, so drift on a shared machine hits both alike; medians of the rounds.
        let (mut copies, mut uploads, mut raws) = (Vec::new(), Vec::new(), Vec::new());
        for round in 0..rounds {
            // Baseline: the same bytes copied file to file on the same disk.
            let started = Instant::now();
            std::fs::copy(&package, dir.path().join("copy.tar")).unwrap();
            on_disk(&dir.path().join("copy.tar"));
            copies.push(started.elapsed().as_secs_f64());
            std::fs::remove_file(dir.path().join("copy.tar")).unwrap();

            // Which goes first alternates too: each follows a gigabyte written by the other.
            for raw in if round % 2 == 0 { [false, true] } else { [true, false] } {
                let started = Instant::now();
                let file = tokio::fs::File::open(&package).await.unwrap();
                // Read in 1 MiB pieces, as upload tools do (4 KiB reads of a tokio file would
                // measure the client's thread hops).
                let body = reqwest::Body::wrap_stream(tokio_util::io::ReaderStream::with_capacity(file, 1 << 20));
                let name = format!("big {mib} {round} {raw}");
                let req = client.post(format!("{base}/api/v1/submissions")).bearer_auth(&token);
                let req = if raw {
                    // The package as the body, the fields in the query string (the kit's way).
                    req.query(&[("task", "pouring"), ("name", &name), ("allow_duplicate", "true")])
                        .header("content-type", "application/x-tar")
                        .header("content-length", bytes)
                        .body(body)
                } else {
                    let form = Form::new()
                        .text("task", "pouring")
                        .text("name", name)
                        .text("allow_duplicate", "true")
                        .part("package", Part::stream_with_length(body, bytes).file_name("package.tar"));
                    req.multipart(form)
                };
                let res = req.send().await.unwrap();
                let status = res.status();
                let text = res.text().await.unwrap();
                assert_eq!(status, 201, "{text}");
                let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"].as_i64().unwrap();
                let sub = server.state.store.submission(id).await.unwrap().unwrap();
                on_disk(&blob_root.join(sub.package_key.as_deref().unwrap()));
                if raw { &mut raws } else { &mut uploads }.push(started.elapsed().as_secs_f64());
                // The stored blob is the whole package, byte for byte in size.
                assert_eq!(server.state.blobs.size(sub.package_key.as_deref().unwrap()).await.unwrap(), bytes);
            }
        }
        let (copy_s, upload_s, raw_s) = (median(copies), median(uploads), median(raws));
        let mib_s = |s: f64| bytes as f64 / s / (1 << 20) as f64;
        println!(
            "| {:.0} MiB | {copy_s:.2} s ({:.0} MiB/s) | {upload_s:.2} s ({:.0} MiB/s) | {:.2}× | {raw_s:.2} s ({:.0} MiB/s) | {:.2}× | +{:.0} MiB |",
            bytes as f64 / (1 << 20) as f64,
            mib_s(copy_s),
            mib_s(upload_s),
            upload_s / copy_s,
            mib_s(raw_s),
            raw_s / copy_s,
            vm_hwm_mib() - start_rss
        );
    }
    println!("peak RSS before the first upload: {start_rss:.0} MiB (server and client in this process); fsync: {sync}");
    server.shutdown().await.unwrap();
}
