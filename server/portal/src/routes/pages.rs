use axum::extract::State;
use axum::response::Redirect;
use portal_protocol::Task;
use portal_web::pages::{HomePage, RobotSummary, TaskSummary};

use crate::app::AppState;
use crate::context::RequestContext;
use crate::error::AppResult;

/// How many leaderboard entries the home page shows per task.
const HOME_TOP: usize = 3;

fn blurb(task: Task) -> (&'static str, &'static str) {
    match task {
        Task::Scooping => (
            "Scooping",
            "Scoop granular material from a source bowl into a target bowl. Reward is the mass in grams that ends up in the target.",
        ),
        Task::Pouring => (
            "Pouring",
            "Pour material from a cup held in the gripper into a target cup. Reward is the mass in grams that lands in the target.",
        ),
    }
}

pub async fn home(State(app): State<AppState>, ctx: RequestContext) -> AppResult<HomePage> {
    let mut tasks = Vec::new();
    for task in Task::ALL {
        let board = app.leaderboards.get(app.store.as_ref(), task.as_str(), &portal_protocol::CellClass::sim_default()).await?;
        let (title, blurb) = blurb(task);
        tasks.push(TaskSummary {
            task: task.as_str(),
            title,
            blurb,
            top: board.all.iter().take(HOME_TOP).map(|e| crate::views::entry_view(e, ctx.user())).collect(),
            entries: board.all.len(),
        });
    }
    let now = portal_store::now_millis();
    let robots = app
        .store
        .robots()
        .await?
        .iter()
        .map(|r| {
            let row = crate::views::robot_row(r, now, app.config.robot_stale_after_ms());
            RobotSummary { name: row.name, kind: row.kind.into(), tasks: row.tasks, status: row.status.to_owned() }
        })
        .collect();
    let published = app.store.releases(false).await?;
    let latest_release =
        crate::views::suggested_release(&published).map(|r| (format!("{} {}", r.name, r.version), crate::views::release_href(r)));
    let starter = app.starter_progress.get().map(|p| p.iter().fold((0, 0), |(d, w), (_, done, wanted)| (d + done, w + wanted)));
    Ok(HomePage { layout: ctx.layout("Home"), tasks, robots, latest_release, starter })
}

/// The first task's board; each board links to the others.
pub async fn leaderboard() -> Redirect {
    Redirect::to(&format!("/leaderboard/{}", Task::ALL[0].as_str()))
}
