//! The documentation pages.

use portal_web::pages::{DocsPage, TocEntry};

use crate::context::RequestContext;
use crate::docs;
use crate::error::{AppError, AppResult};
use crate::extract::PathParams;

fn all_pages() -> Vec<(String, String)> {
    docs::pages().iter().map(|p| (format!("/docs/{}", p.name), p.title.clone())).collect()
}

pub async fn index(ctx: RequestContext) -> DocsPage {
    DocsPage {
        layout: ctx.layout("Documentation"),
        title: "Documentation".into(),
        toc: vec![],
        html: String::new(),
        pages: all_pages(),
        current: "/docs".into(),
    }
}

pub async fn page(ctx: RequestContext, PathParams(name): PathParams<String>) -> AppResult<DocsPage> {
    let p = docs::page(&name).ok_or_else(|| AppError::NotFound("there is no documentation page of that name; see /docs".into()))?;
    Ok(DocsPage {
        layout: ctx.layout(p.title.clone()),
        toc: p.toc.iter().map(|(level, text, anchor)| TocEntry { level: *level, text: text.clone(), anchor: anchor.clone() }).collect(),
        html: p.html.clone(),
        pages: all_pages(),
        current: format!("/docs/{name}"),
        title: p.title.clone(),
    })
}
