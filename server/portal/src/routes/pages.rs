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
        &["No evaluations have finished yet. Each task's leaderboard appears here once its first \
           submissions have been evaluated on the robot cells."],
    )
}

pub async fn datasets(ctx: RequestContext) -> SectionPage {
    section(&ctx, "Datasets", &["No dataset releases have been published yet."])
}
