//! Episode recordings uploaded by workers: checked, stored in the blob store and catalogued.
//!
//! An upload streams to a temporary file while its SHA-256 is computed (never held whole in
//! memory), must match the SHA-256 the worker announced, and must be a readable MCAP recording
//! with an `episode` metadata record for a task the robot runs. Only then is it copied to the
//! blob store and given its catalogue row; anything rejected leaves nothing behind. Uploads are
//! idempotent: the worker picks the episode id, and repeating an upload that was already
//! stored confirms it again.

pub mod commissioned;
pub mod demo;
pub mod inspect;
pub mod qa;
pub mod review;
pub mod trace;
pub mod wear;

use axum::body::Body;
use portal_protocol::api::EpisodeReceipt;
use portal_protocol::{EpisodeSource, QaStatus};
use portal_recording::Topic;
use portal_recording::metadata::{self as keys, EpisodeMetadata};
use portal_store::{BlobStore, Episode, NewEpisode, Robot, Store};

use crate::error::{AppError, AppResult};
use crate::spool::{self, ScratchDir, TempFile};

/// Takes an episode out of the catalogue and deletes its recording and video; published
/// releases keep their own copies. Refuses while a trial or validation set relies on it.
pub async fn delete(store: &dyn Store, blobs: &BlobStore, id: &str, by: &portal_store::User) -> AppResult<()> {
    let e = store.delete_episode(id, portal_store::AuditActor::user(by.id)).await?;
    for key in [Some(e.blob_key.clone()), e.video_key.clone()].into_iter().flatten() {
        if let Err(err) = blobs.delete(&key).await {
            tracing::warn!(episode = id, key, error = %err, "deleting a removed episode's file failed");
        }
    }
    tracing::info!(episode = id, "episode removed from the catalogue");
    Ok(())
}

/// How long after saving a take its operator may delete it themselves ("delete my last take",
/// as LeRobot's recorder offers right after a take); later only an admin can.
pub const TAKE_DISCARD_WINDOW_MS: i64 = 10 * 60_000;

/// An operator deletes their newest take within [`TAKE_DISCARD_WINDOW_MS`] of saving it. A soft
/// delete: the take leaves the catalogue, its row is kept in `discarded_takes` and its
/// recording in the blob store, and the audit log says who and when.
pub async fn discard_take(store: &dyn Store, id: &str, by: &portal_store::User, now: i64) -> AppResult<Episode> {
    let e = store.discard_take(id, by.id, now - TAKE_DISCARD_WINDOW_MS, now).await?;
    tracing::info!(episode = id, operator = by.id, "take deleted by its operator");
    Ok(e)
}

/// A catalogued episode's `episode` metadata record, as its recording held it.
pub fn metadata(e: &Episode) -> EpisodeMetadata {
    serde_json::from_str(&e.metadata).unwrap_or_default()
}

fn blob_key(robot_id: i64, id: &str, sha256: &str) -> String {
    // The digest in the key means two different files can never overwrite each other.
    format!("episodes/{robot_id}/{id}-{}.mcap", &sha256[..16])
}

/// Validates the episode id and announced digest of an upload.
pub fn parse_upload_names(id: &str, sha256: Option<&str>) -> AppResult<(String, String)> {
    let id = uuid::Uuid::parse_str(id).map_err(|_| AppError::BadRequest("the episode id must be a UUID".into()))?.hyphenated().to_string();
    let sha = sha256
        .ok_or_else(|| AppError::BadRequest(format!("send the file's SHA-256 in the {} header", portal_protocol::worker::SHA256_HEADER)))?;
    let sha = sha.trim().to_ascii_lowercase();
    if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(AppError::BadRequest("the SHA-256 must be 64 hexadecimal digits".into()));
    }
    Ok((id, sha))
}

/// What receiving recordings uses: the store and blob store, this server's scratch
/// directory, and the largest recording accepted.
pub struct Ingest<'a> {
    pub store: &'a dyn Store,
    pub blobs: &'a BlobStore,
    pub scratch: &'a ScratchDir,
    pub max_bytes: u64,
}

/// Receives one upload; `Ok((receipt, created))`.
pub async fn ingest(
    app: Ingest<'_>,
    robot: &Robot,
    id: &str,
    sha256: &str,
    content_length: Option<u64>,
    body: Body,
) -> AppResult<(EpisodeReceipt, bool)> {
    let limit = app.max_bytes;
    if content_length.is_some_and(|n| n > limit) {
        return Err(too_large(limit));
    }
    if let Some(existing) = app.store.episode(id).await? {
        return if existing.sha256 == sha256 && existing.robot_id == robot.id {
            Ok((receipt(&existing, true), false))
        } else {
            Err(AppError::Conflict("an episode with this id and different contents exists".into()))
        };
    }

    let temp = TempFile::new(app.scratch, "episode");
    let (actual, bytes) = spool::write_hashed(temp.path(), body.into_data_stream(), limit, || too_large(limit)).await?;
    if actual != sha256 {
        return Err(AppError::Invalid(format!(
            "checksum mismatch: the body's SHA-256 is {actual}, the {} header said {sha256}; the upload was corrupted, send it again",
            portal_protocol::worker::SHA256_HEADER
        )));
    }
    let path = temp.0.clone();
    let inspection = tokio::task::spawn_blocking(move || inspect::inspect(&path))
        .await
        .map_err(|e| AppError::Internal(e.into()))?
        .map_err(|why| AppError::Invalid(format!("this is not an acceptable recording: {why}")))?;
    let mut new = catalogue_entry(robot, id, sha256, bytes, &inspection)?;
    check_split(app.store, robot, &new, &inspection.metadata).await?;
    if new.source.is_take() {
        attach_operator(app.store, robot, &mut new, &inspection.metadata).await?;
    }
    review::on_ingest(app.store, &mut new, inspection.quality.clone()).await?;

    // The video is derived before the episode is catalogued, so a trial's result never points
    // at a recording whose video is still missing. A recording without usable camera images is
    // still accepted (its QA says so); it just has no video.
    let path = temp.0.clone();
    let video = tokio::task::spawn_blocking(move || portal_media::mp4_from_mcap(&path)).await.map_err(|e| AppError::Internal(e.into()))?;
    match video {
        Ok((mp4, info)) => {
            let key = video_key(robot.id, id, sha256);
            app.blobs.put(&key, mp4.into()).await.map_err(|e| AppError::Internal(e.into()))?;
            new.video_key = Some(key);
            new.video = Some(serde_json::to_string(&info).expect("video info serialises"));
        }
        Err(why) => tracing::warn!(episode = id, error = %why, "no video for this recording"),
    }

    spool::store(app.blobs, temp, &new.blob_key).await?;
    let keys: Vec<String> = [Some(new.blob_key.clone()), new.video_key.clone()].into_iter().flatten().collect();
    match app.store.insert_episode(new).await {
        Ok((episode, duplicate)) => Ok((receipt(&episode, duplicate), !duplicate)),
        Err(e) => {
            // A concurrent upload of a different file under the same id won; ours must go.
            for key in keys {
                let _ = app.blobs.delete(&key).await;
            }
            Err(e.into())
        }
    }
}

fn video_key(robot_id: i64, id: &str, sha256: &str) -> String {
    format!("videos/{robot_id}/{id}-{}.mp4", &sha256[..16])
}

fn too_large(limit: u64) -> AppError {
    AppError::PayloadTooLarge(format!("recordings may be at most {limit} bytes (max_episode_bytes)"))
}

fn receipt(e: &Episode, duplicate: bool) -> EpisodeReceipt {
    EpisodeReceipt { id: e.id.clone(), sha256: e.sha256.clone(), bytes: e.bytes as u64, duplicate }
}

/// Held-out conditions stay held out (TOTO §3.4): a recording at a test location, object or
/// material is accepted only as the recording of an evaluation trial this robot is running
/// under those very conditions. Nothing else (demonstrations, teleoperation, replays) can
/// carry one into the catalogue and from there into a dataset release.
async fn check_split(store: &dyn portal_store::Store, robot: &Robot, new: &NewEpisode, meta: &EpisodeMetadata) -> AppResult<()> {
    let task: portal_protocol::Task = new.task.parse().map_err(AppError::Invalid)?;
    let Some(why) = portal_sim::split::of(task).held_out_reason(&new.target, &new.material, &new.location) else { return Ok(()) };
    // Whatever the recording calls itself, only a trial this robot is running under these
    // very conditions vouches for it.
    let trial = match meta.trial_id() {
        Some(id) => store.trial(id).await?,
        None => None,
    };
    let its_trial = trial.is_some_and(|t| {
        t.state == portal_protocol::TrialState::Running
            && t.robot_id == Some(robot.id)
            && t.target == new.target
            && t.material == new.material
            && t.location == new.location
    });
    if its_trial {
        Ok(())
    } else {
        Err(AppError::Invalid(format!("{why}: only the recording of an evaluation trial this robot is running may use it")))
    }
}

/// A teleoperated take names the console session it was recorded in; the operator is taken
/// from that session (never from the file), which must be this robot's.
async fn attach_operator(store: &dyn portal_store::Store, robot: &Robot, new: &mut NewEpisode, meta: &EpisodeMetadata) -> AppResult<()> {
    let session = match meta.text(keys::TELEOP_SESSION).filter(|s| s.len() <= 64) {
        Some(id) => store.teleop_session(id).await?,
        None => None,
    };
    let session = session.filter(|s| s.robot_id == robot.id).ok_or_else(|| {
        AppError::Invalid("a teleoperated recording must name a console session of this robot in its `teleop_session` metadata".into())
    })?;
    new.operator_id = Some(session.user_id);
    new.notes = crate::teleop::clean_notes(meta.get(keys::NOTES).unwrap_or_default());
    // One session, one collection: its first take fixes what it collects.
    let this = collection_of(meta);
    let session_collects = store.claim_session_collection(&session.id, &this).await?;
    if session_collects != this {
        return Err(AppError::SessionMixed(format!(
            "this take was recorded as {this}, but its console session collects {session_collects}; takes of one session are never mixed: open a new console session for it"
        )));
    }
    Ok(())
}

/// What a take was collected as: the four things a dataset needs the same across its
/// episodes (LeRobot refuses to resume a dataset when any differs).
fn collection_of(meta: &EpisodeMetadata) -> String {
    let text =
        |k| meta.get(k).map(|v| portal_protocol::text::printable(v, 100)).filter(|v| !v.is_empty()).unwrap_or_else(|| "unknown".into());
    format!(
        "task {}, cell class {}, cameras {}, {} Hz",
        text(keys::TASK),
        text(keys::CELL_CLASS),
        text(keys::CAMERAS),
        meta.control_hz().map(|h| h.to_string()).unwrap_or_else(|| "unknown".into())
    )
}

/// The catalogue row for a recording, from its `episode` metadata; refuses recordings whose
/// metadata is missing what the catalogue needs or names a task the robot does not run.
fn catalogue_entry(robot: &Robot, id: &str, sha256: &str, bytes: u64, ins: &inspect::Inspection) -> AppResult<NewEpisode> {
    let meta = &ins.metadata;
    let text = |key: &str| -> AppResult<String> {
        let v = meta.text(key).unwrap_or_default();
        if v.is_empty() || v.len() > 200 || v.chars().any(char::is_control) {
            return Err(AppError::Invalid(format!("the episode metadata needs a `{key}` of 1 to 200 printable characters")));
        }
        Ok(v.to_owned())
    };
    let number = |key: &str| -> AppResult<Option<f64>> {
        match meta.text(key) {
            None => Ok(None),
            Some(v) => v
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .map(Some)
                .ok_or_else(|| AppError::Invalid(format!("the episode metadata `{key}` must be a number"))),
        }
    };
    let task = text(keys::TASK)?;
    if !task.parse().is_ok_and(|t| robot.runs(t)) {
        return Err(AppError::Invalid(format!("this robot is not registered for task {task}")));
    }
    let source: EpisodeSource = text(keys::SOURCE)?
        .parse()
        .map_err(|_| AppError::Invalid("the episode metadata `source` must be expert, policy, teleop or replay".into()))?;
    let success = match meta.text(keys::SUCCESS) {
        Some("true") => Some(true),
        Some("false") => Some(false),
        None => None,
        Some(_) => return Err(AppError::Invalid("the episode metadata `success` must be true or false".into())),
    };
    let seed = match meta.get(keys::SEED) {
        None => None,
        Some(s) => {
            Some(s.trim().parse::<u64>().map_err(|_| AppError::Invalid("the episode metadata `seed` must be a whole number".into()))? as i64)
        }
    };
    let count = |key: &str| -> AppResult<i64> { Ok(number(key)?.unwrap_or(0.0).clamp(0.0, 1e12) as i64) };
    let steps = count(keys::STEPS)?;
    let mut problems = ins.problems.clone();
    let states = ins.messages_on(&Topic::JointStates) as i64;
    if steps > 0 && (states - steps).abs() > 1 {
        problems.push(format!("{states} joint states for {steps} control steps"));
    }
    Ok(NewEpisode {
        id: id.to_owned(),
        robot_id: robot.id,
        task,
        source,
        actor: text(keys::ACTOR)?,
        target: text(keys::TARGET)?,
        material: text(keys::MATERIAL)?,
        location: text(keys::LOCATION)?,
        seed,
        reward_g: number(keys::REWARD_G)?,
        success,
        duration_ms: (number(keys::DURATION_S)?.unwrap_or(0.0).clamp(0.0, 1e9) * 1000.0) as i64,
        steps,
        frames: count(keys::FRAMES)?,
        bytes: bytes as i64,
        sha256: sha256.to_owned(),
        blob_key: blob_key(robot.id, id, sha256),
        qa_status: if problems.is_empty() { QaStatus::Passed } else { QaStatus::Failed },
        qa_detail: problems.join("; "),
        metadata: serde_json::to_string(meta).expect("string maps serialise"),
        video_key: None,
        video: None,
        operator_id: None,
        notes: String::new(),
        motion_ms: ins.wear.motion_ms(),
        gripper_cycles: ins.wear.gripper_cycles as i64,
        // Given by `review::on_ingest` once the operator and the catalogue are known.
        review: portal_protocol::ReviewState::NeedsReview,
        review_detail: String::new(),
        quality: "{}".into(),
    })
}
