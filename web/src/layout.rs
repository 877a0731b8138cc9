use portal_protocol::Role;

/// The signed-in user, as the page chrome shows them.
#[derive(Debug, Clone)]
pub struct Viewer {
    pub id: i64,
    pub display_name: String,
    pub email: String,
    pub role: Role,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlashKind {
    Success,
    Error,
    Info,
}

impl FlashKind {
    pub fn css(self) -> &'static str {
        match self {
            FlashKind::Success => "success",
            FlashKind::Error => "error",
            FlashKind::Info => "info",
        }
    }
}

/// A one-shot message shown on the next page after a redirect.
#[derive(Debug, Clone)]
pub struct Flash {
    pub kind: FlashKind,
    pub text: String,
}

#[derive(Debug, Clone)]
pub struct NavItem {
    pub label: &'static str,
    pub href: &'static str,
    pub active: bool,
}

/// Everything the base template needs, shared by every page.
#[derive(Debug, Clone)]
pub struct Layout {
    pub title: String,
    pub viewer: Option<Viewer>,
    pub nav: Vec<NavItem>,
    pub flash: Option<Flash>,
    /// Token every state-changing form must echo back as `_csrf`.
    pub csrf: String,
}

/// The main navigation: (label, href, least role that sees it; `None` = everyone).
const NAV: [(&str, &str, Option<Role>); 6] = [
    ("Leaderboard", "/leaderboard", None),
    ("Submit", "/submit", Some(Role::Researcher)),
    ("Robots", "/robots", None),
    ("Demonstrations", "/teleop/episodes", Some(Role::Operator)),
    ("Datasets", "/datasets", None),
    ("Admin", "/admin", Some(Role::Admin)),
];

impl Layout {
    pub fn new(title: impl Into<String>, path: &str, viewer: Option<Viewer>, csrf: String) -> Self {
        let role = viewer.as_ref().map(|v| v.role);
        let nav = NAV
            .iter()
            .filter(|(_, _, min)| match (min, role) {
                (None, _) => true,
                (Some(min), Some(r)) => r >= *min,
                (Some(_), None) => false,
            })
            .map(|&(label, href, _)| NavItem { label, href, active: path == href || path.starts_with(&format!("{href}/")) })
            .collect();
        Self { title: title.into(), viewer, nav, flash: None, csrf }
    }

    pub fn with_flash(mut self, flash: Option<Flash>) -> Self {
        self.flash = flash;
        self
    }

    pub fn is_admin(&self) -> bool {
        self.viewer.as_ref().is_some_and(|v| v.role == Role::Admin)
    }

    /// Operators and admins drive robots and record demonstrations.
    pub fn is_operator(&self) -> bool {
        self.viewer.as_ref().is_some_and(|v| v.role >= Role::Operator)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn viewer(role: Role) -> Viewer {
        Viewer { id: 1, display_name: "A".into(), email: "a@example.org".into(), role }
    }

    fn labels(l: &Layout) -> Vec<&str> {
        l.nav.iter().map(|n| n.label).collect()
    }

    #[test]
    fn nav_follows_role() {
        let anon = Layout::new("t", "/", None, String::new());
        assert_eq!(labels(&anon), ["Leaderboard", "Robots", "Datasets"]);
        let r = Layout::new("t", "/robots", Some(viewer(Role::Researcher)), String::new());
        assert_eq!(labels(&r), ["Leaderboard", "Submit", "Robots", "Datasets"]);
        assert!(r.nav.iter().find(|n| n.label == "Robots").unwrap().active);
        let a = Layout::new("t", "/admin/users", Some(viewer(Role::Admin)), String::new());
        assert_eq!(labels(&a).last(), Some(&"Admin"));
        assert!(a.nav.last().unwrap().active);
    }
}
