//! View models of the episode catalogue and dataset release pages.

use askama::Template;
use askama_web::WebTemplate;

use crate::Layout;
use crate::pages::FormErrors;

/// One release in a list.
#[derive(Debug, Clone)]
pub struct ReleaseRow {
    pub name: String,
    pub version: String,
    pub href: String,
    pub state: String,
    pub license: String,
    pub episodes: u64,
    pub size: String,
    pub tasks: String,
    pub when: String,
    /// "stage: done of total" while building.
    pub progress: String,
    /// The same as numbers, for the page's progress bar.
    pub progress_done: i64,
    pub progress_total: i64,
    pub error: String,
}

/// Demonstrations recorded for the starter release, per task.
#[derive(Debug, Clone)]
pub struct StarterRow {
    pub task: String,
    pub recorded: u32,
    pub wanted: u32,
}

#[derive(Template, WebTemplate)]
#[template(path = "datasets.html")]
pub struct DatasetsPage {
    pub layout: Layout,
    pub releases: Vec<ReleaseRow>,
    /// Builds in progress (admins also see failed ones).
    pub building: Vec<ReleaseRow>,
    pub starter: Vec<StarterRow>,
    /// The starter release's version, while it is being recorded.
    pub starter_version: &'static str,
    /// Where it stands and about how long it has to go.
    pub starter_note: String,
    pub admin: bool,
}

/// TOTO Table 1, one task.
#[derive(Debug, Clone)]
pub struct StatRow {
    pub task: String,
    pub episodes: u64,
    pub train: u64,
    pub validation: u64,
    pub frames: u64,
    pub length: String,
    pub success: String,
    pub reward: String,
    pub sources: String,
    pub materials: String,
    pub locations: String,
    pub targets: String,
    /// "3 takes by 2 operators", or a dash when no person collected any.
    pub takes: String,
    /// What review kept out of the selection ("rejected: 1"), or "none".
    pub left_out: String,
}

#[derive(Debug, Clone)]
pub struct FileRow {
    pub path: String,
    pub href: String,
    pub size: String,
    pub sha256: String,
}

impl FileRow {
    /// The digest's first 12 hex digits: enough to tell files apart on a page (SHA256SUMS and
    /// the manifest carry the whole digest, and the cell's title shows it).
    pub fn short_sha(&self) -> &str {
        self.sha256.get(..12).unwrap_or(&self.sha256)
    }
}

#[derive(Debug, Clone)]
pub struct CardSection {
    pub title: String,
    pub text: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "release.html")]
pub struct ReleasePage {
    pub layout: Layout,
    pub row: ReleaseRow,
    pub published: bool,
    pub sections: Vec<CardSection>,
    pub stats: Vec<StatRow>,
    pub previous: Option<String>,
    pub added: Vec<String>,
    pub removed: Vec<String>,
    pub files: Vec<FileRow>,
    pub manifest_href: String,
    pub sums_href: String,
    pub catalogue_href: String,
    pub validation_percent: u8,
    /// The `curl` line that fetches every file.
    pub download_script: String,
}

/// One episode as the catalogue lists it.
#[derive(Debug, Clone)]
pub struct CatalogueRow {
    pub id: String,
    pub href: String,
    pub when: String,
    pub task: String,
    pub robot: String,
    pub source: String,
    pub actor: String,
    pub conditions: String,
    pub reward: String,
    pub success: &'static str,
    pub duration: String,
    pub size: String,
    pub qa_status: String,
    pub qa_detail: String,
    /// `accepted`, `rejected` or `needs_review`, how people read it, and why.
    pub review: &'static str,
    pub review_label: &'static str,
    pub review_detail: String,
    pub has_video: bool,
}

/// The catalogue filter form's current values (blank: not filtered).
#[derive(Debug, Clone, Default)]
pub struct CatalogueFilters {
    pub task: String,
    pub cell_class: String,
    pub robot: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub source: String,
    pub success: String,
    pub reward_min: String,
    pub reward_max: String,
    pub steps_min: String,
    pub steps_max: String,
    pub actor: String,
    pub qa: String,
    pub review: String,
    pub from: String,
    pub to: String,
    pub release: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "episodes.html")]
pub struct CataloguePage {
    pub layout: Layout,
    pub filters: CatalogueFilters,
    pub tasks: Vec<&'static str>,
    pub sources: Vec<&'static str>,
    pub episodes: Vec<CatalogueRow>,
    pub next_href: Option<String>,
    pub admin: bool,
    /// What the viewer sees ("every episode", "released episodes and your takes", ...).
    pub scope: &'static str,
}

#[derive(Template, WebTemplate)]
#[template(path = "episode.html")]
pub struct EpisodePage {
    pub layout: Layout,
    pub row: CatalogueRow,
    pub metadata: Vec<(String, String)>,
    pub sha256: String,
    pub admin: bool,
}

/// The release form's values, kept when it comes back with errors.
#[derive(Debug, Clone, Default)]
pub struct ReleaseFormValues {
    pub name: String,
    pub version: String,
    pub license: String,
    pub sections: Vec<(&'static str, &'static str, String)>,
    pub filters: CatalogueFilters,
    pub only_included: bool,
    pub include: String,
    pub exclude: String,
    pub validation_percent: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "admin/datasets.html")]
pub struct AdminDatasetsPage {
    pub layout: Layout,
    pub releases: Vec<ReleaseRow>,
    pub form: ReleaseFormValues,
    pub errors: FormErrors,
    pub tasks: Vec<&'static str>,
    pub sources: Vec<&'static str>,
}

/// One episode in the review queue.
#[derive(Debug, Clone)]
pub struct ReviewQueueRow {
    pub id: String,
    pub short: String,
    pub href: String,
    pub task: String,
    pub source: String,
    pub when: String,
    pub reason: String,
    pub current: bool,
}

/// One quality metric of the episode under review; `flagged` when it is out of bounds.
#[derive(Debug, Clone)]
pub struct ReviewMetric {
    pub label: &'static str,
    pub value: String,
    pub bound: String,
    pub flagged: bool,
}

/// The command trace: one polyline per joint, in a `width` × `height` plot.
#[derive(Debug, Clone)]
pub struct ReviewTrace {
    pub joints: Vec<(usize, String)>,
    pub width: f64,
    pub height: f64,
    pub span: String,
}

#[derive(Debug, Clone)]
pub struct ReviewItem {
    pub row: CatalogueRow,
    pub review: &'static str,
    pub review_label: &'static str,
    pub review_detail: String,
    /// Who decided last and when, or that ingest did.
    pub reviewed: String,
    pub operator: String,
    pub notes: String,
    pub metrics: Vec<ReviewMetric>,
    pub trace: Option<ReviewTrace>,
    /// Why there is no trace.
    pub trace_note: String,
}

/// `/admin/review`: the queue of one review state and the episode being reviewed.
#[derive(Template, WebTemplate)]
#[template(path = "admin/review.html")]
pub struct ReviewPage {
    pub layout: Layout,
    /// (value, label, selected)
    pub states: Vec<(&'static str, &'static str, bool)>,
    pub tasks: Vec<(&'static str, bool)>,
    pub state: &'static str,
    pub state_label: &'static str,
    pub task: String,
    pub queue: Vec<ReviewQueueRow>,
    pub item: Option<ReviewItem>,
    pub prev_href: String,
    pub next_href: String,
    /// The episode shown after a decision on this one.
    pub next_id: String,
    /// Where the page is (`/admin/review`, or `/review` for an operator's reviewer) and where
    /// its decisions go (`…/{id}/review` under this).
    pub base: &'static str,
    pub decide_base: &'static str,
    pub admin: bool,
}
