//! Which physics a simulated board shows (`docs/leaderboard.md`, Boards and physics): its
//! current one, that of its newest recorded result, unless a request names an archived one;
//! and every physics board of the class, as the page and the API list them.

use std::sync::Arc;

use portal_protocol::CellClass;
use portal_protocol::api::PhysicsInfo;
use portal_store::{BoardPhysics, PhysicsBoard, PhysicsBoards};

/// `?physics=` for the entries finished before physics was recorded.
pub const UNRECORDED: &str = "unrecorded";

/// The physics a board of `cell_class` shows unless asked for another: a simulated board's
/// newest result's (so a new simulator starts a new, empty board and the old one is archived),
/// the entries from before physics was recorded while none is, every entry of a real class.
pub fn current(cell_class: &CellClass, boards: &PhysicsBoards) -> BoardPhysics {
    match &boards.current {
        _ if !cell_class.is_sim() => BoardPhysics::Any,
        Some((fingerprint, _)) => BoardPhysics::Of(fingerprint.clone()),
        None => BoardPhysics::Unrecorded,
    }
}

fn of(b: &PhysicsBoard) -> BoardPhysics {
    match &b.physics {
        Some(f) => BoardPhysics::Of(f.clone()),
        None => BoardPhysics::Unrecorded,
    }
}

/// The physics board a request shows, among the class's.
pub struct Choice {
    pub physics: BoardPhysics,
    pub current: BoardPhysics,
    sim: bool,
    boards: Arc<PhysicsBoards>,
}

impl Choice {
    /// The board `asked` (`?physics=`) names, or the current one; `None` when there is no
    /// such board (a real class has only its one board).
    pub fn new(cell_class: &CellClass, boards: Arc<PhysicsBoards>, asked: Option<&str>) -> Option<Choice> {
        let current = current(cell_class, &boards);
        let physics = match asked.map(str::trim) {
            None | Some("") => current.clone(),
            Some(_) if !cell_class.is_sim() => return None,
            Some(UNRECORDED) => BoardPhysics::Unrecorded,
            Some(p) => BoardPhysics::Of(p.to_owned()),
        };
        let known = physics == current || boards.boards.iter().any(|b| of(b) == physics);
        known.then(|| Choice { physics, current, sim: cell_class.is_sim(), boards })
    }

    /// It shows another physics than the board's current one.
    pub fn archived(&self) -> bool {
        self.physics != self.current
    }

    /// The `?physics=` value that shows `p` (none for the current physics).
    pub fn param(&self, p: &BoardPhysics) -> Option<String> {
        match p {
            _ if *p == self.current => None,
            BoardPhysics::Of(f) => Some(f.clone()),
            BoardPhysics::Unrecorded => Some(UNRECORDED.into()),
            BoardPhysics::Any => None,
        }
    }

    /// The shown physics and every physics board, newest first, each linked by `url` (given
    /// its `?physics=` value); nothing for a real class.
    pub fn listing(&self, url: impl Fn(Option<&str>) -> String) -> (Option<PhysicsInfo>, Vec<PhysicsInfo>) {
        if !self.sim {
            return (None, Vec::new());
        }
        let info = |p: BoardPhysics, simulator: Option<String>, entries: i64| PhysicsInfo {
            fingerprint: match &p {
                BoardPhysics::Of(f) => Some(f.clone()),
                _ => None,
            },
            simulator,
            current: p == self.current,
            entries,
            leaderboard_url: url(self.param(&p).as_deref()),
        };
        let mut all: Vec<(BoardPhysics, PhysicsInfo)> = Vec::new();
        if let Some((f, simulator)) = &self.boards.current
            && !self.boards.boards.iter().any(|b| b.physics.as_deref() == Some(f.as_str()))
        {
            // The current physics before any entry finished under it: its board starts empty.
            let p = BoardPhysics::Of(f.clone());
            all.push((p.clone(), info(p, Some(simulator.clone()), 0)));
        }
        all.extend(self.boards.boards.iter().map(|b| (of(b), info(of(b), b.simulator.clone(), b.entries))));
        let shown = all.iter().find(|(p, _)| *p == self.physics).map(|(_, i)| i.clone());
        // An empty board of entries from before physics was recorded is still a board.
        let shown = shown.or_else(|| (self.physics == BoardPhysics::Unrecorded).then(|| info(BoardPhysics::Unrecorded, None, 0)));
        (shown, all.into_iter().map(|(_, i)| i).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boards(current: Option<&str>, finished: &[(Option<&str>, i64)]) -> Arc<PhysicsBoards> {
        Arc::new(PhysicsBoards {
            current: current.map(|f| (f.to_owned(), "portal-sim 0.2.0".to_owned())),
            boards: finished
                .iter()
                .map(|(p, n)| PhysicsBoard { physics: p.map(str::to_owned), entries: *n, simulator: p.map(|_| "portal-sim 0.1.0".into()) })
                .collect(),
        })
    }

    #[test]
    fn the_current_physics_unless_an_archived_one_is_named() {
        let sim = CellClass::sim_default();
        let b = boards(Some("sha256:b"), &[(Some("sha256:a"), 2), (None, 1)]);
        let url = |p: Option<&str>| p.map_or("live".to_owned(), |p| format!("?physics={p}"));
        let live = Choice::new(&sim, b.clone(), None).unwrap();
        assert_eq!((&live.physics, live.archived()), (&BoardPhysics::Of("sha256:b".into()), false));
        let (shown, all) = live.listing(url);
        assert_eq!(shown.map(|s| (s.entries, s.current)), Some((0, true)), "a new physics starts empty");
        let links: Vec<(Option<String>, String)> = all.into_iter().map(|i| (i.fingerprint, i.leaderboard_url)).collect();
        assert_eq!(
            links,
            [
                (Some("sha256:b".into()), "live".into()),
                (Some("sha256:a".into()), "?physics=sha256:a".into()),
                (None, "?physics=unrecorded".into())
            ]
        );
        let old = Choice::new(&sim, b.clone(), Some("sha256:a")).unwrap();
        assert!(old.archived());
        assert_eq!(old.listing(url).0.map(|s| s.entries), Some(2));
        assert!(Choice::new(&sim, b.clone(), Some(UNRECORDED)).unwrap().archived());
        assert!(Choice::new(&sim, b.clone(), Some("sha256:nope")).is_none());
        // Nothing recorded yet: the entries from before are the board; a real class has one.
        let none = Choice::new(&sim, boards(None, &[]), None).unwrap();
        assert_eq!((&none.physics, none.listing(url).0.map(|s| s.current)), (&BoardPhysics::Unrecorded, Some(true)));
        let real: CellClass = "panda-real".parse().unwrap();
        assert_eq!(Choice::new(&real, b.clone(), None).unwrap().physics, BoardPhysics::Any);
        assert!(Choice::new(&real, b, Some("sha256:a")).is_none());
    }
}
