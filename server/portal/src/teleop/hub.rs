//! What this server relays for each robot whose worker is connected here: the newest state and
//! camera frame (watch channels: every console reads only the latest, so a slow one skips and
//! never makes the server buffer), the session's events (a small broadcast ring), and which
//! console session currently drives.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use bytes::Bytes;
use tokio::sync::{broadcast, watch};

/// The relay of one robot.
pub struct Feed {
    /// The newest `state` message, encoded for consoles.
    pub state: watch::Sender<Option<Arc<str>>>,
    /// The newest camera frame as it came from the worker (header + JPEG).
    pub frame: watch::Sender<Option<Bytes>>,
    /// Take and notice messages, encoded; a console that lags loses the oldest.
    pub events: broadcast::Sender<Arc<str>>,
    /// The newest command the cell acknowledged (`ack_seq` of its state) and when the state
    /// reached this server: what the driving console times the cell's leg of a round trip by.
    pub acks: watch::Sender<Option<(u64, std::time::Instant)>>,
    /// The driving session's newest state: its step and why the arm holds (`None`: it follows
    /// the operator). What an e-stop watches to see the arm hold before the session ends.
    pub holding: watch::Sender<Option<(u64, Option<portal_protocol::teleop::HoldReason>)>>,
    driver: Mutex<Option<Driver>>,
    /// The submission whose package the driving session's assisted take fetches (the cell's
    /// only way to it: `GET /api/v1/worker/teleop/{session}/package`).
    assist: Mutex<Option<(String, i64)>>,
    /// Consoles open on this robot here, per user id: what [`TeleopHub::admit`] bounds.
    consoles: Mutex<HashMap<i64, usize>>,
}

/// The console session driving the robot from this server.
struct Driver {
    session_id: String,
    /// Told why when the session is ended from elsewhere (taken over, e-stop, worker gone).
    kick: watch::Sender<Option<String>>,
}

impl Feed {
    fn new() -> Self {
        Feed {
            state: watch::channel(None).0,
            frame: watch::channel(None).0,
            events: broadcast::channel(64).0,
            acks: watch::channel(None).0,
            holding: watch::channel(None).0,
            driver: Mutex::new(None),
            assist: Mutex::new(None),
            consoles: Mutex::new(HashMap::new()),
        }
    }

    /// Makes `session_id` the driving session here; the one it replaces is kicked. Returns
    /// the receiver the new session is kicked through.
    pub fn drive(&self, session_id: &str, replaced_because: &str) -> watch::Receiver<Option<String>> {
        let (kick, kicked) = watch::channel(None);
        let old = self.driver.lock().expect("feed lock").replace(Driver { session_id: session_id.into(), kick });
        if let Some(old) = old {
            old.kick.send_replace(Some(replaced_because.into()));
        }
        self.state.send_replace(None);
        self.frame.send_replace(None);
        self.holding.send_replace(None);
        kicked
    }

    /// Ends the driving session if it is `session_id`.
    pub fn release(&self, session_id: &str) {
        let mut driver = self.driver.lock().expect("feed lock");
        if driver.as_ref().is_some_and(|d| d.session_id == session_id) {
            *driver = None;
        }
    }

    /// Lets session `session_id`'s cell fetch `submission`'s package (`None`: nothing).
    pub fn assist_with(&self, session_id: &str, submission: Option<i64>) {
        *self.assist.lock().expect("feed lock") = submission.map(|s| (session_id.to_owned(), s));
    }

    /// The submission session `session_id`'s cell may fetch, while that session drives here.
    pub fn assisted_by(&self, session_id: &str) -> Option<i64> {
        let driving = self.driving().is_some_and(|d| d == session_id);
        self.assist.lock().expect("feed lock").as_ref().filter(|(s, _)| driving && s == session_id).map(|(_, id)| *id)
    }

    pub fn driving(&self) -> Option<String> {
        self.driver.lock().expect("feed lock").as_ref().map(|d| d.session_id.clone())
    }

    /// Ends the driving session from outside (an e-stop, the worker ended it), telling it why.
    pub fn kick(&self, session_id: Option<&str>, why: &str) -> bool {
        let driver = self.driver.lock().expect("feed lock");
        match driver.as_ref() {
            Some(d) if session_id.is_none_or(|s| s == d.session_id) => {
                d.kick.send_replace(Some(why.into()));
                true
            }
            _ => false,
        }
    }

    pub fn announce(&self, message: &portal_protocol::teleop::ToConsole) {
        let _ = self.events.send(message.encode().into());
    }
}

/// How many consoles (driving or watching) one robot serves from this server, in all and to
/// one user: each is a socket and a writer task, and every one gets every camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConsoleLimits {
    pub per_robot: usize,
    pub per_user: usize,
}

impl Default for ConsoleLimits {
    fn default() -> Self {
        ConsoleLimits { per_robot: 200, per_user: 8 }
    }
}

/// A console's place among its robot's consoles, given back when it is dropped.
pub struct ConsoleSlot {
    feed: Arc<Feed>,
    user_id: i64,
}

impl Drop for ConsoleSlot {
    fn drop(&mut self) {
        let mut open = self.feed.consoles.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = open.get_mut(&self.user_id) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.user_id);
            }
        }
    }
}

#[derive(Default)]
pub struct TeleopHub {
    feeds: Mutex<HashMap<i64, Arc<Feed>>>,
    limits: ConsoleLimits,
}

impl TeleopHub {
    pub fn new(limits: ConsoleLimits) -> Self {
        TeleopHub { feeds: Mutex::default(), limits }
    }

    /// A place for one more console of `user_id` on the robot, or why there is none.
    pub fn admit(&self, robot_id: i64, user_id: i64) -> Result<ConsoleSlot, String> {
        let feed = self.feed(robot_id);
        let mut open = feed.consoles.lock().expect("feed lock");
        let all: usize = open.values().sum();
        if all >= self.limits.per_robot {
            return Err(format!("this robot has {all} consoles open, the most it serves; try again when one closes"));
        }
        let mine = open.entry(user_id).or_insert(0);
        if *mine >= self.limits.per_user {
            return Err(format!("you have {mine} consoles open on this robot, the most one user may; close one first"));
        }
        *mine += 1;
        drop(open);
        Ok(ConsoleSlot { feed, user_id })
    }

    pub fn feed(&self, robot_id: i64) -> Arc<Feed> {
        self.feeds.lock().expect("hub lock").entry(robot_id).or_insert_with(|| Arc::new(Feed::new())).clone()
    }

    /// The feed only if one exists (the worker socket asks for every message).
    pub fn existing(&self, robot_id: i64) -> Option<Arc<Feed>> {
        self.feeds.lock().expect("hub lock").get(&robot_id).cloned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consoles_are_bounded_per_robot_and_per_user_and_a_closed_one_frees_its_place() {
        let hub = TeleopHub::new(ConsoleLimits { per_robot: 3, per_user: 2 });
        let a1 = hub.admit(1, 10).ok().unwrap();
        let _a2 = hub.admit(1, 10).ok().unwrap();
        assert!(hub.admit(1, 10).err().unwrap().contains("the most one user may"));
        // Another robot's consoles are counted apart.
        let _other = hub.admit(2, 10).ok().unwrap();
        let _b1 = hub.admit(1, 11).ok().unwrap();
        assert!(hub.admit(1, 12).err().unwrap().contains("3 consoles open, the most it serves"));
        drop(a1);
        let _c1 = hub.admit(1, 12).ok().unwrap();
        assert!(hub.admit(1, 10).err().unwrap().contains("the most it serves"));
    }
}
