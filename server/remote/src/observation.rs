//! A cell's observation as a remote policy's contract asks for it, and its reply as actions.

use portal_policy::remote::{ACTION_DIM, Image, RemoteManifest, Resize};
use portal_policy::{Frame, Observation, RemoteTiming};

use crate::msgpack::{NdArray, Value};

/// Images are sent as uint8 `[height, width, 3]` RGB, as openpi's clients send them; joints as
/// float32 `[7]`, the gripper as float32 `[1]`, the prompt as a string, in the manifest's order.
pub fn encode(m: &RemoteManifest, obs: &Observation<'_>) -> Result<Vec<u8>, String> {
    let mut entries = Vec::with_capacity(m.observation.images.len() + 3);
    for (camera, image) in &m.observation.images {
        let frame = obs.frame(camera).map_err(|f| f.to_string())?;
        let pixels = resize(frame, image);
        entries.push((Value::str(&image.key), Value::NdArray(NdArray::u8(vec![image.height as usize, image.width as usize, 3], pixels))));
    }
    entries.push((Value::str(&m.observation.joints.key), Value::NdArray(NdArray::f32(vec![7], &obs.joints))));
    if let Some(g) = &m.observation.gripper {
        entries.push((Value::str(&g.key), Value::NdArray(NdArray::f32(vec![1], &[obs.gripper]))));
    }
    if let Some(p) = &m.observation.prompt {
        entries.push((Value::str(&p.key), Value::str(&p.text)));
    }
    Ok(crate::msgpack::encode(&Value::Map(entries)))
}

/// Nearest-neighbour resizing of an RGB8 frame to the contract's size: stretched, or (`pad`)
/// scaled to fit by openpi's `resize_with_pad` rule and centred on black.
pub fn resize(frame: &Frame<'_>, image: &Image) -> Vec<u8> {
    let (sw, sh) = (frame.width as usize, frame.height as usize);
    let (w, h) = (image.width as usize, image.height as usize);
    let (rw, rh) = match image.resize {
        Resize::Stretch => (w, h),
        Resize::Pad => {
            // openpi: ratio = max(cur_w / w, cur_h / h); resized = int(cur / ratio).
            let ratio = (sw as f64 / w as f64).max(sh as f64 / h as f64);
            (((sw as f64 / ratio) as usize).clamp(1, w), ((sh as f64 / ratio) as usize).clamp(1, h))
        }
    };
    let (x0, y0) = ((w - rw) / 2, (h - rh) / 2);
    let mut out = vec![0u8; w * h * 3];
    if sw == 0 || sh == 0 {
        return out;
    }
    for y in 0..rh {
        let sy = (y * sh / rh).min(sh - 1);
        for x in 0..rw {
            let sx = (x * sw / rw).min(sw - 1);
            let src = (sy * sw + sx) * 3;
            let dst = ((y0 + y) * w + x0 + x) * 3;
            for c in 0..3 {
                out[dst + c] = frame.rgb.get(src + c).copied().unwrap_or(0);
            }
        }
    }
    out
}

/// A reply's actions to execute and the server's own timings.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    /// The first `horizon` of the reply's chunk.
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// openpi's `server_timing.infer_ms` and `policy_timing.infer_ms`.
    pub server_infer_ms: Option<f64>,
    pub policy_infer_ms: Option<f64>,
}

/// The actions to execute and the server's timings; the error names exactly what is wrong
/// with the reply.
pub fn decode(m: &RemoteManifest, reply: &Value) -> Result<Decoded, String> {
    if !matches!(reply, Value::Map(_)) {
        return Err(format!("the reply is {}, not a map", reply.kind()));
    }
    let key = &m.action.key;
    let actions = match reply.get(key) {
        Some(Value::NdArray(a)) => a,
        Some(other) => return Err(format!("{key} is {}, not an array", other.kind())),
        None => return Err(format!("the reply has no {key:?}")),
    };
    let want = m.action_shape();
    if actions.shape != want {
        return Err(format!("{key} has shape {:?}; policy.toml declares {want:?}", actions.shape));
    }
    if actions.dtype.kind != crate::msgpack::Kind::Float {
        return Err(format!("{key} is {}; send floats", actions.dtype));
    }
    let flat = actions.to_f32();
    if let Some(bad) = flat.iter().position(|v| !v.is_finite()) {
        return Err(format!("{key} holds {} at step {}, value {}", flat[bad], bad / ACTION_DIM, bad % ACTION_DIM));
    }
    let executed = flat.chunks_exact(ACTION_DIM).take(m.action.horizon).map(|c| c.try_into().expect("chunks of 8")).collect();
    let timing = |section: &str| reply.get(section).and_then(|t| t.get("infer_ms")).and_then(Value::as_f64).filter(|v| v.is_finite());
    Ok(Decoded { actions: executed, server_infer_ms: timing("server_timing"), policy_infer_ms: timing("policy_timing") })
}

/// The evidence of one query.
pub fn timing(reply: &crate::client::Reply, server: Option<f64>, policy: Option<f64>) -> RemoteTiming {
    RemoteTiming {
        round_trip_ms: reply.round_trip.as_secs_f64() * 1e3,
        server_infer_ms: server,
        policy_infer_ms: policy,
        sent_bytes: reply.sent_bytes,
        received_bytes: reply.received_bytes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::Task;

    fn manifest() -> RemoteManifest {
        let mut m = RemoteManifest::example(Task::Pouring, "ws://h");
        m.observation.prompt = Some(portal_policy::remote::Prompt { key: "prompt".into(), text: "pour".into() });
        m
    }

    #[test]
    fn padding_keeps_the_aspect_ratio_on_black() {
        let rgb: Vec<u8> = (0..4 * 2).flat_map(|_| [200u8, 100, 50]).collect();
        let frame = Frame { camera: "front", rgb: &rgb, width: 4, height: 2 };
        let img = Image { key: "i".into(), width: 4, height: 4, resize: Resize::Pad };
        let out = resize(&frame, &img);
        // A 4×2 frame in a 4×4 image: rows 0 and 3 black, rows 1 and 2 the frame.
        assert!(out[..12].iter().all(|v| *v == 0) && out[36..].iter().all(|v| *v == 0));
        assert_eq!(&out[12..15], &[200, 100, 50]);
        let stretched = resize(&frame, &Image { resize: Resize::Stretch, ..img });
        assert!(stretched.chunks(3).all(|p| p == [200, 100, 50]));
    }

    #[test]
    fn observations_carry_every_declared_key_and_replies_are_checked() {
        let m = manifest();
        let rgb = vec![7u8; 32 * 24 * 3];
        let frames = [Frame { camera: "front", rgb: &rgb, width: 32, height: 24 }];
        let obs = Observation { frames: &frames, joints: [0.5; 7], gripper: 1.0 };
        let v = crate::msgpack::decode(&encode(&m, &obs).unwrap()).unwrap();
        let Some(Value::NdArray(img)) = v.get("observation/image") else { panic!("{v:?}") };
        assert_eq!(img.shape, vec![224, 224, 3]);
        assert_eq!(v.get("prompt"), Some(&Value::str("pour")));
        let Some(Value::NdArray(g)) = v.get("observation/gripper_position") else { panic!() };
        assert_eq!(g.to_f32(), vec![1.0]);

        let reply = |shape: Vec<usize>, values: Vec<f32>| {
            Value::Map(vec![
                (Value::str("actions"), Value::NdArray(NdArray::f32(shape, &values))),
                (Value::str("server_timing"), Value::Map(vec![(Value::str("infer_ms"), Value::F64(3.5))])),
            ])
        };
        let d = decode(&m, &reply(vec![8, 8], vec![0.25; 64])).unwrap();
        assert_eq!((d.actions.len(), d.server_infer_ms, d.policy_infer_ms), (8, Some(3.5), None));
        let e = decode(&m, &reply(vec![10, 7], vec![0.0; 70])).unwrap_err();
        assert_eq!(e, "actions has shape [10, 7]; policy.toml declares [8, 8]");
        let mut nan = vec![0.0; 64];
        nan[11] = f32::NAN;
        assert!(decode(&m, &reply(vec![8, 8], nan)).unwrap_err().contains("NaN at step 1, value 3"));
        assert!(decode(&m, &Value::Map(vec![])).unwrap_err().contains("no \"actions\""));
        assert!(decode(&m, &Value::UInt(3)).unwrap_err().contains("not a map"));
        let mut short = m.clone();
        short.action.horizon = 3;
        assert_eq!(decode(&short, &reply(vec![8, 8], vec![0.0; 64])).unwrap().actions.len(), 3);
    }
}
