//! The command trace a reviewer sees beside a take's video: each joint's commanded position
//! over time, scaled to the joint's range and thinned to a few hundred points, as SVG
//! polyline coordinates. Read from the MCAP master with the recording crate.

use std::io::Read;

use portal_recording::{Event, JointCommand, Reader, Topic};
use portal_sim::kinematics::{DOF, LOWER, UPPER};

/// The plot's size in SVG user units.
pub const WIDTH: f64 = 600.0;
pub const HEIGHT: f64 = 140.0;
/// Points drawn per joint at most.
pub const MAX_POINTS: usize = 300;
/// Recordings larger than this are not read for a plot (the page says so).
pub const MAX_BYTES: u64 = 64 << 20;

/// Each joint's polyline (`"x,y x,y …"`) and the span of the take it covers.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    pub joints: [String; DOF],
    pub span_s: f64,
    pub commands: usize,
}

/// The commands of an MCAP recording as a trace; `None` when it has fewer than two.
pub fn of_recording(input: impl Read) -> Result<Option<Trace>, String> {
    let mut reader = Reader::new(input);
    let mut commands: Vec<(u64, [f32; DOF])> = Vec::new();
    while let Some(event) = reader.next().map_err(|e| e.to_string())? {
        if let Event::Message(m) = event
            && *m.topic() == Topic::Command
            && let Some(q) = m.decode::<JointCommand>().ok().and_then(|c| c.joints())
        {
            commands.push((m.log_time, q));
        }
    }
    Ok(plot(&mut commands))
}

/// Scales `commands` (log time, joint targets) into the plot, thinned to [`MAX_POINTS`].
pub fn plot(commands: &mut [(u64, [f32; DOF])]) -> Option<Trace> {
    if commands.len() < 2 {
        return None;
    }
    commands.sort_by_key(|(t, _)| *t);
    let (t0, t1) = (commands[0].0, commands[commands.len() - 1].0);
    let span = (t1 - t0).max(1) as f64;
    let stride = commands.len().div_ceil(MAX_POINTS);
    let mut joints: [String; DOF] = Default::default();
    for (j, line) in joints.iter_mut().enumerate() {
        let (lo, hi) = (f64::from(LOWER[j]), f64::from(UPPER[j]));
        let points: Vec<String> = commands
            .iter()
            .enumerate()
            .filter(|(i, _)| i % stride == 0 || *i == commands.len() - 1)
            .map(|(_, (t, q))| {
                let x = (*t - t0) as f64 / span * WIDTH;
                let y = HEIGHT - ((f64::from(q[j]) - lo) / (hi - lo)).clamp(0.0, 1.0) * HEIGHT;
                format!("{x:.1},{y:.1}")
            })
            .collect();
        *line = points.join(" ");
    }
    Some(Trace { joints, span_s: span / 1e9, commands: commands.len() })
}

/// The trace of a catalogued episode, read from its master in the blob store.
pub async fn load(blobs: &portal_store::BlobStore, e: &portal_store::Episode) -> Result<Option<Trace>, String> {
    if e.bytes as u64 > MAX_BYTES {
        return Err(format!("the recording is over {} MiB; download it to plot it", MAX_BYTES >> 20));
    }
    let bytes = blobs.get(&e.blob_key).await.map_err(|err| {
        tracing::warn!(episode = %e.id, error = %err, "reading a recording for its trace failed");
        "its recording could not be read".to_owned()
    })?;
    tokio::task::spawn_blocking(move || of_recording(std::io::Cursor::new(bytes)))
        .await
        .map_err(|_| "reading the recording failed".to_owned())?
        .map_err(|why| format!("the recording is unreadable ({why})"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joints_scale_to_their_range_and_long_takes_are_thinned() {
        let mut c: Vec<(u64, [f32; DOF])> = vec![(2_000_000_000, UPPER), (0, LOWER)];
        let t = plot(&mut c).unwrap();
        assert_eq!(t.joints[0], format!("0.0,{HEIGHT:.1} {WIDTH:.1},0.0"));
        assert_eq!((t.span_s, t.commands), (2.0, 2));
        let mut long: Vec<(u64, [f32; DOF])> = (0..1000u64).map(|i| (i * 33_000_000, LOWER)).collect();
        let t = plot(&mut long).unwrap();
        let points = t.joints[3].split(' ').count();
        assert!(points <= MAX_POINTS + 1 && points > MAX_POINTS / 2, "{points}");
        assert!(t.joints[3].ends_with(&format!("{WIDTH:.1},{HEIGHT:.1}")), "the last command is drawn");
        assert!(plot(&mut [(0, LOWER)]).is_none());
    }
}
