//! The documentation, served in the portal (`/docs`, `/docs/{page}`): the Markdown files of
//! `docs/` compiled into the binary and rendered with pulldown-cmark, so the pages a user
//! reads are the files the project keeps true. Raw HTML in the Markdown is shown as text, never
//! passed through; links between the files become links between the pages, and every heading
//! gets an anchor and an entry in the page's table of contents.

use include_dir::{Dir, include_dir};
use pulldown_cmark::{CowStr, Event, HeadingLevel, Options, Parser, Tag, TagEnd};

static DOCS: Dir<'_> = include_dir!("$CARGO_MANIFEST_DIR/../../docs");

/// One rendered page.
#[derive(Debug, Clone, PartialEq)]
pub struct Page {
    pub name: String,
    pub title: String,
    /// (level 2 or 3, text, anchor)
    pub toc: Vec<(u8, String, String)>,
    pub html: String,
}

/// Every page, rendered once (the files are compiled in and never change), sorted by name.
static PAGES: std::sync::LazyLock<Vec<Page>> = std::sync::LazyLock::new(|| {
    let mut pages: Vec<Page> = DOCS
        .files()
        .filter_map(|f| {
            let name = f.path().to_str()?.strip_suffix(".md")?;
            valid_name(name).then(|| render(name, f.contents_utf8().unwrap_or_default()))
        })
        .collect();
    pages.sort_by(|a, b| a.name.cmp(&b.name));
    pages
});

pub fn pages() -> &'static [Page] {
    &PAGES
}

fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
}

/// The page `name` (a file name without `.md`); `None` for anything that is not one of them.
pub fn page(name: &str) -> Option<&'static Page> {
    PAGES.iter().find(|p| p.name == name)
}

/// The address the Markdown's commands use: a portal started on one's own machine.
pub const EXAMPLE_ADDRESS: &str = "http://127.0.0.1:8080";

/// A rendered page as this portal serves it: its commands name this portal's own address
/// (`public_url`) where the Markdown names [`EXAMPLE_ADDRESS`], so they can be copied as they
/// are.
pub fn with_address(html: &str, public_url: &str) -> String {
    let url = public_url.trim_end_matches('/');
    // Listening on every interface says nothing of the address clients use.
    let unspecified = url::Url::parse(url).ok().and_then(|u| u.host_str().map(|h| h == "0.0.0.0" || h == "[::]")).unwrap_or(true);
    if url == EXAMPLE_ADDRESS || unspecified {
        return html.to_owned();
    }
    let escaped = askama::filters::escape(url, askama::filters::Html).map_or_else(|e| match e {}, |s| s.to_string());
    html.replace(EXAMPLE_ADDRESS, &escaped)
}

/// GitHub's anchor rule, near enough: lower case, spaces to dashes, other punctuation dropped.
pub fn slug(text: &str) -> String {
    text.trim()
        .chars()
        .filter_map(|c| match c {
            c if c.is_alphanumeric() => Some(c.to_ascii_lowercase()),
            ' ' | '-' => Some('-'),
            '_' => Some('_'),
            _ => None,
        })
        .collect()
}

/// A link target in a doc, as a portal address: `other.md#part` → `/docs/other#part`,
/// `../README.md` → `/docs`; anything else stays as written.
fn link(dest: &str) -> String {
    let (path, fragment) = match dest.split_once('#') {
        Some((p, f)) => (p, Some(f)),
        None => (dest, None),
    };
    let with = |base: String| match fragment {
        Some(f) => format!("{base}#{f}"),
        None => base,
    };
    if dest.contains("://") || dest.starts_with('#') || dest.starts_with('/') {
        return dest.to_owned();
    }
    let file = path.trim_start_matches("./").trim_start_matches("docs/");
    match file.strip_suffix(".md") {
        Some("../README") => with("/docs".into()),
        Some(stem) if valid_name(stem) => with(format!("/docs/{stem}")),
        _ => dest.to_owned(),
    }
}

pub fn render(name: &str, markdown: &str) -> Page {
    let options = Options::ENABLE_TABLES | Options::ENABLE_STRIKETHROUGH | Options::ENABLE_HEADING_ATTRIBUTES;
    let mut events: Vec<Event> = Parser::new_ext(markdown, options)
        .map(|e| match e {
            // Shown, never interpreted.
            Event::Html(h) | Event::InlineHtml(h) => Event::Text(h),
            Event::Start(Tag::Link { link_type, dest_url, title, id }) => {
                Event::Start(Tag::Link { link_type, dest_url: CowStr::from(link(&dest_url)), title, id })
            }
            other => other,
        })
        .collect();
    let mut title = name.to_owned();
    let mut toc = Vec::new();
    let mut seen = std::collections::HashMap::<String, usize>::new();
    let mut i = 0;
    while i < events.len() {
        if let Event::Start(Tag::Heading { level, .. }) = &events[i] {
            let level = *level;
            let mut text = String::new();
            let mut j = i + 1;
            while j < events.len() && !matches!(events[j], Event::End(TagEnd::Heading(_))) {
                if let Event::Text(t) | Event::Code(t) = &events[j] {
                    text.push_str(t);
                }
                j += 1;
            }
            let mut anchor = slug(&text);
            let n = seen.entry(anchor.clone()).or_insert(0);
            if *n > 0 {
                anchor = format!("{anchor}-{n}");
            }
            *n += 1;
            match level {
                HeadingLevel::H1 if title == name => title = text.clone(),
                HeadingLevel::H2 => toc.push((2, text.clone(), anchor.clone())),
                HeadingLevel::H3 => toc.push((3, text.clone(), anchor.clone())),
                _ => {}
            }
            if let Event::Start(Tag::Heading { id, .. }) = &mut events[i] {
                *id = Some(CowStr::from(anchor));
            }
            i = j;
        }
        i += 1;
    }
    let mut html = String::new();
    pulldown_cmark::html::push_html(&mut html, events.into_iter());
    Page { name: name.to_owned(), title, toc, html }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn served_commands_name_the_portals_own_address_escaped() {
        let html = "<code>pip install http://127.0.0.1:8080/downloads/portal_client.tar.gz</code>";
        assert_eq!(with_address(html, "http://127.0.0.1:8080/"), html);
        assert_eq!(
            with_address(html, "https://robots.example.org/"),
            "<code>pip install https://robots.example.org/downloads/portal_client.tar.gz</code>"
        );
        let hostile = with_address(html, "https://x.org/a?b=<script>");
        assert!(hostile.contains("https://x.org/a?b=&#60;script&#62;/downloads") && !hostile.contains("<script>"), "{hostile}");
        assert_eq!(with_address(html, "http://0.0.0.0:8080"), html, "no address to copy");
    }

    #[test]
    fn links_anchors_and_raw_html() {
        let p = render(
            "x",
            "# The title\n\n## Offline metric\n\nSee [the split](datasets.md#the-split-rule), [home](../README.md), [web](https://example.org/a.md) and <script>alert(1)</script>.\n\n## Offline metric\n",
        );
        assert_eq!(p.title, "The title");
        assert_eq!(
            p.toc,
            vec![(2, "Offline metric".into(), "offline-metric".into()), (2, "Offline metric".into(), "offline-metric-1".into())]
        );
        assert!(p.html.contains(r#"<h2 id="offline-metric">"#) && p.html.contains(r#"<h2 id="offline-metric-1">"#), "{}", p.html);
        assert!(p.html.contains(r#"href="/docs/datasets#the-split-rule""#) && p.html.contains(r#"href="/docs""#));
        assert!(p.html.contains(r#"href="https://example.org/a.md""#));
        assert!(!p.html.contains("<script>") && p.html.contains("&lt;script&gt;"), "{}", p.html);
    }

    #[test]
    fn every_file_is_a_page_and_nothing_else_is() {
        let names: Vec<&str> = pages().iter().map(|p| p.name.as_str()).collect();
        for wanted in ["architecture", "datasets", "leaderboard", "policy-format", "scheduling"] {
            assert!(names.contains(&wanted), "{wanted} in {names:?}");
            assert!(page(wanted).is_some_and(|p| !p.toc.is_empty()));
        }
        for bad in ["../README", "nope", "", "Datasets", "datasets.md", "a/b"] {
            assert!(page(bad).is_none(), "{bad}");
        }
        assert_eq!(slug("The split rule"), "the-split-rule");
        assert_eq!(slug("Policy upload: 1 GiB against a raw copy"), "policy-upload-1-gib-against-a-raw-copy");
    }
}
