//! Loading, checking and running an ONNX policy with tract.

use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

use crate::manifest::{Layout, Manifest};

/// 7 joint targets and the gripper.
pub const ACTION_WIDTH: usize = 8;
/// The Panda's ready pose, used for stub observations.
const STUB_JOINTS: [f32; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

/// A policy ready to run.
pub struct Policy {
    manifest: Manifest,
    plan: Arc<TypedRunnableModel>,
    /// Model input positions of the image and the joints.
    image_at: usize,
    joints_at: usize,
    output_at: usize,
}

/// What validation measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Validation {
    pub latency_ms_median: f64,
    pub latency_ms_max: f64,
    /// The first action predicted for the stub observation.
    pub first_action: [f32; ACTION_WIDTH],
}

fn dims(fact: &InferenceFact) -> Option<Vec<Option<i64>>> {
    fact.shape.rank().concretize()?;
    Some(fact.shape.dims().map(|d| d.concretize().and_then(|d| d.to_i64().ok())).collect())
}

fn show(dims: &[Option<i64>]) -> String {
    let parts: Vec<String> = dims.iter().map(|d| d.map(|d| d.to_string()).unwrap_or_else(|| "?".into())).collect();
    format!("[{}]", parts.join(", "))
}

/// Whether declared dims (unknown ones are free) fit the wanted shape.
fn fits(declared: &[Option<i64>], want: &[usize]) -> bool {
    declared.len() == want.len() && declared.iter().zip(want).all(|(d, w)| d.is_none_or(|d| d == *w as i64))
}

impl Policy {
    /// Parses the model and checks it against the manifest and the task's spaces; errors say
    /// exactly which input or output is wrong.
    pub fn load(manifest: &Manifest, onnx: &[u8]) -> Result<Policy, String> {
        let mut model = tract_onnx::onnx()
            .model_for_read(&mut &onnx[..])
            .map_err(|e| format!("the model is not a readable ONNX file: {}", root_cause(&e)))?;
        let names = |m: &InferenceModel, outlets: &[OutletId]| -> Vec<String> {
            outlets.iter().map(|o| m.outlet_label(*o).map(str::to_owned).unwrap_or_else(|| m.node(o.node).name.clone())).collect()
        };
        let inputs = names(&model, model.input_outlets().map_err(|e| e.to_string())?);
        let outputs = names(&model, model.output_outlets().map_err(|e| e.to_string())?);
        let find = |list: &[String], name: &str, what: &str| {
            list.iter().position(|n| n == name).ok_or_else(|| format!("the model has no {what} named {name:?}; its {what}s are {list:?}"))
        };
        let obs = &manifest.observation;
        let image_at = find(&inputs, &obs.image.input, "input")?;
        let joints_at = find(&inputs, &obs.joints.input, "input")?;
        let output_at = find(&outputs, &manifest.action.output, "output")?;
        if inputs.len() != 2 {
            return Err(format!("the model must take exactly two inputs (image and joints); it takes {inputs:?}"));
        }
        let image_shape = manifest.image_shape();
        let layout = match obs.image.layout {
            Layout::Nchw => "NCHW",
            Layout::Nhwc => "NHWC",
        };
        for (at, want, what) in [
            (image_at, image_shape.to_vec(), format!("{}×{} RGB {layout} image", obs.image.width, obs.image.height)),
            (joints_at, vec![1, 7], "7 joint positions".to_owned()),
        ] {
            let fact = model.input_fact(at).map_err(|e| e.to_string())?;
            if let Some(dt) = fact.datum_type.concretize()
                && dt != f32::datum_type()
            {
                return Err(format!("input {:?} is {dt:?}; policies take float32", inputs[at]));
            }
            if let Some(declared) = dims(fact)
                && !fits(&declared, &want)
            {
                return Err(format!("input {:?} has shape {}; for a {what} it must be {:?}", inputs[at], show(&declared), want));
            }
            model.set_input_fact(at, f32::fact(&want).into()).map_err(|e| e.to_string())?;
        }
        let typed = model.into_optimized().map_err(|e| format!("the model cannot be prepared for these inputs: {}", root_cause(&e)))?;
        let k = manifest.action.chunk;
        let out = typed.output_fact(output_at).map_err(|e| e.to_string())?;
        let shape: Option<Vec<usize>> = out.shape.as_concrete().map(|s| s.to_vec());
        let ok = match shape.as_deref() {
            Some([1, c, ACTION_WIDTH]) => *c == k,
            Some([1, ACTION_WIDTH]) => k == 1,
            _ => false,
        };
        if !ok {
            let got = shape.map(|s| format!("{s:?}")).unwrap_or_else(|| format!("{:?}", out.shape));
            return Err(format!(
                "output {:?} has shape {got}; with action.chunk = {k} it must be [1, {k}, 8] (7 joint targets + gripper per step)",
                manifest.action.output
            ));
        }
        if out.datum_type != f32::datum_type() {
            return Err(format!("output {:?} is {:?}; policies produce float32", manifest.action.output, out.datum_type));
        }
        let plan = typed.into_runnable().map_err(|e| format!("the model cannot be run: {}", root_cause(&e)))?;
        Ok(Policy { manifest: manifest.clone(), plan, image_at, joints_at, output_at })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Resizes an RGB8 frame (nearest neighbour) to the manifest's size and layout, in [0, 1].
    pub fn image_input(&self, rgb: &[u8], width: u32, height: u32) -> Vec<f32> {
        let img = &self.manifest.observation.image;
        let (w, h) = (img.width as usize, img.height as usize);
        let mut out = vec![0f32; w * h * 3];
        for y in 0..h {
            let sy = (y * height as usize / h).min(height as usize - 1);
            for x in 0..w {
                let sx = (x * width as usize / w).min(width as usize - 1);
                let src = (sy * width as usize + sx) * 3;
                for c in 0..3 {
                    let v = rgb.get(src + c).copied().unwrap_or(0) as f32 / 255.0;
                    let at = match img.layout {
                        Layout::Nchw => c * h * w + y * w + x,
                        Layout::Nhwc => (y * w + x) * 3 + c,
                    };
                    out[at] = v;
                }
            }
        }
        out
    }

    /// One query: the next chunk of actions. Fails on non-finite outputs.
    pub fn infer(&self, image: Vec<f32>, joints: [f32; 7]) -> Result<Vec<[f32; ACTION_WIDTH]>, String> {
        let image = tract_ndarray::Array::from_shape_vec(self.manifest.image_shape(), image)
            .map_err(|e| format!("image input: {e}"))?
            .into_tensor();
        let joints = tract_ndarray::Array::from_shape_vec((1, 7), joints.to_vec()).map_err(|e| e.to_string())?.into_tensor();
        let mut inputs: TVec<TValue> = tvec![TValue::from(Tensor::zero::<f32>(&[0]).expect("empty tensor")); 2];
        inputs[self.image_at] = image.into();
        inputs[self.joints_at] = joints.into();
        let outputs = self.plan.run(inputs).map_err(|e| format!("inference failed: {}", root_cause(&e)))?;
        let view = outputs[self.output_at].to_plain_array_view::<f32>().map_err(|e| e.to_string())?;
        let flat: Vec<f32> = view.iter().copied().collect();
        if let Some(bad) = flat.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "the policy produced {} at step {}, value {} of its output",
                flat[bad],
                bad / ACTION_WIDTH,
                bad % ACTION_WIDTH
            ));
        }
        Ok(flat.chunks_exact(ACTION_WIDTH).map(|c| c.try_into().expect("chunks of 8")).collect())
    }

    /// [`validate`] in this process, with no latency budget.
    pub fn validate(&mut self) -> Result<Validation, String> {
        let manifest = self.manifest.clone();
        validate(self, Stub::of(&manifest), f64::INFINITY).map_err(|f| f.to_string())
    }
}

/// The stub observations' frames: one per camera, all of one size.
#[derive(Debug, Clone)]
pub struct Stub {
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
}

impl Stub {
    /// Frames of the size an ONNX policy takes, from the camera it names.
    pub fn of(manifest: &Manifest) -> Stub {
        let img = &manifest.observation.image;
        Stub { cameras: vec![img.camera.clone()], width: img.width, height: img.height }
    }
}

/// TOTO's stub environment: runs the policy (here, or in its limited child process) on stub
/// observations (a mid-grey and a patterned image at the ready pose), checks its outputs, and
/// measures latency where it runs, stopping at the first run slower than `budget_ms`: a policy
/// that is far too slow costs one run, not seven. A run is slow by its wall-clock time and its
/// CPU time both (where that can be read): a busy host stretches the first, not the second.
pub fn validate(policy: &mut dyn crate::Act, stub: Stub, budget_ms: f64) -> Result<Validation, crate::Failure> {
    let (w, h) = (stub.width, stub.height);
    let grey = vec![128u8; (w * h * 3) as usize];
    let pattern: Vec<u8> = (0..w * h * 3).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    let mut times = Vec::new();
    let mut first = None;
    for round in 0..7 {
        let frame = if round % 2 == 0 { &grey } else { &pattern };
        let frames: Vec<crate::Frame<'_>> =
            stub.cameras.iter().map(|camera| crate::Frame { camera, rgb: frame, width: w, height: h }).collect();
        let q = policy.act(&crate::Observation { frames: &frames, joints: STUB_JOINTS, gripper: 1.0 })?;
        let ms = q.latency_ms;
        if ms > budget_ms && q.cpu_ms.is_none_or(|cpu| cpu > budget_ms) {
            let cpu = q.cpu_ms.map(|c| format!(", {c:.0} ms of it on a CPU")).unwrap_or_default();
            let why = format!("inference takes {ms:.0} ms{cpu} (run {} on stub observations); the limit is {budget_ms:.0} ms", round + 1);
            return Err(crate::Failure::Policy(why));
        }
        times.push(ms);
        first.get_or_insert(q.actions[0]);
    }
    times.sort_by(f64::total_cmp);
    Ok(Validation { latency_ms_median: times[times.len() / 2], latency_ms_max: times[times.len() - 1], first_action: first.expect("ran") })
}

fn root_cause(e: &TractError) -> String {
    let mut s = e.to_string();
    if let Some(root) = e.chain().last()
        && root.to_string() != s
    {
        s = format!("{s} ({root})");
    }
    s.chars().take(400).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Act, Failure, Manifest, Query};

    /// Answers every query after `wall_ms`, of which `cpu_ms` computing.
    struct Timed {
        manifest: Manifest,
        wall_ms: f64,
        cpu_ms: Option<f64>,
    }

    impl Act for Timed {
        fn execution(&self) -> crate::Execution {
            crate::Execution::of(&self.manifest)
        }
        fn act(&mut self, _: &crate::Observation<'_>) -> Result<Query, Failure> {
            Ok(Query { actions: vec![[0.0; ACTION_WIDTH]], latency_ms: self.wall_ms, cpu_ms: self.cpu_ms, remote: None })
        }
    }

    #[test]
    fn a_run_is_slow_only_when_the_policy_computed_for_it() {
        let stub = || Stub { cameras: vec!["front".into()], width: 16, height: 16 };
        let timed = |wall_ms, cpu_ms| Timed { manifest: Manifest::example(portal_protocol::Task::Pouring), wall_ms, cpu_ms };
        // Starved by a busy host: slow on the clock, quick on the CPU.
        assert!(validate(&mut timed(600.0, Some(120.0)), stub(), 500.0).is_ok());
        // Computing the whole time, on one thread or several.
        for cpu in [Some(590.0), Some(1100.0), None] {
            let err = validate(&mut timed(600.0, cpu), stub(), 500.0).unwrap_err();
            assert!(matches!(&err, Failure::Policy(why) if why.contains("takes 600 ms") && why.contains("limit is 500 ms")), "{err:?}");
        }
        assert_eq!(validate(&mut timed(40.0, Some(39.0)), stub(), 500.0).unwrap().latency_ms_median, 40.0);
    }
}
