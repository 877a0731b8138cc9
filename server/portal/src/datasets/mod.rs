//! Dataset releases (SPEC §6, TOTO §3.3): immutable, versioned sets of catalogued episodes that
//! researchers train on offline.
//!
//! A release is asked for with a filter plus manual includes and excludes ([`plan`]), built in
//! the background from the MCAP masters ([`build`]) and published in one store transaction, so
//! an interrupted or failed build leaves no release. Held-out conditions never enter one
//! (TOTO §3.4): an explicit include at a test condition is refused and filter matches at test
//! conditions are left out. The split rule ([`assign_splits`]) is documented in
//! `docs/datasets.md`: stable across versions, otherwise a hash of name and episode id.

pub mod build;
pub mod card;
pub mod catalogue;
pub mod starter;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

use portal_protocol::dataset::{Changelog, DatasetCard, EpisodeQuery, NewRelease, Selection, TaskStats, valid_dataset_name};
use portal_protocol::{DataSplit, EpisodeSource, QaStatus, ReleaseState, ReviewState};
use portal_store::{Episode, NewReleaseRow, Release, ReleaseEpisode, Store, User};
use sha2::{Digest, Sha256};

use crate::error::{AppError, AppResult};

pub const MAX_RELEASE_EPISODES: usize = 20_000;
pub const MAX_CARD_SECTION: usize = 10_000;
pub const MAX_MANUAL_IDS: usize = 10_000;
pub const DEFAULT_VALIDATION_PERCENT: u8 = 20;

/// What a release will hold, in export order: train episodes first, then validation, each by
/// task, then seeded episodes by seed and scene, then the rest by catalogue time, so every
/// split is one contiguous range of LeRobot episode indices.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Shared with the build's export tasks.
    pub episodes: Arc<Vec<(Episode, DataSplit)>>,
    pub tasks: Vec<String>,
    pub fps: u32,
    pub cameras: Vec<String>,
    pub robot_type: String,
    /// The published version this one is compared with (the highest lower version).
    pub previous: Option<Release>,
    /// Task → review state → episodes the filter matched that review kept out.
    pub left_out: BTreeMap<String, BTreeMap<String, u64>>,
}

/// Checks what an admin typed: name, semantic version, SPDX licence, the seven card sections.
pub fn check_request(new: &NewRelease) -> AppResult<(semver::Version, u8)> {
    if !valid_dataset_name(&new.name) {
        return Err(AppError::Invalid(
            "a dataset name is 1 to 64 lowercase letters, digits and dashes, starting with a letter or digit".into(),
        ));
    }
    let version = semver::Version::parse(new.version.trim()).map_err(|e| {
        AppError::Invalid(format!("{:?} is not a semantic version (MAJOR.MINOR.PATCH, e.g. 1.0.0): {e}", truncate(&new.version, 40)))
    })?;
    if version.to_string() != new.version {
        return Err(AppError::Invalid(format!("write the version as {version}")));
    }
    if spdx::Expression::parse(&new.license).is_err() {
        return Err(AppError::Invalid(format!(
            "{:?} is not an SPDX licence identifier or expression (e.g. CC-BY-4.0, MIT OR Apache-2.0)",
            truncate(&new.license, 60)
        )));
    }
    for (title, text) in new.card.sections() {
        if text.trim().is_empty() {
            return Err(AppError::Invalid(format!("the dataset card needs its {title} section (the seven datasheet sections)")));
        }
        if text.len() > MAX_CARD_SECTION {
            return Err(AppError::Invalid(format!("the card's {title} section is longer than {MAX_CARD_SECTION} bytes")));
        }
    }
    let percent = new.validation_percent.unwrap_or(DEFAULT_VALIDATION_PERCENT);
    if !(1..=50).contains(&percent) {
        return Err(AppError::Invalid("validation_percent must be between 1 and 50".into()));
    }
    if new.include.len() > MAX_MANUAL_IDS || new.exclude.len() > MAX_MANUAL_IDS {
        return Err(AppError::Invalid(format!("at most {MAX_MANUAL_IDS} included and {MAX_MANUAL_IDS} excluded episodes")));
    }
    Ok((version, percent))
}

fn truncate(s: &str, n: usize) -> String {
    s.chars().take(n).collect()
}

/// The selection as stored with the release: the filter (if any) without paging and with QA
/// passed, and the sorted, de-duplicated manual lists.
pub fn selection(new: &NewRelease, percent: u8) -> AppResult<Selection> {
    let filter = match new.filter.clone() {
        None => None,
        Some(mut filter) => {
            if filter.qa == Some(QaStatus::Failed) {
                return Err(AppError::Invalid("a release holds only episodes that passed QA".into()));
            }
            if filter.review.is_some_and(|r| r != ReviewState::Accepted) {
                return Err(AppError::Invalid("a release holds only accepted episodes (see the review page)".into()));
            }
            filter.qa = Some(QaStatus::Passed);
            filter.review = Some(ReviewState::Accepted);
            filter.cursor = None;
            filter.limit = None;
            Some(filter)
        }
    };
    let clean = |ids: &[String]| -> AppResult<Vec<String>> {
        let mut out: Vec<String> = ids.iter().map(|s| s.trim().to_ascii_lowercase()).filter(|s| !s.is_empty()).collect();
        if let Some(bad) = out.iter().find(|s| uuid::Uuid::parse_str(s).is_err()) {
            return Err(AppError::Invalid(format!("{:?} is not an episode id", truncate(bad, 40))));
        }
        out.sort();
        out.dedup();
        Ok(out)
    };
    Ok(Selection { filter, include: clean(&new.include)?, exclude: clean(&new.exclude)?, validation_percent: percent })
}

/// The published release of `name` with the highest version below `version`.
pub async fn previous(store: &dyn Store, name: &str, version: &semver::Version) -> AppResult<Option<Release>> {
    let mut best: Option<(semver::Version, Release)> = None;
    for r in store.releases(false).await?.into_iter().filter(|r| r.name == name && r.state == ReleaseState::Published) {
        let Ok(v) = semver::Version::parse(&r.version) else { continue };
        if v < *version && best.as_ref().is_none_or(|(b, _)| v > *b) {
            best = Some((v, r));
        }
    }
    Ok(best.map(|(_, r)| r))
}

/// What `selection` picks from the catalogue now, checked for a release.
pub async fn plan(store: &dyn Store, name: &str, version: &semver::Version, sel: &Selection) -> AppResult<Plan> {
    let excluded: BTreeSet<&str> = sel.exclude.iter().map(String::as_str).collect();
    let mut chosen: BTreeMap<String, Episode> = BTreeMap::new();
    let query =
        |q: &EpisodeQuery, review: ReviewState| EpisodeQuery { limit: Some(catalogue::MAX_PAGE), review: Some(review), ..q.clone() };
    // Filter matches at test conditions are evaluation rollouts, and the offline metric's set
    // is private: neither is ever released.
    let releasable = |e: &Episode| {
        e.task.parse::<portal_protocol::Task>().is_ok_and(|task| {
            portal_sim::split::of(task).held_out_reason(&e.target, &e.material, &e.location).is_none()
                && !crate::results::metric_set::is_held_out(e)
                && !excluded.contains(e.id.as_str())
        })
    };
    let mut left_out: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
    if let Some(q) = &sel.filter {
        let all = portal_store::EpisodeVisibility::All;
        let filter = catalogue::filter_seen_by(store, all, &query(q, ReviewState::Accepted)).await?;
        for e in catalogue::all(store, filter, MAX_RELEASE_EPISODES).await? {
            if releasable(&e) {
                chosen.insert(e.id.clone(), e);
            }
        }
        // What review kept out, for the card.
        // Counted page by page: however many review kept out, the release is not refused.
        for state in [ReviewState::NeedsReview, ReviewState::Rejected] {
            let filter = catalogue::filter_seen_by(store, all, &query(q, state)).await?;
            catalogue::each_page(store, filter, |page| {
                for e in page.iter().filter(|e| releasable(e)) {
                    *left_out.entry(e.task.clone()).or_default().entry(state.as_str().to_owned()).or_default() += 1;
                }
                true
            })
            .await?;
        }
    }
    for id in &sel.include {
        if excluded.contains(id.as_str()) || chosen.contains_key(id) {
            continue;
        }
        let e = store.episode(id).await?.ok_or_else(|| AppError::Invalid(format!("included episode {id} is not in the catalogue")))?;
        let task: portal_protocol::Task = e.task.parse().map_err(AppError::Invalid)?;
        if let Some(why) = portal_sim::split::of(task).held_out_reason(&e.target, &e.material, &e.location) {
            return Err(AppError::Invalid(format!("included episode {id} cannot be released: {why} (TOTO §3.4)")));
        }
        if crate::results::metric_set::is_held_out(&e) {
            return Err(AppError::Invalid(format!(
                "included episode {id} cannot be released: it was recorded for the offline metric's private set, which no release holds"
            )));
        }
        if e.qa_status != QaStatus::Passed {
            return Err(AppError::Invalid(format!("included episode {id} failed QA ({})", e.qa_detail)));
        }
        if e.review != ReviewState::Accepted {
            return Err(AppError::Invalid(format!(
                "included episode {id} is {} ({}); a release takes accepted episodes only",
                e.review.label(),
                e.review_detail
            )));
        }
        chosen.insert(e.id.clone(), e);
    }
    if chosen.is_empty() {
        return Err(AppError::Invalid("the selection is empty: no accepted, QA-passed episode at training conditions matches it".into()));
    }
    if chosen.len() > MAX_RELEASE_EPISODES {
        return Err(AppError::Invalid(format!("a release holds at most {MAX_RELEASE_EPISODES} episodes")));
    }

    // One frame rate and one camera set: the LeRobot layout has one of each per dataset.
    let mut rates = BTreeSet::new();
    let mut camera_sets = BTreeSet::new();
    for e in chosen.values() {
        let meta = crate::episodes::metadata(e);
        let hz = meta.control_hz().filter(|h| *h >= 1.0).unwrap_or(0.0);
        rates.insert(hz.round() as u32);
        camera_sets.insert(meta.get(portal_recording::metadata::CAMERAS).unwrap_or_default().to_owned());
    }
    if rates.len() != 1 || rates.contains(&0) {
        return Err(AppError::Invalid(format!(
            "the selected episodes were recorded at different or unknown control rates ({rates:?} Hz); a release has one"
        )));
    }
    if camera_sets.len() != 1 || camera_sets.contains("") {
        return Err(AppError::Invalid(format!("the selected episodes have different camera sets ({camera_sets:?}); a release has one")));
    }
    let mut robot_types = BTreeSet::new();
    for id in chosen.values().map(|e| e.robot_id).collect::<BTreeSet<_>>() {
        if let Some(r) = store.robot(id).await? {
            robot_types.insert(r.robot_type);
        }
    }

    let previous = previous(store, name, version).await?;
    let earlier: HashMap<String, DataSplit> = match &previous {
        Some(p) => store.release_episodes(p.id).await?.into_iter().map(|e| (e.episode_id, e.split)).collect(),
        None => HashMap::new(),
    };
    let episodes: Vec<Episode> = chosen.into_values().collect();
    let splits = assign_splits(name, sel.validation_percent, &episodes, &earlier);
    let mut ordered: Vec<(Episode, DataSplit)> = episodes.into_iter().zip(splits).collect();
    // Seeded episodes by scene, not by when they were catalogued: the same recordings get the
    // same episode indices on every install.
    let order = |e: &Episode, split: DataSplit| {
        let scene = e.seed.map(|_| split_key(e));
        (split != DataSplit::Train, e.task.clone(), scene.is_none(), e.seed, scene, e.created_at, e.id.clone())
    };
    ordered.sort_by_cached_key(|(e, split)| order(e, *split));
    let tasks: BTreeSet<String> = ordered.iter().map(|(e, _)| e.task.clone()).collect();
    Ok(Plan {
        episodes: Arc::new(ordered),
        tasks: tasks.into_iter().collect(),
        fps: *rates.first().expect("one rate"),
        cameras: camera_sets.first().expect("one set").split(',').map(|c| c.trim().to_owned()).filter(|c| !c.is_empty()).collect(),
        robot_type: robot_types.into_iter().collect::<Vec<_>>().join("+"),
        previous,
        left_out,
    })
}

/// What an episode's split is drawn from: its scene (`task/source/target/material/location/seed`)
/// when it has a seed, so the same recordings split the same way on every install (episode ids
/// are random) and two takes of one scene never land on both sides; its id otherwise.
pub fn split_key(e: &Episode) -> String {
    match e.seed {
        Some(seed) => format!("{}/{}/{}/{}/{}/{seed}", e.task, e.source.as_str(), e.target, e.material, e.location),
        None => e.id.clone(),
    }
}

/// The split hash of an episode in dataset `name`: the first 8 bytes of
/// SHA-256("name/" + [`split_key`]) as a big-endian number, modulo 10 000.
pub fn split_hash(name: &str, e: &Episode) -> u64 {
    let digest = Sha256::digest(format!("{name}/{}", split_key(e)).as_bytes());
    u64::from_be_bytes(digest[..8].try_into().expect("8 bytes")) % 10_000
}

/// The split rule: an episode of the previous version keeps its split; any other is in
/// validation when its [`split_hash`] is below `percent` × 100. A task with two or more
/// episodes gets at least one of each (the lowest hash goes to validation, the highest to
/// train), so every task has an offline-metric set and something to train on.
pub fn assign_splits(name: &str, percent: u8, episodes: &[Episode], earlier: &HashMap<String, DataSplit>) -> Vec<DataSplit> {
    let mut splits: Vec<DataSplit> = episodes
        .iter()
        .map(|e| match earlier.get(&e.id) {
            Some(s) => *s,
            None if split_hash(name, e) < u64::from(percent) * 100 => DataSplit::Validation,
            None => DataSplit::Train,
        })
        .collect();
    let mut by_task: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, e) in episodes.iter().enumerate() {
        by_task.entry(e.task.as_str()).or_default().push(i);
    }
    for members in by_task.values().filter(|m| m.len() >= 2) {
        // Only new episodes move; earlier ones keep their split.
        let movable: Vec<usize> = members.iter().copied().filter(|i| !earlier.contains_key(&episodes[*i].id)).collect();
        let key = |i: &usize| (split_hash(name, &episodes[*i]), split_key(&episodes[*i]), episodes[*i].id.clone());
        for (want, pick_low) in [(DataSplit::Validation, true), (DataSplit::Train, false)] {
            if members.iter().any(|i| splits[*i] == want) {
                continue;
            }
            let pick = if pick_low { movable.iter().min_by_key(|i| key(i)) } else { movable.iter().max_by_key(|i| key(i)) };
            if let Some(i) = pick {
                splits[*i] = want;
            }
        }
    }
    splits
}

/// TOTO Table 1 per task: episodes, split sizes, mean length, success rate, mean reward, and
/// the collection-method, material, location and target breakdowns. `frames` are the LeRobot
/// rows of each episode, by position.
pub fn stats(episodes: &[ReleaseEpisode], frames: &[u64], fps: u32) -> Vec<TaskStats> {
    let mut by_task: BTreeMap<String, TaskStats> = BTreeMap::new();
    let mut outcome: BTreeMap<String, (u64, u64, f64, u64)> = BTreeMap::new();
    for (e, rows) in episodes.iter().zip(frames) {
        let s = by_task.entry(e.task.clone()).or_insert_with(|| TaskStats { task: e.task.clone(), ..Default::default() });
        s.episodes += 1;
        match e.split {
            DataSplit::Train => s.train += 1,
            DataSplit::Validation => s.validation += 1,
        }
        s.frames += rows;
        s.mean_length_steps += e.steps as f64;
        *s.by_source.entry(e.source.to_string()).or_default() += 1;
        *s.by_material.entry(e.material.clone()).or_default() += 1;
        *s.by_location.entry(e.location.clone()).or_default() += 1;
        *s.by_target.entry(e.target.clone()).or_default() += 1;
        let o = outcome.entry(e.task.clone()).or_default();
        if let Some(ok) = e.success {
            o.0 += 1;
            o.1 += u64::from(ok);
        }
        if let Some(g) = e.reward_g {
            o.2 += g;
            o.3 += 1;
        }
    }
    by_task
        .into_values()
        .map(|mut s| {
            let n = s.episodes.max(1) as f64;
            s.mean_length_steps /= n;
            s.mean_length_s = s.mean_length_steps / f64::from(fps.max(1));
            let (judged, succeeded, reward, rewarded) = outcome.get(&s.task).copied().unwrap_or_default();
            s.success_rate = (judged > 0).then(|| succeeded as f64 / judged as f64);
            s.mean_reward_g = (rewarded > 0).then(|| reward / rewarded as f64);
            s
        })
        .collect()
}

/// Adds to each task's statistics who collected its takes and what review kept out.
pub fn collection_stats(stats: &mut [TaskStats], plan: &Plan) {
    for s in stats {
        let takes: Vec<&Episode> = plan
            .episodes
            .iter()
            .map(|(e, _)| e)
            .filter(|e| e.task == s.task && crate::episodes::review::human_collected(e.source))
            .collect();
        s.takes = takes.len() as u64;
        s.operators = takes.iter().filter_map(|e| e.operator_id).collect::<BTreeSet<_>>().len() as u64;
        let assisted: Vec<&&Episode> = takes.iter().filter(|e| e.source == EpisodeSource::Assisted).collect();
        s.assisted_takes = assisted.len() as u64;
        // As ingest counted them from the steps, not as the file says.
        s.interventions = assisted.iter().map(|e| crate::episodes::review::quality(e).intervention_steps.unwrap_or(0)).sum();
        s.left_out_by_review = plan.left_out.get(&s.task).cloned().unwrap_or_default();
    }
}

/// Episodes added and removed against the previous version (by episode id, sorted).
pub fn changelog(previous: Option<(&Release, &[ReleaseEpisode])>, current: &[ReleaseEpisode]) -> Changelog {
    let now: BTreeSet<&str> = current.iter().map(|e| e.episode_id.as_str()).collect();
    let Some((release, before)) = previous else {
        return Changelog { previous: None, added: now.into_iter().map(str::to_owned).collect(), removed: Vec::new() };
    };
    let then: BTreeSet<&str> = before.iter().map(|e| e.episode_id.as_str()).collect();
    Changelog {
        previous: Some(release.version.clone()),
        added: now.difference(&then).map(|s| (*s).to_owned()).collect(),
        removed: then.difference(&now).map(|s| (*s).to_owned()).collect(),
    }
}

/// Starts building the release `new` asks for: checked, planned, recorded as building, and
/// handed to a background builder. Refuses `ReleaseExists` for a name and version that is
/// published or being built.
pub async fn start(builder: &build::Builder, by: Option<&User>, new: NewRelease) -> AppResult<Release> {
    let store = builder.store.as_ref();
    let (version, percent) = check_request(&new)?;
    let selection = selection(&new, percent)?;
    // Answered before planning (which reads the whole selection); `create_release` refuses
    // the same, race-free, for two requests at once.
    if let Some(existing) = store.release(&new.name, &new.version).await? {
        return Err(portal_store::StoreError::ReleaseExists { name: existing.name, version: existing.version }.into());
    }
    let plan = plan(store, &new.name, &version, &selection).await?;
    let row = NewReleaseRow {
        blob_prefix: format!("datasets/{}/{}/{}", new.name, new.version, uuid::Uuid::new_v4().simple()),
        name: new.name,
        version: new.version,
        license: new.license,
        card: serde_json::to_string(&new.card).expect("a card serialises"),
        selection: serde_json::to_string(&selection).expect("a selection serialises"),
        created_by: by.map(|u| u.id),
    };
    let mut release = store.create_release(row).await?;
    // Its size is known now: the page and the answer say "0 of N" from the start.
    let total = plan.episodes.len() as i64;
    if store.release_progress(release.id, "starting", 0, total).await? {
        (release.stage, release.progress_done, release.progress_total) = ("starting".into(), 0, total);
    }
    tracing::info!(release = %release.name, version = %release.version, episodes = plan.episodes.len(), "release build started");
    build::spawn(builder.clone(), release.clone(), plan);
    Ok(release)
}

/// The card as stored with a release.
pub fn card_of(r: &Release) -> DatasetCard {
    serde_json::from_str(&r.card).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::EpisodeSource;

    fn episode(id: &str, task: &str) -> Episode {
        let mut e = portal_store::testing::episode(id, task);
        e.recording.source = EpisodeSource::Expert;
        e.recording.actor = "scripted-expert".into();
        (e.recording.target, e.recording.material, e.recording.location) = ("t".into(), "m".into(), "l".into());
        (e.recording.reward_g, e.recording.success, e.recording.steps) = (Some(10.0), Some(true), 100);
        e.recording.sha256 = "0".repeat(64);
        e
    }

    fn card() -> DatasetCard {
        DatasetCard {
            motivation: "m".into(),
            composition: "c".into(),
            collection_process: "p".into(),
            preprocessing: "r".into(),
            uses: "u".into(),
            distribution: "d".into(),
            maintenance: "k".into(),
        }
    }

    fn request(version: &str, license: &str) -> NewRelease {
        NewRelease {
            name: "toto-sim".into(),
            version: version.into(),
            license: license.into(),
            card: card(),
            filter: Some(Default::default()),
            include: vec![],
            exclude: vec![],
            validation_percent: None,
        }
    }

    #[test]
    fn requests_are_checked() {
        assert_eq!(check_request(&request("1.0.0", "CC-BY-4.0")).unwrap().1, DEFAULT_VALIDATION_PERCENT);
        assert!(check_request(&request("1.0.0", "MIT OR Apache-2.0")).is_ok());
        for v in ["1.0", "v1.0.0", "01.0.0", "", "1.0.0 "] {
            assert!(check_request(&request(v, "MIT")).is_err(), "{v}");
        }
        for l in ["", "not a licence", "GPL-9000"] {
            assert!(check_request(&request("1.0.0", l)).is_err(), "{l}");
        }
        let mut r = request("1.0.0", "MIT");
        r.card.maintenance = " ".into();
        assert!(check_request(&r).unwrap_err().to_string().contains("Maintenance"));
        r = request("1.0.0", "MIT");
        r.validation_percent = Some(0);
        assert!(check_request(&r).is_err());
    }

    #[test]
    fn splits_follow_the_hash_keep_earlier_ones_and_give_each_task_both() {
        let eps: Vec<Episode> = (0..200).map(|i| episode(&format!("00000000-0000-4000-8000-{i:012}"), "pouring")).collect();
        let splits = assign_splits("toto-sim", 20, &eps, &HashMap::new());
        assert_eq!(splits, assign_splits("toto-sim", 20, &eps, &HashMap::new()), "reproducible");
        let validation = splits.iter().filter(|s| **s == DataSplit::Validation).count();
        assert!((20..=60).contains(&validation), "about a fifth: {validation}");
        for (e, s) in eps.iter().zip(&splits) {
            assert_eq!(*s == DataSplit::Validation, split_hash("toto-sim", e) < 2000);
        }
        // An earlier version's split wins over the hash.
        let earlier: HashMap<String, DataSplit> = eps.iter().take(10).map(|e| (e.id.clone(), DataSplit::Validation)).collect();
        let again = assign_splits("toto-sim", 20, &eps, &earlier);
        assert!(again[..10].iter().all(|s| *s == DataSplit::Validation));
        // Two episodes of a task: one of each, whatever the hash says.
        let two =
            [episode("00000000-0000-4000-8000-000000000001", "scooping"), episode("00000000-0000-4000-8000-000000000002", "scooping")];
        let s = assign_splits("x", 1, &two, &HashMap::new());
        assert!(s.contains(&DataSplit::Train) && s.contains(&DataSplit::Validation));
        assert_eq!(assign_splits("x", 50, &two[..1], &HashMap::new()).len(), 1);
    }

    #[test]
    fn seeded_episodes_split_by_their_scene_not_their_random_id() {
        let seeded = |id: &str, seed: i64| {
            let mut e = episode(id, "pouring");
            e.recording.seed = Some(seed);
            e
        };
        // The same scenes recorded on two installs get other ids, and the same splits.
        let a: Vec<Episode> = (0..100).map(|i| seeded(&format!("00000000-0000-4000-8000-{i:012}"), 7_000 + i)).collect();
        let b: Vec<Episode> = (0..100).map(|i| seeded(&format!("00000000-0000-4000-9000-{:012}", 999 - i), 7_000 + i)).collect();
        let splits = assign_splits("toto-sim", 20, &a, &HashMap::new());
        assert_eq!(splits, assign_splits("toto-sim", 20, &b, &HashMap::new()));
        assert!(splits.contains(&DataSplit::Validation) && splits.contains(&DataSplit::Train));
        assert_eq!(split_key(&a[3]), "pouring/expert/t/m/l/7003");
        // Two takes of one scene are on the same side; the scene's conditions are in the key.
        assert_eq!(split_hash("toto-sim", &a[5]), split_hash("toto-sim", &seeded("another-take", 7_005)));
        let mut elsewhere = seeded("x", 7_005);
        elsewhere.recording.location = "other".into();
        assert_ne!(split_key(&elsewhere), split_key(&a[5]));
    }

    #[test]
    fn changelogs_and_stats() {
        let frozen = |id: &str, split, success| ReleaseEpisode {
            position: 0,
            episode_id: id.into(),
            split,
            task: "pouring".into(),
            source: EpisodeSource::Expert,
            target: "cup".into(),
            material: "water".into(),
            location: "left".into(),
            success: Some(success),
            reward_g: Some(4.0),
            steps: 30,
            sha256: String::new(),
        };
        let v1 = vec![frozen("a", DataSplit::Train, true), frozen("b", DataSplit::Validation, false)];
        let v2 = vec![frozen("b", DataSplit::Validation, false), frozen("c", DataSplit::Train, true)];
        let r1 = Release { version: "1.0.0".into(), ..release() };
        let log = changelog(Some((&r1, &v1)), &v2);
        assert_eq!((log.previous.as_deref(), log.added, log.removed), (Some("1.0.0"), vec!["c".to_string()], vec!["a".to_string()]));
        let s = stats(&v1, &[30, 30], 10);
        assert_eq!((s[0].episodes, s[0].train, s[0].validation, s[0].frames), (2, 1, 1, 60));
        assert_eq!((s[0].success_rate, s[0].mean_reward_g, s[0].mean_length_s), (Some(0.5), Some(4.0), 3.0));
        assert_eq!(s[0].by_material.get("water"), Some(&2));

        // Who collected the takes, and what review kept out.
        let take = |id: &str, op: i64| {
            let mut e = episode(id, "pouring");
            e.recording.source = EpisodeSource::Teleop;
            e.recording.operator_id = Some(op);
            (e, DataSplit::Train)
        };
        let plan = Plan {
            episodes: Arc::new(vec![take("t1", 7), take("t2", 7), take("t3", 9), (episode("x", "pouring"), DataSplit::Train)]),
            tasks: vec!["pouring".into()],
            fps: 30,
            cameras: vec!["front".into()],
            robot_type: "panda".into(),
            previous: None,
            left_out: [("pouring".to_owned(), [("rejected".to_owned(), 2)].into_iter().collect())].into_iter().collect(),
        };
        let mut s = stats(&v1, &[30, 30], 10);
        collection_stats(&mut s, &plan);
        assert_eq!((s[0].takes, s[0].operators), (3, 2));
        assert_eq!(card::takes(&s[0]), "3 takes by 2 operators");
        assert_eq!(card::left_out(&s[0]), "rejected: 2");
        // A policy-assisted take counts as a take, with the steps its operator drove.
        let (mut assisted, split) = take("t4", 9);
        assisted.recording.source = EpisodeSource::Assisted;
        assisted.recording.quality = r#"{"intervention_steps":34}"#.into();
        let plan = Plan { episodes: Arc::new(vec![take("t1", 7), (assisted, split)]), ..plan };
        collection_stats(&mut s, &plan);
        assert_eq!((s[0].takes, s[0].assisted_takes, s[0].interventions), (2, 1, 34));
        assert_eq!(card::takes(&s[0]), "2 takes by 2 operators (1 policy-assisted, 34 steps corrected)");
    }

    fn release() -> Release {
        Release {
            id: 1,
            name: "toto-sim".into(),
            version: String::new(),
            state: ReleaseState::Published,
            license: String::new(),
            card: String::new(),
            selection: String::new(),
            blob_prefix: String::new(),
            created_by: None,
            created_at: 0,
            heartbeat_at: 0,
            published_at: None,
            stage: String::new(),
            progress_done: 0,
            progress_total: 0,
            error: String::new(),
            stats: String::new(),
            changelog: None,
            episodes: 0,
            bytes: 0,
        }
    }
}
