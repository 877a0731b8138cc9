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

pub async fn submit(ctx: RequestContext) -> SectionPage {
    section(
        &ctx,
        "Submit a policy",
        &["Policy submission is not open on this portal yet: no evaluation tasks are configured.",
          "Meanwhile you can create an API token on your account page for the scripts you will submit with."],
    )
}

pub async fn datasets(ctx: RequestContext) -> SectionPage {
    section(&ctx, "Datasets", &["No dataset releases have been published yet."])
}
