//! One view model per page. Each derives its template; the portal's handlers fill them.

use askama::Template;
use askama_web::WebTemplate;

use crate::Layout;
use crate::missing;

/// Validation messages keyed by form field, shown next to the field.
#[derive(Debug, Clone, Default)]
pub struct FormErrors(pub Vec<(&'static str, String)>);

impl FormErrors {
    pub fn add(&mut self, field: &'static str, message: impl Into<String>) {
        self.0.push((field, message.into()));
    }
    pub fn get(&self, field: &str) -> Option<&str> {
        self.0.iter().find(|(f, _)| *f == field).map(|(_, m)| m.as_str())
    }
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "home.html")]
pub struct HomePage {
    pub layout: Layout,
    pub tasks: Vec<TaskSummary>,
    pub robots: Vec<RobotSummary>,
    /// The newest published release: (name and version, address).
    pub latest_release: Option<(String, String)>,
    /// While the starter release is recorded: demonstrations recorded and wanted, all tasks.
    pub starter: Option<(u32, u32)>,
}

#[derive(Template, WebTemplate)]
#[template(path = "login.html")]
pub struct LoginPage {
    pub layout: Layout,
    pub email: String,
    /// Where to go after signing in (a local path).
    pub next: String,
    pub error: Option<String>,
}

#[derive(Template, WebTemplate)]
#[template(path = "signup.html")]
pub struct SignupPage {
    pub layout: Layout,
    pub email: String,
    pub display_name: String,
    pub errors: FormErrors,
}

#[derive(Debug, Clone)]
pub struct TokenRow {
    pub id: i64,
    pub name: String,
    pub prefix: String,
    pub created: String,
    pub last_used: String,
    pub expires: String,
    /// `active`, `revoked` or `expired`.
    pub status: &'static str,
    /// It still works: its owner may revoke it.
    pub active: bool,
}

/// A secret just issued (an API or robot token): the only time it is ever shown.
#[derive(Debug, Clone)]
pub struct OneTimeSecret {
    pub heading: String,
    /// What to do with it, shown after the warning; may be empty.
    pub hint: String,
    pub secret: String,
    /// The `id` of the input holding it (for the copy button and for tests).
    pub element_id: &'static str,
    pub label: &'static str,
}

impl OneTimeSecret {
    pub fn api_token(name: &str, secret: String) -> Self {
        OneTimeSecret {
            heading: format!("New token “{name}”."),
            hint: String::new(),
            secret,
            element_id: "new-token-secret",
            label: "New API token",
        }
    }

    pub fn robot_token(robot: &str, secret: String) -> Self {
        OneTimeSecret {
            heading: format!("Token for robot “{robot}”."),
            hint: "Start the worker with portal worker --server URL --token TOKEN.".into(),
            secret,
            element_id: "robot-token-secret",
            label: "Robot token",
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "account.html")]
pub struct AccountPage {
    pub layout: Layout,
    pub email: String,
    pub display_name: String,
    pub role: String,
    pub member_since: String,
    pub tokens: Vec<TokenRow>,
    pub secret_once: Option<OneTimeSecret>,
    pub token_name: String,
    pub token_expires_days: String,
    /// How the user is told that their work is done.
    pub notify_email: bool,
    pub notify_webhook: String,
    /// The portal sends e-mail (it has an SMTP server).
    pub email_available: bool,
    pub errors: FormErrors,
}

#[derive(Debug, Clone)]
pub struct UserRow {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    pub role: String,
    pub disabled: bool,
    pub created: String,
    pub is_self: bool,
    /// An operator or admin, whose takes may get reviewers.
    pub records_takes: bool,
    /// The e-mails of who reviews their takes, comma-separated.
    pub reviewers: String,
}

#[derive(Debug, Clone)]
pub struct AuditRow {
    pub when: String,
    pub actor: String,
    pub action: String,
    pub target: String,
    pub detail: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/index.html")]
pub struct AdminHomePage {
    pub layout: Layout,
    pub users_total: usize,
    pub admins: usize,
    pub operators: usize,
    pub disabled: usize,
    pub recent: Vec<AuditRow>,
    /// Robots taken out of service by a failed self-check (or an admin), needing attention.
    pub alerts: Vec<RobotRow>,
    /// Trials waiting for a cell and running now.
    pub queued: i64,
    pub running: i64,
    /// "since 07:12 UTC (34 min)", or empty when nothing waits.
    pub oldest_waiting: String,
    /// Robots per status, e.g. ("idle", 3), every status with at least one.
    pub robots_by_status: Vec<(String, usize)>,
    /// Every robot with its last self-check: (row, "passed 2026-12-17 07:00 UTC", passed).
    pub robots: Vec<(RobotRow, String, bool)>,
    /// In the last 24 hours.
    pub policy_failures: i64,
    pub robot_faults: i64,
    /// Quarantines in the last 24 hours: (robot id, robot name, when, why).
    pub quarantines: Vec<(i64, String, String, String)>,
    /// Cells whose canary runs are failing, running or due: (robot id, robot name, standing, what).
    pub canaries: Vec<(i64, String, &'static str, String)>,
    pub uploads: Vec<UploadRow>,
}

/// A recent upload on the admin dashboard.
#[derive(Debug, Clone)]
pub struct UploadRow {
    pub id: i64,
    pub name: String,
    pub owner: String,
    pub task: String,
    pub state: String,
    pub created: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/users.html")]
pub struct AdminUsersPage {
    pub layout: Layout,
    pub users: Vec<UserRow>,
    pub roles: Vec<&'static str>,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/audit.html")]
pub struct AdminAuditPage {
    pub layout: Layout,
    pub entries: Vec<AuditRow>,
}

#[derive(Template, WebTemplate)]
#[template(path = "error.html")]
pub struct ErrorPage {
    pub layout: Layout,
    pub status: u16,
    pub heading: String,
    pub message: String,
}

#[derive(Debug, Clone)]
pub struct RobotRow {
    pub id: i64,
    pub name: String,
    pub robot_type: String,
    /// `sim` or `real`, as shown.
    pub kind: &'static str,
    pub sim: bool,
    pub tasks: String,
    /// offline, idle, busy, quarantined, maintenance, teleop.
    pub status: &'static str,
    pub quarantined: bool,
    /// evaluation, teleop or maintenance.
    pub mode: &'static str,
    pub teleop: bool,
    /// Every mode an admin may set, and whether it is the robot's: (mode, current).
    pub modes: Vec<(&'static str, bool)>,
    pub last_seen: String,
    pub cameras: String,
    pub token_prefix: String,
    pub agent: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "robots.html")]
pub struct RobotsPage {
    pub layout: Layout,
    pub robots: Vec<RobotRow>,
}

#[derive(Debug, Clone)]
pub struct TaskChoice {
    pub name: &'static str,
    pub checked: bool,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/robots.html")]
pub struct AdminRobotsPage {
    pub layout: Layout,
    pub robots: Vec<RobotRow>,
    pub secret_once: Option<OneTimeSecret>,
    pub name: String,
    pub robot_type: String,
    pub sim: bool,
    pub tasks: Vec<TaskChoice>,
    pub errors: FormErrors,
}

#[derive(Debug, Clone)]
pub struct EventRow {
    pub when: String,
    pub kind: String,
    pub detail: String,
}

#[derive(Debug, Clone)]
pub struct EpisodeRow {
    pub id: String,
    pub when: String,
    pub source: String,
    pub actor: String,
    pub conditions: String,
    pub reward: String,
    pub success: &'static str,
    pub duration: String,
    pub size: String,
    pub qa: String,
    /// The trial's submission, for an evaluation recording.
    pub submission: Option<i64>,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/robot.html")]
pub struct AdminRobotPage {
    pub layout: Layout,
    pub robot: RobotRow,
    pub last_self_check: String,
    /// Wear and use so far: (what, how much).
    pub wear: Vec<(&'static str, String)>,
    /// Its canary runs: the reference policy (`None` when the cell has none), the newest
    /// blocks first, the chart of the last ones (oldest left) and the trials they marked.
    pub canary_policy: Option<String>,
    pub canaries: Vec<CanaryRow>,
    pub canary_chart: CanaryChart,
    pub marked: Vec<MarkedTrialRow>,
    pub events: Vec<EventRow>,
    pub episodes: Vec<EpisodeRow>,
    /// The newest episodes, and the next page of older ones.
    pub episodes_first_href: Option<String>,
    pub episodes_older_href: Option<String>,
    pub secret_once: Option<OneTimeSecret>,
}

#[derive(Debug, Clone)]
pub struct SubmissionRow {
    pub id: i64,
    pub name: String,
    pub task: String,
    pub state: String,
    pub created: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "submit.html")]
pub struct SubmitPage {
    pub layout: Layout,
    pub tasks: Vec<&'static str>,
    /// Open cell classes, the simulated default first, with the tasks they take.
    pub cell_classes: Vec<(String, String)>,
    pub max_package_mib: u64,
    /// What is left of the submitter's limits; `None` for admins (exempt).
    pub quota: Option<String>,
    /// Why a submission cannot be made now (a limit reached): the form's button is off and says
    /// so; the dry run stays available.
    pub blocked: Option<String>,
    pub submissions: Vec<SubmissionRow>,
}

#[derive(Debug, Clone)]
pub struct TrialRow {
    pub id: i64,
    pub position: i64,
    pub split: String,
    pub conditions: String,
    pub state: String,
    /// What ended the trial early or failed it (`collision`, `policy_error`, …), or "—".
    pub cause: String,
    pub cause_detail: String,
    pub reward: String,
    pub success: &'static str,
    pub duration: String,
    pub inference: String,
    pub attempts: i64,
    pub video_url: Option<String>,
    pub video_caption: String,
    /// The robot that ran it failed its next canary block.
    pub reverify: bool,
}

/// One group of trials that the same software produced: the same robot, cell software,
/// worker and server builds, grid and policy (the seed and recording differ per trial).
#[derive(Debug, Clone, PartialEq)]
pub struct ProducedByRow {
    /// Trial numbers as the table counts them, in ranges: "1–12, 14".
    pub trials: String,
    pub robot: String,
    pub cell_class: String,
    /// `simulator portal-sim 0.1.0` or `driver franka 2.3`.
    pub software: String,
    /// The physics fingerprint, or the driver's calibration hash.
    pub identity_label: &'static str,
    pub identity: String,
    pub worker: String,
    pub server: String,
    pub grid: String,
    pub policy: String,
}

impl ProducedByRow {
    /// The groups of `trials` that have a provenance record, in order of their first trial.
    pub fn rows(trials: &[portal_protocol::api::TrialStatus]) -> Vec<ProducedByRow> {
        use portal_protocol::provenance::CellSoftware;
        let mut rows: Vec<(ProducedByRow, Vec<i64>)> = Vec::new();
        for t in trials {
            let Some(p) = &t.provenance else { continue };
            let (kind, identity_label, identity) = match &p.software {
                CellSoftware::Simulator { fingerprint, .. } => ("simulator", "physics", fingerprint.clone()),
                CellSoftware::Driver { calibration, .. } => ("driver", "calibration", calibration.clone()),
            };
            let row = ProducedByRow {
                trials: String::new(),
                robot: p.robot.clone(),
                cell_class: p.cell_class.clone(),
                software: format!("{kind} {}", p.software.label()),
                identity_label,
                identity,
                worker: p.worker.short(),
                server: p.server.short(),
                grid: format!("v{}", p.grid_version),
                policy: p.policy.clone(),
            };
            match rows.iter_mut().find(|(r, _)| *r == row) {
                Some((_, positions)) => positions.push(t.position + 1),
                None => rows.push((row, vec![t.position + 1])),
            }
        }
        rows.into_iter().map(|(row, positions)| ProducedByRow { trials: ranges(&positions), ..row }).collect()
    }
}

/// `[1, 2, 3, 5]` as "1–3, 5".
fn ranges(sorted: &[i64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < sorted.len() {
        let start = sorted[i];
        while i + 1 < sorted.len() && sorted[i + 1] == sorted[i] + 1 {
            i += 1;
        }
        out.push(if sorted[i] == start { start.to_string() } else { format!("{start}–{}", sorted[i]) });
        i += 1;
    }
    out.join(", ")
}

/// What the player says about a trial: its conditions, reward and outcome, then the video
/// ("Trial 5 · train · bowl · beans · front-left · seed 4 — 23.4 g, success. H.264 · …").
pub fn trial_caption(t: &portal_protocol::api::TrialStatus) -> String {
    let outcome = match t.success {
        Some(true) => "success".to_owned(),
        Some(false) => "no success".to_owned(),
        None => t.state.clone(),
    };
    let reward = t.reward_g.map(|r| format!("{r:.1} g")).unwrap_or_else(|| "no reward".into());
    let what = format!(
        "Trial {} · {} · {} · {} · {} · seed {} — {reward}, {outcome}",
        t.position + 1,
        t.split,
        t.target,
        t.material,
        t.location,
        t.seed
    );
    match &t.video {
        Some(v) => format!("{what}. {}", video_caption(v)),
        None => what,
    }
}

/// "H.264 · 320×240 · 10 fps · 12.0 s · camera front".
pub fn video_caption(v: &portal_protocol::api::VideoInfo) -> String {
    format!(
        "{} · {}×{} · {} fps · {:.1} s · camera {}",
        v.codec.to_uppercase().replace("H264", "H.264"),
        v.width,
        v.height,
        v.fps,
        v.duration_s,
        v.camera
    )
}

/// One factor value of a breakdown (TOTO Fig. 4): mean reward and success with intervals.
#[derive(Debug, Clone)]
pub struct BreakdownRow {
    pub factor: String,
    pub value: String,
    /// The first row of its factor (the template starts a group there).
    pub first: bool,
    pub trials: u32,
    pub reward: String,
    pub reward_ci: String,
    pub success: String,
    pub success_ci: String,
}

impl BreakdownRow {
    pub fn rows(breakdown: &[portal_protocol::api::FactorStats]) -> Vec<BreakdownRow> {
        breakdown
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let s = &f.stats;
                BreakdownRow {
                    factor: f.factor.clone(),
                    value: f.value.clone(),
                    first: i == 0 || breakdown[i - 1].factor != f.factor,
                    trials: s.trials,
                    reward: s.reward_mean.map(|m| format!("{m:.1} g")).unwrap_or_else(missing),
                    reward_ci: match (s.reward_ci_low, s.reward_ci_high) {
                        (Some(l), Some(h)) => format!("{l:.1}–{h:.1} g"),
                        _ => missing(),
                    },
                    success: s.success_rate.map(|r| format!("{:.0} % ({}/{})", r * 100.0, s.successes, s.trials)).unwrap_or_else(missing),
                    success_ci: match (s.success_ci_low, s.success_ci_high) {
                        (Some(l), Some(h)) => format!("{:.0}–{:.0} %", l * 100.0, h * 100.0),
                        _ => missing(),
                    },
                }
            })
            .collect()
    }
}

/// The first entries of a board side by side, by condition factor (TOTO Fig. 4).
#[derive(Debug, Clone, Default)]
pub struct BoardBreakdown {
    /// Column heads: rank label and name.
    pub entries: Vec<String>,
    pub rows: Vec<BoardBreakdownRow>,
}

#[derive(Debug, Clone)]
pub struct BoardBreakdownRow {
    pub factor: String,
    pub value: String,
    pub first: bool,
    /// Per entry: the cell's text and its intervals (a tooltip).
    pub cells: Vec<(String, String)>,
}

impl BoardBreakdown {
    /// `entries`: (column head, that entry's breakdown), all over the same grid.
    pub fn new(entries: Vec<(String, Vec<portal_protocol::api::FactorStats>)>) -> Self {
        let Some((_, first)) = entries.first() else { return Self::default() };
        let rows = first
            .iter()
            .enumerate()
            .map(|(i, f)| BoardBreakdownRow {
                factor: f.factor.clone(),
                value: f.value.clone(),
                first: i == 0 || first[i - 1].factor != f.factor,
                cells: entries
                    .iter()
                    .map(|(_, b)| match b.iter().find(|x| x.factor == f.factor && x.value == f.value).map(|x| &x.stats) {
                        Some(s) if s.trials > 0 => (
                            format!(
                                "{} · {}",
                                s.reward_mean.map(|m| format!("{m:.1} g")).unwrap_or_else(missing),
                                s.success_rate.map(|r| format!("{:.0} %", r * 100.0)).unwrap_or_else(missing)
                            ),
                            format!(
                                "{} trials; reward 95 % CI {}; success 95 % CI {}",
                                s.trials,
                                match (s.reward_ci_low, s.reward_ci_high) {
                                    (Some(l), Some(h)) => format!("{l:.1}–{h:.1} g"),
                                    _ => missing(),
                                },
                                match (s.success_ci_low, s.success_ci_high) {
                                    (Some(l), Some(h)) => format!("{:.0}–{:.0} %", l * 100.0, h * 100.0),
                                    _ => missing(),
                                }
                            ),
                        ),
                        _ => (missing(), String::new()),
                    })
                    .collect(),
            })
            .collect();
        BoardBreakdown { entries: entries.into_iter().map(|(head, _)| head).collect(), rows }
    }
}

/// One line of a submission's aggregates.
#[derive(Debug, Clone)]
pub struct StatsRow {
    pub label: &'static str,
    pub trials: u32,
    pub reward: String,
    pub success: String,
    pub ci: String,
}

impl StatsRow {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        label: &'static str,
        trials: u32,
        mean: Option<f64>,
        std: Option<f64>,
        successes: u32,
        rate: Option<f64>,
        lo: Option<f64>,
        hi: Option<f64>,
    ) -> Self {
        StatsRow {
            label,
            trials,
            reward: match (mean, std) {
                (Some(m), Some(s)) => format!("{m:.1} ± {s:.1} g"),
                _ => missing(),
            },
            success: rate.map(|r| format!("{:.1} % ({successes}/{trials})", r * 100.0)).unwrap_or_else(missing),
            ci: match (lo, hi) {
                (Some(l), Some(h)) => format!("{:.1}–{:.1} %", l * 100.0, h * 100.0),
                _ => missing(),
            },
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "submission.html")]
pub struct SubmissionPage {
    pub layout: Layout,
    /// The grid pairs each target with one material: the breakdown says their rows repeat.
    pub breakdown_paired: bool,
    /// Grams in the target above which a trial counts as a success.
    pub success_threshold_g: f32,
    pub id: i64,
    /// Trials whose robot failed its next canary block (`docs/scheduling.md`, Canary runs).
    pub needs_reverify: usize,
    /// This is a robot's canary block: on no board.
    pub canary_robot: Option<i64>,
    pub name: String,
    pub task: String,
    pub cell_class: String,
    /// The leaderboard of the submission's task and cell class.
    pub board_href: String,
    pub method: String,
    pub representation: String,
    pub description: String,
    pub paper_url: String,
    pub code_url: String,
    pub shown_as: String,
    pub offline: String,
    pub may_cancel: bool,
    /// Why its trials do not start until its owner resumes it, in words (`docs/remote-policies.md`).
    pub paused: Option<String>,
    /// Its owner may resume it (paused because its policy was unreachable).
    pub may_resume: bool,
    /// A remote policy's kind and endpoint in words; `None` for ONNX packages and baselines.
    pub remote: Option<String>,
    /// Public, private or withdrawn, in words.
    pub visibility: String,
    /// The viewer may take this finished public entry off the board.
    pub may_withdraw: bool,
    pub results: Vec<StatsRow>,
    /// By split, location, target and material.
    pub breakdown: Vec<BreakdownRow>,
    /// Other entries of the same board the viewer may compare this one with: (id, label).
    pub compare_with: Vec<(i64, String)>,
    pub state: String,
    pub active: bool,
    pub queue: String,
    pub inference: String,
    pub created: String,
    pub trials: Vec<TrialRow>,
    /// What produced the trials' results, grouped.
    pub produced_by: Vec<ProducedByRow>,
    /// An exact re-run: the submission it re-runs, and once compared, the verdict and why.
    pub rerun_of: Option<i64>,
    pub rerun_verdict: Option<(String, String)>,
    /// The viewer (an admin) may queue an exact re-run of this finished simulated submission.
    pub may_rerun: bool,
    /// An admin may re-evaluate it on the current physics; the entry it re-evaluates and the
    /// one that re-evaluates it.
    pub may_reevaluate: bool,
    pub reevaluation_of: Option<i64>,
    pub reevaluated_as: Option<i64>,
    /// Its exact re-runs (admins): (id, state or verdict).
    pub reruns: Vec<(i64, String)>,
}

#[derive(Debug, Clone)]
pub struct QueueTrialRow {
    pub id: i64,
    pub position: i64,
    /// The reward, when it has one.
    pub result: String,
    pub state: String,
    pub robot: String,
    pub attempts: i64,
    pub error: String,
    /// It ended (not cancelled): an admin may run it again.
    pub requeueable: bool,
}

#[derive(Debug, Clone)]
pub struct QueueRow {
    pub id: i64,
    pub name: String,
    pub owner: String,
    pub task: String,
    pub state: String,
    pub priority: i64,
    pub active: bool,
    pub progress: String,
    pub created: String,
    pub trials: Vec<QueueTrialRow>,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/queue.html")]
pub struct AdminQueuePage {
    pub layout: Layout,
    pub submissions: Vec<QueueRow>,
    /// Every submission, not only active ones.
    pub all: bool,
    /// The task filter ("" for every task), the tasks to choose from, and the owner filter.
    pub task: String,
    pub tasks: Vec<&'static str>,
    pub owner: String,
    pub first_page: bool,
    pub first_href: String,
    pub next_href: Option<String>,
}

/// Asks before a re-run overwrites a trial's result.
#[derive(Template, WebTemplate)]
#[template(path = "admin/requeue.html")]
pub struct RequeueConfirmPage {
    pub layout: Layout,
    pub trial_id: i64,
    /// 1-based.
    pub position: i64,
    pub submission_id: i64,
    pub submission: String,
    pub conditions: String,
    /// What the re-run overwrites, in words.
    pub lost: Vec<String>,
}

#[derive(Debug, Clone)]
pub struct GridRow {
    pub position: i64,
    pub split: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/grid.html")]
pub struct AdminGridPage {
    pub layout: Layout,
    pub grids: Vec<(String, Vec<GridRow>)>,
}

#[derive(Debug, Clone)]
pub struct BoardRow {
    pub task: String,
    pub cell_class: String,
    /// Registered robots of the class that run the task.
    pub cells: usize,
    pub opened: String,
    pub href: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/boards.html")]
pub struct AdminBoardsPage {
    pub layout: Layout,
    pub boards: Vec<BoardRow>,
    pub tasks: Vec<&'static str>,
    /// Cell classes of registered robots.
    pub classes: Vec<String>,
}

/// One marker of the leaderboard chart: success rate at `x`, its CI from `lo` to `hi`.
#[derive(Debug, Clone)]
pub struct ChartMark {
    /// `mark-reward`, `mark-train` or `mark-test`: its shape and colour.
    pub class: &'static str,
    pub x: String,
    pub lo: String,
    pub hi: String,
    pub y: String,
    pub title: String,
}

#[derive(Debug, Clone)]
pub struct ChartRow {
    pub label: String,
    pub label_y: String,
    pub band_y: String,
    pub shaded: bool,
    pub marks: Vec<ChartMark>,
}

/// Geometry of the server-rendered SVG chart (numbers preformatted).
#[derive(Debug, Clone)]
pub struct LeaderboardChart {
    /// The SVG's element id prefix (a page may hold the wide and the compact chart).
    pub id: &'static str,
    /// `end` when labels stand left of their lines, `start` when above them.
    pub label_anchor: &'static str,
    pub row_h: String,
    pub task: String,
    /// `reward` or `success`.
    pub kind: &'static str,
    pub title: String,
    /// Where the empty chart's message goes.
    pub empty_y: String,
    pub width: String,
    pub height: String,
    pub plot_x0: String,
    pub plot_x1: String,
    pub plot_top: String,
    pub plot_bottom: String,
    pub axis_label_y: String,
    pub label_x: String,
    pub ticks: Vec<(String, String)>,
    pub rows: Vec<ChartRow>,
}

/// The chart on its own, as `image/svg+xml`.
#[derive(Template)]
#[template(path = "chart.svg")]
pub struct ChartSvg {
    pub chart: LeaderboardChart,
    pub standalone: bool,
}

#[derive(Debug, Clone)]
pub struct LeaderboardEntry {
    pub rank: u32,
    /// Shares its rank with the entry above (statistically indistinguishable).
    pub tied: bool,
    pub paired_p: String,
    pub name: String,
    /// The submission page, when the viewer may open it.
    pub link: Option<String>,
    pub method: String,
    pub representation: String,
    pub submitter: String,
    pub anonymous: bool,
    pub baseline: bool,
    /// Ranked on its owner's and admins' boards only.
    pub private: bool,
    /// When its owner withdrew it (admins see withdrawn entries).
    pub withdrawn: Option<String>,
    pub reward: String,
    /// The 95 % interval of the mean reward, the quantity the board ranks by.
    pub reward_ci: String,
    pub success: String,
    pub success_ci: String,
    pub train: String,
    pub test: String,
    pub trials: u32,
    pub offline: String,
    pub date: String,
    pub paper_url: Option<String>,
    pub code_url: Option<String>,
}

#[derive(Debug, Clone)]
pub struct SortLink {
    pub label: &'static str,
    pub href: String,
    /// `ascending`, `descending` or `none`, for `aria-sort`.
    pub aria: &'static str,
}

/// A physics board of a simulated class, as the leaderboard names and links it.
#[derive(Debug, Clone)]
pub struct PhysicsView {
    /// e.g. "portal-sim 0.1.0 · physics sha256:…".
    pub label: String,
    pub href: String,
    /// The board's live physics.
    pub current: bool,
    pub entries: i64,
}

#[derive(Template, WebTemplate)]
#[template(path = "leaderboard.html")]
pub struct LeaderboardPage {
    pub layout: Layout,
    /// The grid pairs each target with one material: the breakdown says their rows repeat.
    pub breakdown_paired: bool,
    /// Grams in the target above which a trial counts as a success.
    pub success_threshold_g: f32,
    /// The physics of the entries shown (simulated classes).
    pub physics: Option<PhysicsView>,
    /// Showing an archived physics, not the current one.
    pub archived: bool,
    /// Every physics board of this task and class.
    pub physics_boards: Vec<PhysicsView>,
    pub task: String,
    pub cell_class: String,
    /// e.g. "simulated panda".
    pub cell_class_label: String,
    /// Every open board of the task: (class, label, link, current).
    pub cell_classes: Vec<(String, String, String, bool)>,
    pub tasks: Vec<(&'static str, bool)>,
    pub best: bool,
    pub all_href: String,
    pub best_href: String,
    pub columns: Vec<SortLink>,
    pub rows: Vec<LeaderboardEntry>,
    /// The ranking includes private entries only this viewer sees.
    pub personal: bool,
    /// Withdrawn entries, unranked (admins only; empty for others).
    pub withdrawn: Vec<LeaderboardEntry>,
    /// The first entries shown, by condition factor.
    pub breakdown: BoardBreakdown,
    /// Entries on this page the viewer may open and compare: (id, label).
    pub comparable: Vec<(i64, String)>,
    pub chart: LeaderboardChart,
    /// The same chart laid out for a phone (labels above their lines).
    pub compact_chart: LeaderboardChart,
    /// The same page with the reward (ranking) chart, and with the success chart.
    pub reward_chart_href: String,
    pub success_chart_href: String,
    /// Always false: the chart is inline (the include shares the standalone SVG's template).
    pub standalone: bool,
    pub total: usize,
    pub page: usize,
    pub pages: usize,
    pub prev_href: Option<String>,
    pub next_href: Option<String>,
    pub json_href: String,
    pub csv_href: String,
}

/// The top of one task's leaderboard on the home page.
#[derive(Debug, Clone)]
pub struct TaskSummary {
    pub task: &'static str,
    pub title: &'static str,
    pub blurb: &'static str,
    pub top: Vec<LeaderboardEntry>,
    pub entries: usize,
}

#[derive(Debug, Clone)]
pub struct RobotSummary {
    pub name: String,
    pub kind: String,
    pub tasks: String,
    pub status: String,
}

/// The operator console (`/robots/{id}/teleop`); `static/js/teleop.js` drives it.
#[derive(Template, WebTemplate)]
#[template(path = "teleop.html")]
pub struct TeleopPage {
    pub layout: Layout,
    pub robot: RobotRow,
    /// Ask for the lock taking it from its holder (admins).
    pub take_over: bool,
    /// Training conditions a take may be labelled with.
    pub tasks: Vec<String>,
    pub targets: Vec<String>,
    pub materials: Vec<String>,
    pub locations: Vec<String>,
    /// Why the console cannot drive right now (not in teleop mode, offline), if so.
    pub blocked: Option<String>,
}

/// One teleoperated take in `/teleop/episodes`.
#[derive(Debug, Clone)]
pub struct TeleopEpisodeRow {
    pub id: String,
    pub when: String,
    pub robot: String,
    pub operator: String,
    pub conditions: String,
    pub outcome: String,
    pub success: String,
    pub reward: String,
    pub duration: String,
    pub latency: String,
    pub dropped_frames: String,
    pub qa_status: String,
    pub qa_detail: String,
    /// Whether a release may take it (`accepted`, `rejected`, `needs_review`), and why.
    pub review: &'static str,
    pub review_label: &'static str,
    pub review_detail: String,
    pub notes: String,
    pub has_video: bool,
    pub size: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "teleop_episodes.html")]
pub struct TeleopEpisodesPage {
    pub layout: Layout,
    pub all: bool,
    pub episodes: Vec<TeleopEpisodeRow>,
}

/// One entry of a documentation page's table of contents.
#[derive(Debug, Clone)]
pub struct TocEntry {
    pub level: u8,
    pub text: String,
    pub anchor: String,
}

/// A documentation page (`/docs/{page}`), or the index of them (`/docs`) when `html` is empty.
#[derive(Template, WebTemplate)]
#[template(path = "docs.html")]
pub struct DocsPage {
    pub layout: Layout,
    pub title: String,
    pub toc: Vec<TocEntry>,
    /// Rendered from the project's own Markdown, raw HTML escaped (`portal::docs`).
    pub html: String,
    /// (address, title) of every page, for the index and the side list.
    pub pages: Vec<(String, String)>,
    pub current: String,
}

/// One grid position of a comparison.
#[derive(Debug, Clone)]
pub struct CompareRow {
    pub position: i64,
    pub split: String,
    pub conditions: String,
    pub a: String,
    pub b: String,
    pub difference: String,
    /// `a`, `b`, `tie` or empty (not both counted).
    pub better: String,
}

/// Two entries of one board side by side.
#[derive(Template, WebTemplate)]
#[template(path = "compare.html")]
pub struct ComparePage {
    pub layout: Layout,
    pub task: String,
    pub cell_class: String,
    pub board_href: String,
    pub a_name: String,
    pub b_name: String,
    pub a_href: String,
    pub b_href: String,
    pub a_submitter: String,
    pub b_submitter: String,
    /// All, train and test for each: (label, A, B).
    pub summary: Vec<(&'static str, String, String)>,
    pub a_wins: u32,
    pub b_wins: u32,
    pub ties: u32,
    pub p_value: String,
    pub verdict: String,
    pub rows: Vec<CompareRow>,
    pub json_href: String,
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::api::TrialStatus;
    use portal_protocol::build::Build;
    use portal_protocol::provenance::{CellSoftware, TrialProvenance};

    fn trial(position: i64, robot: &str, fingerprint: Option<&str>) -> TrialStatus {
        let build = Build { version: "0.1.0".into(), commit: "0123456789abcdef0123".into() };
        let provenance = fingerprint.map(|f| TrialProvenance {
            episode_id: format!("e{position}"),
            robot_id: 1,
            robot: robot.into(),
            cell_class: "panda-sim".into(),
            software: CellSoftware::Simulator { name: "portal-sim".into(), version: "0.1.0".into(), fingerprint: f.into() },
            worker: build.clone(),
            server: build.clone(),
            grid_version: 1,
            seed: position,
            policy: "builtin:expert".into(),
            recorded_at: 0,
        });
        let mut t: TrialStatus = serde_json::from_value(serde_json::json!({
            "id": position, "position": position, "state": "finished", "split": "train", "target": "t", "material": "m",
            "location": "l", "seed": position, "reward_g": null, "success": null, "duration_ms": null, "inference_ms": null,
            "attempts": 1, "cause": null, "cause_detail": null, "video_url": null, "video": null
        }))
        .unwrap();
        t.provenance = provenance;
        t
    }

    #[test]
    fn trials_are_grouped_by_what_produced_them_in_ranges() {
        let trials = [
            trial(0, "sim-1", Some("sha256:a")),
            trial(1, "sim-1", Some("sha256:a")),
            trial(2, "sim-2", Some("sha256:a")),
            trial(3, "sim-1", Some("sha256:a")),
            trial(4, "sim-1", Some("sha256:b")),
            trial(5, "sim-1", None),
        ];
        let rows = ProducedByRow::rows(&trials);
        let got: Vec<(&str, &str, &str)> = rows.iter().map(|r| (r.trials.as_str(), r.robot.as_str(), r.identity.as_str())).collect();
        assert_eq!(got, [("1–2, 4", "sim-1", "sha256:a"), ("3", "sim-2", "sha256:a"), ("5", "sim-1", "sha256:b")]);
        assert_eq!(
            (rows[0].software.as_str(), rows[0].worker.as_str(), rows[0].grid.as_str()),
            ("simulator portal-sim 0.1.0", "0.1.0+0123456789ab", "v1")
        );
        assert_eq!(ranges(&[]), "");
    }
}

/// One canary block on a robot's page.
#[derive(Debug, Clone)]
pub struct CanaryRow {
    pub id: i64,
    pub submission_id: i64,
    pub when: String,
    pub reason: String,
    /// `running`, `passed`, `failed` or `cancelled` (also its CSS class).
    pub state: String,
    pub failed: bool,
    /// `exact`, `history` or empty while running.
    pub method: String,
    /// "2 of 3 succeeded, mean 31.20 g", or empty while running.
    pub outcome: String,
    pub detail: String,
    pub marked: i64,
}

/// The chart of a robot's last canary blocks: one bar each, as tall as its mean reward
/// against the tallest, coloured by its state.
#[derive(Debug, Clone, Default)]
pub struct CanaryChart {
    pub width: u32,
    pub height: u32,
    pub bars: Vec<CanaryBar>,
}

#[derive(Debug, Clone)]
pub struct CanaryBar {
    pub x: u32,
    pub y: u32,
    pub height: u32,
    /// `canary-passed`, `canary-failed`, ...
    pub class: String,
    pub title: String,
}

/// A trial a failed canary block marked for re-verification.
#[derive(Debug, Clone)]
pub struct MarkedTrialRow {
    pub trial_id: i64,
    pub submission_id: i64,
    pub position: i64,
    pub finished: String,
    pub outcome: String,
}
