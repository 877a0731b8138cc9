use portal_web::pages::{HomePage, SectionPage};

use crate::context::RequestContext;

pub async fn home(ctx: RequestContext) -> HomePage {
    HomePage { layout: ctx.layout("Home") }
}

fn section(ctx: &RequestContext, title: &str, paragraphs: &[&str]) -> SectionPage {
    SectionPage {
        layout: ctx.layout(title),
        heading: title.into(),
        paragraphs: paragraphs.iter().map(|p| p.to_string()).collect(),
    }
}

pub async fn leaderboard(ctx: RequestContext) -> SectionPage {
    section(
        &ctx,
        "Leaderboard",
        &["Leaderboards are not published on this portal yet. Submitted policies are evaluated \
           on the robot cells now: each submission's page shows its 36 trials with rewards as \
           they finish. Ranked results per task, with statistics and videos, come next."],
    )
}

pub async fn datasets(ctx: RequestContext) -> SectionPage {
    section(&ctx, "Datasets", &["No dataset releases have been published yet."])
}
