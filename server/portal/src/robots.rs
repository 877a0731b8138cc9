//! Robot registry rules: names, tasks, robot tokens.

use portal_protocol::worker::ROBOT_TOKEN_PREFIX;
use portal_protocol::{CellClass, Task};
use portal_store::{AuditActor, NewRobot, Robot, Store};

use crate::auth::secrets;
use crate::error::AppError;

pub const MAX_ROBOT_NAME: usize = 64;

/// Lower-case letters, digits, `-`, `_` and `.`: names appear in URLs, logs and file names.
pub fn clean_robot_name(raw: &str) -> Result<String, String> {
    let name = raw.trim().to_lowercase();
    if name.is_empty() {
        return Err("give the robot a name, e.g. panda-1".into());
    }
    if name.len() > MAX_ROBOT_NAME {
        return Err(format!("a robot name has at most {MAX_ROBOT_NAME} characters"));
    }
    if !name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || "-_.".contains(c)) {
        return Err("a robot name uses only letters, digits, -, _ and .".into());
    }
    Ok(name)
}

/// Lower-case letters, digits and `-`: the type names the robot's cell class.
pub fn clean_robot_type(raw: &str) -> Result<String, String> {
    let t = raw.trim().to_ascii_lowercase();
    if t.is_empty() || t.len() > 59 || !t.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-') {
        return Err("a robot type is 1 to 59 lower-case letters, digits and -, e.g. panda".into());
    }
    Ok(t)
}

/// At least one known task, each once.
pub fn parse_tasks<S: AsRef<str>>(raw: &[S]) -> Result<Vec<Task>, String> {
    let mut tasks: Vec<Task> = Vec::new();
    for t in raw {
        let task: Task = t.as_ref().trim().parse()?;
        if !tasks.contains(&task) {
            tasks.push(task);
        }
    }
    if tasks.is_empty() {
        return Err("choose at least one task the robot can run".into());
    }
    tasks.sort();
    Ok(tasks)
}

fn new_token() -> (String, String, String) {
    let secret = secrets::random_token(ROBOT_TOKEN_PREFIX);
    let prefix = secret.chars().take(ROBOT_TOKEN_PREFIX.len() + 6).collect();
    (secrets::fingerprint(&secret), prefix, secret)
}

/// Registers a robot cell; returns it with its token (shown once, stored hashed).
pub async fn register(
    store: &dyn Store,
    actor: AuditActor,
    name: &str,
    robot_type: &str,
    sim: bool,
    tasks: &[String],
) -> Result<(Robot, String), AppError> {
    let name = clean_robot_name(name).map_err(AppError::Invalid)?;
    let tasks = parse_tasks(tasks).map_err(AppError::Invalid)?;
    let robot_type = clean_robot_type(robot_type).map_err(AppError::Invalid)?;
    let cell_class = CellClass::of(&robot_type, sim).map_err(|e| AppError::Invalid(format!("robot type: {e}")))?;
    let (token_hash, token_prefix, secret) = new_token();
    let robot = store.create_robot(NewRobot { name, robot_type, sim, cell_class, tasks, token_hash, token_prefix }, actor).await?;
    Ok((robot, secret))
}

/// Issues a new token; the old one stops working and its connection is dropped.
pub async fn rotate_token(store: &dyn Store, actor: AuditActor, id: i64) -> Result<(Robot, String), AppError> {
    let (token_hash, token_prefix, secret) = new_token();
    let robot = store.rotate_robot_token(actor, id, &token_hash, &token_prefix).await?;
    Ok((robot, secret))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_tasks() {
        assert_eq!(clean_robot_name(" Panda-1 ").unwrap(), "panda-1");
        assert!(clean_robot_name("").is_err());
        assert!(clean_robot_name("has space").is_err());
        assert!(clean_robot_name("<b>").is_err());
        assert!(clean_robot_name(&"a".repeat(65)).is_err());
        assert_eq!(parse_tasks(&["pouring", "scooping", "pouring"]).unwrap(), [Task::Scooping, Task::Pouring]);
        assert!(parse_tasks::<&str>(&[]).is_err());
        assert!(parse_tasks(&["juggling"]).is_err());
    }
}
