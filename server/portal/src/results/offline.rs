//! The offline sanity metric of TOTO §6.4: how far a policy's actions are from an expert's on
//! held-out demonstrations, measured without a robot.
//!
//! The validation set of a task is a frozen, versioned list of expert demonstrations with
//! their SHA-256 (`metric_set.rs`), recorded by the portal for the purpose and in no release,
//! so they are held out from anything a policy was trained on; every value names the set it
//! was measured on. At each query point (every `chunk` policy steps along a
//! demonstration) the policy sees the recorded camera frame and joints; its chunk of joint
//! targets is compared with the expert's recorded commands at the same times. The metric is
//! the mean squared error over the 7 joints, in rad².

use portal_policy::{Act, ActionMode, Failure};
use portal_recording::series::newest;
use portal_recording::{CompressedImage, JointCommand, JointState, Reader, Topic};
use portal_store::{BlobStore, Store, Submission};

use crate::evaluation::sandbox::Sandbox;
use crate::spool::{self, ScratchDir, TempFile};

/// At most this many queries per demonstration keep the cost bounded.
pub const MAX_QUERIES_PER_EPISODE: usize = 20;

/// What one demonstration holds, in recording time (ns).
#[derive(Default)]
pub struct Demo {
    pub frames: Vec<(u64, portal_media::RgbFrame)>,
    pub joints: Vec<(u64, [f32; 7])>,
    pub commands: Vec<(u64, [f32; 7])>,
}

/// Reads the camera (the policy's), joint states and commands of a recording.
pub fn read_demo(mcap: &[u8], camera: &str) -> Result<Demo, String> {
    let mut demo = Demo::default();
    let mut reader = Reader::new(mcap);
    while let Some(m) = reader.next_message().map_err(|e| e.to_string())? {
        let t = m.log_time;
        match m.topic() {
            Topic::CameraRgb(name) if name == camera => {
                let image: CompressedImage = m.decode()?;
                demo.frames.push((t, portal_media::decode_jpeg(&image).map_err(|e| e.to_string())?));
            }
            Topic::JointStates => demo.joints.push((t, m.decode::<JointState>()?.joints().ok_or(NOT_SEVEN)?)),
            Topic::Command => demo.commands.push((t, m.decode::<JointCommand>()?.joints().ok_or(NOT_SEVEN)?)),
            _ => {}
        }
    }
    Ok(demo)
}

const NOT_SEVEN: &str = "a joint message without 7 finite positions";

/// Sum of squared errors and number of joint values compared on one demonstration, over at
/// most `max_queries` queries.
pub fn demo_error(policy: &mut dyn Act, demo: &Demo, camera: &str, max_queries: usize) -> Result<(f64, u64, u64), Failure> {
    let m = policy.execution();
    let step_ns = 1_000_000_000 / u64::from(m.rate_hz);
    let chunk = m.per_query as u64;
    let (end, mut next) = (demo.commands.last().map(|c| c.0).unwrap_or(0), demo.frames.first().map(|f| f.0).unwrap_or(u64::MAX));
    let (mut sse, mut values, mut queries) = (0.0, 0u64, 0u64);
    for (t, frame) in &demo.frames {
        if *t < next || queries as usize >= max_queries {
            continue;
        }
        let Some(joints) = newest(&demo.joints, *t) else { continue };
        let frames = [portal_policy::Frame { camera, rgb: &frame.rgb, width: frame.width, height: frame.height }];
        let actions = policy.act(&portal_policy::Observation { frames: &frames, joints: *joints, gripper: 0.0 })?.actions;
        queries += 1;
        for (i, a) in actions.iter().enumerate() {
            let ti = t + i as u64 * step_ns;
            if ti > end {
                break;
            }
            let Some(expert) = newest(&demo.commands, ti) else { continue };
            for j in 0..7 {
                let predicted = match m.mode {
                    ActionMode::Absolute => a[j],
                    ActionMode::Delta => joints[j] + a[j],
                };
                sse += f64::from(predicted - expert[j]).powi(2);
                values += 1;
            }
        }
        next = t + chunk * step_ns;
    }
    Ok((sse, values, queries))
}

/// What measuring uses: the store, the blob store with the packages and recordings, this
/// server's scratch directory, the policy sandbox, and the limits of a measurement.
#[derive(Clone)]
pub struct Offline {
    pub store: std::sync::Arc<dyn Store>,
    pub blobs: BlobStore,
    pub scratch: std::sync::Arc<ScratchDir>,
    pub sandbox: std::sync::Arc<Sandbox>,
    pub limits: Limits,
}

#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_package_bytes: u64,
    pub max_episode_bytes: u64,
    /// CPU seconds a package check may use; a measurement gets that and more per query.
    pub check_cpu_secs: u64,
    pub max_inference_ms: u64,
}

impl Offline {
    /// Measures a submission's policy on its task's current validation set and stores the
    /// result with the set's label. Nothing is stored when the task has no frozen set yet or the
    /// policy has no package. The package and each recording stream to temporary files (the
    /// recordings one at a time, each checked against the SHA-256 frozen with the set), so memory
    /// holds at most one recording, whatever the size of the catalogue. The policy runs in its
    /// own limited process (`Sandbox::runner`), one measurement at a time per server.
    pub async fn measure(&self, sub: &Submission) -> anyhow::Result<Option<f64>> {
        let Some(key) = sub.package_key.clone() else { return Ok(None) };
        let Some(set) = self.store.validation_set(&sub.task).await? else { return Ok(None) };
        let _turn = self.sandbox.measuring().await;
        let too_large = || crate::error::AppError::PayloadTooLarge("too large".into());
        let package = TempFile::new(&self.scratch, "offline-package");
        let (_, stream) = self.blobs.get_stream(&key).await?;
        spool::write_hashed(package.path(), stream, self.limits.max_package_bytes, too_large).await?;
        let runner = self.sandbox.runner(cpu_budget_secs(self.limits.check_cpu_secs, self.limits.max_inference_ms, set.episodes.len()));
        let path = package.path().to_owned();
        let mut policy = match tokio::task::spawn_blocking(move || runner.start(&path)).await? {
            Ok(p) => p,
            // This server could not run it now: measured again in a later round.
            Err(Failure::Host(why)) => anyhow::bail!("the policy could not be started here: {why}"),
            Err(Failure::Policy(why)) => {
                tracing::warn!(submission = sub.id, %why, "the offline metric could not load the policy");
                return Ok(None);
            }
        };
        let (mut sse, mut values, mut queries, mut episodes) = (0.0, 0u64, 0u64, 0i64);
        for (episode_id, sha256) in &set.episodes {
            let Some(e) = self.store.episode(episode_id).await? else { anyhow::bail!("validation episode {episode_id} is gone") };
            let file = TempFile::new(&self.scratch, "offline-demo");
            let (_, stream) = self.blobs.get_stream(&e.blob_key).await?;
            let (actual, _) = spool::write_hashed(file.path(), stream, self.limits.max_episode_bytes, too_large).await?;
            if &actual != sha256 {
                anyhow::bail!("validation episode {episode_id} no longer matches the SHA-256 frozen with {}", set.label());
            }
            let path = file.path().to_owned();
            let (back, one) = tokio::task::spawn_blocking(move || {
                let one = std::fs::read(&path).map_err(|e| Failure::Host(e.to_string())).and_then(|bytes| {
                    let camera = policy.manifest().observation.image.camera.clone();
                    let demo = read_demo(&bytes, &camera).map_err(Failure::Host)?;
                    demo_error(&mut policy, &demo, &camera, MAX_QUERIES_PER_EPISODE)
                });
                (policy, one)
            })
            .await?;
            policy = back;
            match one {
                Ok((s, v, q)) => {
                    episodes += i64::from(q > 0);
                    (sse, values, queries) = (sse + s, values + v, queries + q);
                }
                Err(Failure::Host(why)) => anyhow::bail!("the measurement was interrupted here: {why}"),
                Err(Failure::Policy(why)) => {
                    tracing::warn!(submission = sub.id, %why, "the offline metric could not be measured");
                    return Ok(None);
                }
            }
        }
        if values == 0 {
            tracing::warn!(submission = sub.id, "the validation set gave nothing to compare");
            return Ok(None);
        }
        let mse = sse / values as f64;
        self.store.set_offline_metric(sub.id, &set.label(), Some(mse), episodes, queries as i64).await?;
        Ok(Some(mse))
    }

    /// Runs [`measure`] in the background (it reads recordings and runs the policy).
    pub fn spawn(&self, sub: &Submission) {
        let (offline, sub) = (self.clone(), sub.clone());
        tokio::spawn(async move {
            match offline.measure(&sub).await {
                Ok(Some(mse)) => tracing::info!(submission = sub.id, mse, "offline action error measured"),
                Ok(None) => {}
                Err(e) => tracing::warn!(submission = sub.id, error = %e, "measuring the offline metric failed"),
            }
        });
    }
}

/// CPU time a measurement's policy process may use: a package check's, plus twice the
/// inference limit for every query it may be asked.
fn cpu_budget_secs(check_secs: u64, max_inference_ms: u64, episodes: usize) -> u64 {
    let queries = (episodes * MAX_QUERIES_PER_EPISODE) as u64;
    check_secs + (queries * max_inference_ms * 2).div_ceil(1000)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_cpu_budget_grows_with_the_queries_a_set_asks() {
        assert_eq!(super::cpu_budget_secs(60, 500, 0), 60);
        // 10 demonstrations × 20 queries × 2 × 0.5 s.
        assert_eq!(super::cpu_budget_secs(60, 500, 10), 260);
    }
}
