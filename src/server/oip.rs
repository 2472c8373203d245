//! The Open Inference Protocol (KServe v2) model: named, typed tensors in and out, shared by
//! the REST (JSON and binary tensor extension) and gRPC front ends.
//!
//! Inputs: `FRAMES` UINT8 `[B, n, H, W, 3]` (any H, W; resized), optional `EGO` FP32 `[B, 4]`
//! or `[B, n, 4]` (vx, vy, ax, ay), optional `COMMAND` BYTES `[B]` or `[1]`. Parameters: `task`
//! (plan | reconstruct | predict, default plan), `horizon`, `steps`, `seed`, `render`.

use std::collections::HashMap;

use image::RgbImage;
use serde_json::{json, Value};

use super::engine::{Engine, ModelInfo, Submit};
use super::error::{ApiError, ErrorKind};
use super::input::validated;
use super::sessions::{push, EndReason, Sessions};
use unidwm_core::domain::{DrivingCommand, EgoInput, EgoStatus};
use unidwm_runtime::export::f32_le_bytes;
use unidwm_runtime::pipeline::{FrameGeometry, PlanResponse, PredictResponse, ReconstructResponse};
use unidwm_runtime::request::{
    quote, quote_shape, ModelLimits, PlanRequest, PredictRequest, RawEgo, RawFrame, RawNumber,
    RawOptions, RawRequest, ReconstructRequest, TaskInput, TaskKind,
};

/// The extensions this server implements (OIP server metadata).
pub const EXTENSIONS: &[&str] = &[
    "binary_tensor_data",
    "sequence",
    "model_configuration",
    "statistics",
];
pub const MODEL_VERSION: &str = "1";
pub const PLATFORM: &str = "candle_unidwm";

#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    U8(Vec<u8>),
    F32(Vec<f32>),
    Bytes(Vec<Vec<u8>>),
}

impl Data {
    pub fn len(&self) -> usize {
        match self {
            Data::U8(v) => v.len(),
            Data::F32(v) => v.len(),
            Data::Bytes(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row-major little-endian bytes (BYTES elements with a 4-byte length prefix), as the
    /// binary extension and gRPC raw contents carry them.
    pub fn to_raw(&self) -> Vec<u8> {
        match self {
            Data::U8(v) => v.clone(),
            Data::F32(v) => f32_le_bytes(v),
            Data::Bytes(v) => v
                .iter()
                .flat_map(|b| {
                    (b.len() as u32)
                        .to_le_bytes()
                        .into_iter()
                        .chain(b.iter().copied())
                })
                .collect(),
        }
    }

    /// Parses raw bytes of `count` elements of `datatype`.
    pub fn from_raw(
        name: &str,
        datatype: &str,
        bytes: &[u8],
        count: usize,
    ) -> Result<Data, ApiError> {
        let wrong = |what: String| ApiError::bad_request(name, format!("{name}: {what}"));
        match datatype {
            "UINT8" if bytes.len() == count => Ok(Data::U8(bytes.to_vec())),
            "FP32" if bytes.len() == count * 4 => Ok(Data::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            )),
            "BYTES" => {
                // `count` is the shape's claim: reserve no more than the bytes can hold (each
                // element takes at least its 4-byte length).
                let mut out = Vec::with_capacity(count.min(bytes.len() / 4));
                let mut rest = bytes;
                while rest.len() >= 4 {
                    let n = u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
                    if rest.len() < 4 + n {
                        return Err(wrong("a BYTES element runs past the data".into()));
                    }
                    out.push(rest[4..4 + n].to_vec());
                    rest = &rest[4 + n..];
                }
                if !rest.is_empty() || out.len() != count {
                    return Err(wrong(format!(
                        "{} BYTES elements for a shape of {count}",
                        out.len()
                    )));
                }
                Ok(Data::Bytes(out))
            }
            "UINT8" | "FP32" => Err(wrong(format!(
                "{} bytes of raw data for {count} {datatype} elements",
                bytes.len()
            ))),
            other => Err(wrong(format!("unsupported datatype {other}"))),
        }
    }
}

/// An input tensor, with its data already in its datatype.
#[derive(Clone, Debug)]
pub struct InTensor {
    pub name: String,
    pub datatype: String,
    pub shape: Vec<i64>,
    pub data: Data,
}

#[derive(Clone, Debug, PartialEq)]
pub struct OutTensor {
    pub name: &'static str,
    pub datatype: &'static str,
    pub shape: Vec<usize>,
    pub data: Data,
}

/// A request or tensor parameter value.
#[derive(Clone, Debug, PartialEq)]
pub enum Param {
    Bool(bool),
    Int(i64),
    Str(String),
}

/// `(name, datatype, shape)` with -1 for a variable dimension.
pub type TensorSpec = (&'static str, &'static str, Vec<i64>);

pub fn input_specs() -> Vec<TensorSpec> {
    vec![
        ("FRAMES", "UINT8", vec![-1, -1, -1, -1, 3]),
        ("EGO", "FP32", vec![-1, -1, 4]),
        ("COMMAND", "BYTES", vec![-1]),
    ]
}

/// The outputs; maps are at the size of the request's frames (`H`, `W` = -1).
pub fn output_specs(info: &ModelInfo) -> Vec<TensorSpec> {
    let (h, w) = (-1, -1);
    vec![
        ("TRAJECTORY", "FP32", vec![-1, info.poses as i64, 3]),
        ("DEPTH", "FP32", vec![-1, -1, h, w]),
        ("DEPTH_CONF", "FP32", vec![-1, -1, h, w]),
        ("POINTS", "FP32", vec![-1, -1, h, w, 3]),
        ("POINTS_CONF", "FP32", vec![-1, -1, h, w]),
        ("EGO_POSES", "FP32", vec![-1, -1, 3]),
        ("NEXT_FRAMES", "UINT8", vec![-1, -1, h, w, 3]),
        ("NEXT_DEPTH", "FP32", vec![-1, -1, h, w]),
    ]
}

/// Model metadata as the REST API's JSON.
pub fn metadata_json(info: &ModelInfo, limits: &ModelLimits) -> Value {
    let specs = |v: Vec<TensorSpec>| -> Vec<Value> {
        v.into_iter()
            .map(|(name, datatype, shape)| json!({"name": name, "datatype": datatype, "shape": shape}))
            .collect()
    };
    json!({
        "name": info.name,
        "versions": [MODEL_VERSION],
        "platform": PLATFORM,
        "inputs": specs(input_specs()),
        "outputs": specs(output_specs(info)),
        "parameters": {"preset": info.preset, "trained": info.trained, "source": info.source,
                       "working_size": [info.height, info.width],
                       "max_answer_pixels": limits.max_answer_pixels,
                       "precision": info.precision, "kernel": info.kernel,
                       "kernels": info.kernels},
    })
}

/// 404 unless `name` (and `version`, when given) is the served model.
pub fn check_model(name: &str, version: &str) -> Result<(), ApiError> {
    let known =
        name == super::engine::MODEL_NAME && (version.is_empty() || version == MODEL_VERSION);
    if !known {
        return Err(ApiError::new(
            ErrorKind::NotFound,
            Some("model"),
            format!(
                "unknown model `{}`{} (this server serves `{}` version {MODEL_VERSION})",
                quote(name),
                if version.is_empty() {
                    String::new()
                } else {
                    format!(" version `{}`", quote(version))
                },
                super::engine::MODEL_NAME
            ),
        ));
    }
    Ok(())
}

/// The task (`task` parameter, default plan) and its options (`horizon`, `steps`, `seed`,
/// `render`), as the contract reads them. Other parameters (Triton clients send some) are ignored.
pub(super) fn task_options(
    params: &HashMap<String, Param>,
) -> Result<(TaskKind, RawOptions), ApiError> {
    let task = match params.get("task") {
        None => TaskKind::Plan,
        Some(Param::Str(s)) => TaskKind::parse("task", s)?,
        Some(_) => return Err(ApiError::bad_request("task", "task: expected a string")),
    };
    let number = |key: &str| {
        params.get(key).map(|p| match p {
            Param::Int(v) => RawNumber::Int(*v),
            Param::Str(s) => RawNumber::Text(s.clone()),
            Param::Bool(b) => RawNumber::Other(format!("the boolean {b}")),
        })
    };
    let render = match params.get("render") {
        None => None,
        Some(Param::Str(s)) => Some(s.clone()),
        Some(_) => return Err(ApiError::bad_request("render", "render: expected a string")),
    };
    let options = RawOptions {
        horizon: number("horizon"),
        steps: number("steps"),
        seed: number("seed"),
        include: None,
        render,
    };
    Ok((task, options))
}

/// The element count of a declared shape, refused when a dimension is negative or the product
/// overflows (a shape is the client's claim, never a size to allocate by).
pub fn element_count(name: &str, shape: &[i64]) -> Result<usize, ApiError> {
    shape
        .iter()
        .try_fold(1usize, |acc, d| {
            usize::try_from(*d).ok().and_then(|d| acc.checked_mul(d))
        })
        .ok_or_else(|| {
            ApiError::unprocessable(
                name,
                format!(
                    "{name}: shape {} has a negative dimension or too many elements",
                    quote_shape(shape)
                ),
            )
        })
}

/// The dimensions of a tensor of one of the given ranks, whose element count matches its data.
/// Counts are checked, never trusted: a product that overflows is refused.
fn dims(t: &InTensor, rank: &[usize]) -> Result<Vec<usize>, ApiError> {
    if !rank.contains(&t.shape.len()) || t.shape.iter().any(|d| *d < 0) {
        return Err(ApiError::unprocessable(
            &t.name,
            format!(
                "{}: shape {} is not of rank {rank:?} with non-negative dimensions",
                t.name,
                quote_shape(&t.shape)
            ),
        ));
    }
    let d: Vec<usize> = t.shape.iter().map(|d| *d as usize).collect();
    let count = d.iter().try_fold(1usize, |acc, x| acc.checked_mul(*x));
    if count != Some(t.data.len()) {
        return Err(ApiError::bad_request(
            &t.name,
            format!(
                "{}: {} values for shape {}",
                t.name,
                t.data.len(),
                quote_shape(&t.shape)
            ),
        ));
    }
    Ok(d)
}

/// The named inputs of an inference.
struct Inputs {
    frames: InTensor,
    ego: Option<InTensor>,
    command: Option<InTensor>,
}

impl Inputs {
    fn by_name(inputs: Vec<InTensor>) -> Result<Self, ApiError> {
        let (mut frames, mut ego, mut command) = (None, None, None);
        for t in inputs {
            match t.name.as_str() {
                "FRAMES" => frames = Some(t),
                "EGO" => ego = Some(t),
                "COMMAND" => command = Some(t),
                other => {
                    let other = quote(other);
                    return Err(ApiError::bad_request(
                        &other,
                        format!("unknown input `{other}` (expected FRAMES, EGO, COMMAND)"),
                    ));
                }
            }
        }
        let frames =
            frames.ok_or_else(|| ApiError::bad_request("FRAMES", "the FRAMES input is missing"))?;
        Ok(Self {
            frames,
            ego,
            command,
        })
    }

    /// `(vx, vy, ax, ay)` values and whether they are per frame (`[B, n, 4]`) or per item.
    fn ego_values(&self, b: usize, n: usize) -> Result<Option<(&[f32], bool)>, ApiError> {
        let Some(t) = &self.ego else {
            return Ok(None);
        };
        let Data::F32(v) = &t.data else {
            return Err(ApiError::bad_request(
                "EGO",
                format!("EGO: expected FP32, got {}", quote(&t.datatype)),
            ));
        };
        let e = dims(t, &[2, 3])?;
        let per_frame = e.len() == 3;
        let expected: Vec<usize> = if per_frame { vec![b, n, 4] } else { vec![b, 4] };
        if e != expected {
            return Err(ApiError::unprocessable(
                "EGO",
                format!("EGO: shape {e:?}, expected {expected:?} (vx, vy, ax, ay)"),
            ));
        }
        Ok(Some((v, per_frame)))
    }

    /// The command text of each of `b` items (`[B]`, or `[1]` for all).
    fn commands(&self, b: usize) -> Result<Vec<Option<String>>, ApiError> {
        let Some(t) = &self.command else {
            return Ok(vec![None; b]);
        };
        let Data::Bytes(v) = &t.data else {
            return Err(ApiError::bad_request(
                "COMMAND",
                format!("COMMAND: expected BYTES, got {}", quote(&t.datatype)),
            ));
        };
        dims(t, &[1])?;
        if v.len() != b && v.len() != 1 {
            return Err(ApiError::unprocessable(
                "COMMAND",
                format!("COMMAND: {} values for a batch of {b}", v.len()),
            ));
        }
        let text: Vec<Option<String>> = v
            .iter()
            .map(|s| Some(String::from_utf8_lossy(s).into_owned()))
            .collect();
        Ok(if text.len() == 1 {
            vec![text[0].clone(); b]
        } else {
            text
        })
    }
}

/// The raw requests of a batch of OIP inputs (one per `B`), with the same options.
pub(super) fn raw_requests(
    inputs: Vec<InTensor>,
    options: &RawOptions,
    max_items: usize,
) -> Result<Vec<RawRequest>, ApiError> {
    let inputs = Inputs::by_name(inputs)?;
    let frames = &inputs.frames;
    let Data::U8(pixels) = &frames.data else {
        return Err(ApiError::bad_request(
            "FRAMES",
            format!("FRAMES: expected UINT8, got {}", quote(&frames.datatype)),
        ));
    };
    let d = dims(frames, &[5])?;
    let (b, n, h, w, c) = (d[0], d[1], d[2], d[3], d[4]);
    if c != 3
        || n == 0
        || h == 0
        || w == 0
        || u32::try_from(h).is_err()
        || u32::try_from(w).is_err()
    {
        return Err(ApiError::unprocessable(
            "FRAMES",
            format!("FRAMES: shape {d:?} is not [B, n, H, W, 3]"),
        ));
    }
    if b > max_items {
        return Err(ApiError::unprocessable(
            "FRAMES",
            format!("FRAMES: {b} items, over the server's {max_items} (--max-batch-items)"),
        ));
    }
    let ego = inputs.ego_values(b, n)?;
    let commands = inputs.commands(b)?;
    let frame_len = h * w * 3;
    let mut frames = pixels.chunks_exact(frame_len.max(1));
    let status = |v: &[f32]| EgoStatus::from_values([v[0], v[1], v[2], v[3]]);
    Ok(commands
        .into_iter()
        .enumerate()
        .map(|(i, command)| RawRequest {
            frames: (0..n)
                .filter_map(|_| frames.next())
                .filter_map(|p| RgbImage::from_raw(w as u32, h as u32, p.to_vec()))
                .map(RawFrame::Decoded)
                .collect(),
            ego: match ego {
                None => RawEgo::Absent,
                Some((v, false)) => RawEgo::Given(EgoInput::One(status(&v[i * 4..i * 4 + 4]))),
                Some((v, true)) => RawEgo::Given(EgoInput::PerFrame(
                    v[i * n * 4..(i + 1) * n * 4]
                        .chunks_exact(4)
                        .map(status)
                        .collect(),
                )),
            },
            command,
            options: options.clone(),
        })
        .collect())
}

/// Names the OIP tensor rather than the task API's field.
pub(super) fn tensor_field(e: impl Into<ApiError>) -> ApiError {
    let mut e = e.into();
    e.field = e.field.map(|f| match f.as_str() {
        "frames" | "frame" => "FRAMES".to_string(),
        "ego" => "EGO".to_string(),
        "command" => "COMMAND".to_string(),
        _ => f,
    });
    e
}

/// Validates every item, then queues them all at once, so they batch in the engine.
async fn run_all<T: TaskInput + Submit>(
    engine: &Engine,
    raws: Vec<RawRequest>,
) -> Result<Vec<T::Reply>, ApiError> {
    let limits = engine.limits();
    let mut requests = Vec::with_capacity(raws.len());
    for raw in raws {
        requests.push(validated::<T>(raw, limits).await.map_err(tensor_field)?);
    }
    let pending = requests
        .into_iter()
        .map(|r| engine.enqueue(r))
        .collect::<Result<Vec<_>, _>>()?;
    let mut replies = Vec::with_capacity(pending.len());
    for p in pending {
        replies.push(p.wait().await?);
    }
    Ok(replies)
}

/// Triton's sequence extension: the `sequence_id` (uint64 or string; 0 or "" means none) and
/// its start and end flags.
pub(super) struct Sequence {
    key: String,
    start: bool,
    end: bool,
}

pub(super) fn sequence(params: &HashMap<String, Param>) -> Result<Option<Sequence>, ApiError> {
    let id = match params.get("sequence_id") {
        None | Some(Param::Int(0)) => return Ok(None),
        Some(Param::Str(s)) if s.is_empty() => return Ok(None),
        Some(Param::Int(v)) => v.to_string(),
        Some(Param::Str(s)) => s.clone(),
        Some(Param::Bool(_)) => {
            return Err(ApiError::bad_request(
                "sequence_id",
                "sequence_id: expected an integer or a string",
            ))
        }
    };
    let flag = |key: &str| match params.get(key) {
        None => Ok(false),
        Some(Param::Bool(b)) => Ok(*b),
        Some(_) => Err(ApiError::bad_request(
            key,
            format!("{key}: expected a boolean"),
        )),
    };
    Ok(Some(Sequence {
        key: format!("oip:{}", quote(&id)),
        start: flag("sequence_start")?,
        end: flag("sequence_end")?,
    }))
}

/// One frame of a sequence: the session push of its single FRAMES item.
async fn infer_sequence(
    engine: &Engine,
    sessions: &Sessions,
    seq: Sequence,
    task: TaskKind,
    raws: Vec<RawRequest>,
) -> Result<Vec<OutTensor>, ApiError> {
    if task != TaskKind::Plan {
        return Err(ApiError::bad_request(
            "task",
            "task: a sequence plans (its task is plan)",
        ));
    }
    let [raw]: [RawRequest; 1] = raws.try_into().map_err(|raws: Vec<RawRequest>| {
        ApiError::unprocessable(
            "FRAMES",
            format!(
                "FRAMES: a sequence request carries one item [1, 1, H, W, 3], not {}",
                raws.len()
            ),
        )
    })?;
    if seq.start {
        sessions.create_with_id(seq.key.clone(), DrivingCommand::Unknown, None)?;
    }
    let session = sessions.get(&seq.key).map_err(|_| {
        ApiError::bad_request(
            "sequence_id",
            format!(
                "sequence_id: no sequence `{}` was started (send sequence_start first)",
                &seq.key[4..]
            ),
        )
    })?;
    let pushed = push(engine, &session, raw).await.map_err(tensor_field)?;
    if seq.end {
        sessions.remove(&seq.key, EndReason::Closed);
    }
    Ok(plan_outputs(&[pushed.plan], engine.info()))
}

/// Runs an inference and returns the requested outputs (all when none is named).
pub async fn infer(
    engine: &Engine,
    sessions: &Sessions,
    inputs: Vec<InTensor>,
    params: &HashMap<String, Param>,
    requested: &[String],
) -> Result<Vec<OutTensor>, ApiError> {
    let info = engine.info().clone();
    let (task, options) = task_options(params)?;
    let known: Vec<&str> = output_specs(&info).iter().map(|s| s.0).collect();
    if let Some(bad) = requested.iter().find(|r| !known.contains(&r.as_str())) {
        return Err(ApiError::bad_request(
            "outputs",
            format!(
                "unknown output `{}` (outputs: {})",
                quote(bad),
                known.join(", ")
            ),
        ));
    }
    let max_items = engine.max_batch_items();
    let raws = tokio::task::spawn_blocking(move || raw_requests(inputs, &options, max_items))
        .await
        .map_err(|e| ApiError::internal(format!("input conversion failed: {e}")))??;
    let tensors = match (sequence(params)?, task) {
        (Some(seq), task) => infer_sequence(engine, sessions, seq, task, raws).await?,
        (None, TaskKind::Plan) => plan_outputs(&run_all::<PlanRequest>(engine, raws).await?, &info),
        (None, TaskKind::Reconstruct) => {
            reconstruct_outputs(&run_all::<ReconstructRequest>(engine, raws).await?, &info)
        }
        (None, TaskKind::Predict) => {
            predict_outputs(&run_all::<PredictRequest>(engine, raws).await?, &info)
        }
        // `task` names a stateless task ([`TaskKind::ALL`]); a session's frames are a sequence.
        (None, TaskKind::SessionFrame) => {
            return Err(ApiError::bad_request(
                "task",
                "task: a session frame is sent as a sequence (sequence_id)",
            ))
        }
    };
    Ok(tensors
        .into_iter()
        .filter(|t| requested.is_empty() || requested.iter().any(|r| r == t.name))
        .collect())
}

fn f32_output(name: &'static str, shape: Vec<usize>, data: Vec<f32>) -> OutTensor {
    OutTensor {
        name,
        datatype: "FP32",
        shape,
        data: Data::F32(data),
    }
}

fn trajectories<'a>(t: impl Iterator<Item = &'a unidwm_runtime::pipeline::Trajectory>) -> Vec<f32> {
    t.flat_map(|t| t.poses.iter().flatten().copied()).collect()
}

fn plan_outputs(plans: &[PlanResponse], info: &ModelInfo) -> Vec<OutTensor> {
    let data = trajectories(plans.iter().map(|p| &p.trajectory));
    vec![f32_output(
        "TRAJECTORY",
        vec![plans.len(), info.poses, 3],
        data,
    )]
}

fn reconstruct_outputs(recs: &[ReconstructResponse], info: &ModelInfo) -> Vec<OutTensor> {
    let first = recs.first().and_then(|r| r.frames.first());
    let (b, n) = (recs.len(), recs.first().map_or(0, |r| r.frames.len()));
    // The answers are at the frames' size, one size per request (FRAMES is one tensor).
    let (h, w) = first.map_or((info.height, info.width), |g| (g.height, g.width));
    let cat = |f: fn(&FrameGeometry) -> &Vec<f32>| -> Vec<f32> {
        recs.iter()
            .flat_map(|r| r.frames.iter().flat_map(|g| f(g).iter().copied()))
            .collect()
    };
    let poses = recs
        .iter()
        .flat_map(|r| r.ego_poses.iter().flatten().copied())
        .collect();
    vec![
        f32_output("DEPTH", vec![b, n, h, w], cat(|g| &g.depth)),
        f32_output("DEPTH_CONF", vec![b, n, h, w], cat(|g| &g.depth_conf)),
        f32_output("POINTS", vec![b, n, h, w, 3], cat(|g| &g.points)),
        f32_output("POINTS_CONF", vec![b, n, h, w], cat(|g| &g.points_conf)),
        f32_output("EGO_POSES", vec![b, n, 3], poses),
    ]
}

fn predict_outputs(preds: &[PredictResponse], info: &ModelInfo) -> Vec<OutTensor> {
    let first = preds.first().and_then(|p| p.frames.first());
    let (b, k) = (preds.len(), preds.first().map_or(0, |p| p.frames.len()));
    let (h, w) = first.map_or((info.height, info.width), |f| {
        (f.image.height, f.image.width)
    });
    let frames = || preds.iter().flat_map(|p| p.frames.iter());
    vec![
        OutTensor {
            name: "NEXT_FRAMES",
            datatype: "UINT8",
            shape: vec![b, k, h, w, 3],
            data: Data::U8(
                frames()
                    .flat_map(|f| f.image.data.iter().copied())
                    .collect(),
            ),
        },
        f32_output(
            "NEXT_DEPTH",
            vec![b, k, h, w],
            frames()
                .flat_map(|f| f.geometry.depth.iter().copied())
                .collect(),
        ),
        f32_output(
            "TRAJECTORY",
            vec![b, info.poses, 3],
            trajectories(preds.iter().map(|p| &p.trajectory)),
        ),
    ]
}

/// Parameters from REST JSON (`{"task": "plan", "horizon": 2}`).
pub fn params_from_json(value: Option<&Value>) -> HashMap<String, Param> {
    let mut out = HashMap::new();
    if let Some(Value::Object(map)) = value {
        for (k, v) in map {
            let p = match v {
                Value::Bool(b) => Param::Bool(*b),
                Value::Number(n) => match n.as_i64() {
                    Some(i) => Param::Int(i),
                    None => Param::Str(n.to_string()),
                },
                Value::String(s) => Param::Str(s.clone()),
                other => Param::Str(other.to_string()),
            };
            out.insert(k.clone(), p);
        }
    }
    out
}

/// JSON data of an output tensor.
pub fn data_to_json(data: &Data) -> Value {
    match data {
        Data::U8(v) => json!(v),
        Data::F32(v) => json!(v),
        Data::Bytes(v) => json!(v
            .iter()
            .map(|b| String::from_utf8_lossy(b).into_owned())
            .collect::<Vec<_>>()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_tensor_data_round_trips_and_sizes_are_checked() {
        let f = Data::F32(vec![1.5, -2.0]);
        assert_eq!(Data::from_raw("X", "FP32", &f.to_raw(), 2).unwrap(), f);
        let b = Data::Bytes(vec![b"left".to_vec(), Vec::new()]);
        assert_eq!(Data::from_raw("C", "BYTES", &b.to_raw(), 2).unwrap(), b);
        let e = Data::from_raw("X", "FP32", &[0; 7], 2).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("X"));
        assert!(Data::from_raw("C", "BYTES", &[9, 0, 0, 0, 1], 1).is_err());
        assert!(Data::from_raw("X", "INT64", &[0; 8], 1).is_err());
    }

    #[test]
    fn a_bytes_shape_reserves_by_the_bytes_received_not_the_claim() {
        let one = Data::Bytes(vec![b"left".to_vec()]).to_raw();
        // 10^13 or 2^60 elements claimed, one sent: refused, not reserved (an abort, or a
        // capacity-overflow panic, before).
        for claimed in [10_000_000_000_000, 1 << 60] {
            let e = Data::from_raw("COMMAND", "BYTES", &one, claimed).unwrap_err();
            assert_eq!(e.field.as_deref(), Some("COMMAND"));
        }
    }

    #[test]
    fn task_parameters_select_the_task_and_carry_its_options() {
        let params = |kv: &[(&str, Param)]| -> HashMap<String, Param> {
            kv.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
        };
        let (task, options) = task_options(&params(&[])).unwrap();
        assert_eq!((task, options), (TaskKind::Plan, RawOptions::default()));
        let (task, options) = task_options(&params(&[
            ("task", Param::Str("predict".into())),
            ("horizon", Param::Int(3)),
            ("steps", Param::Str("2".into())),
            ("sequence_id", Param::Int(9)),
            ("render", Param::Str("decoded".into())),
        ]))
        .unwrap();
        assert_eq!(task, TaskKind::Predict);
        assert_eq!(options.horizon, Some(RawNumber::Int(3)));
        assert_eq!(options.steps, Some(RawNumber::Text("2".into())));
        assert_eq!(options.render.as_deref(), Some("decoded"));
        let e = task_options(&params(&[("render", Param::Int(1))])).unwrap_err();
        assert_eq!(
            (e.kind, e.field.as_deref()),
            (ErrorKind::BadRequest, Some("render"))
        );
        let e = task_options(&params(&[("task", Param::Str("dream".into()))])).unwrap_err();
        assert_eq!(e.kind, ErrorKind::BadRequest);
    }

    #[test]
    fn a_shape_whose_element_count_overflows_is_refused() {
        let t = InTensor {
            name: "FRAMES".into(),
            datatype: "UINT8".into(),
            shape: vec![1 << 62, 1 << 62, 1, 1, 3],
            data: Data::U8(Vec::new()),
        };
        assert_eq!(dims(&t, &[5]).unwrap_err().kind, ErrorKind::BadRequest);
    }

    #[test]
    fn a_long_shape_is_quoted_by_its_prefix() {
        let t = InTensor {
            name: "FRAMES".into(),
            datatype: "UINT8".into(),
            shape: vec![1; 100_000],
            data: Data::U8(Vec::new()),
        };
        let e = dims(&t, &[5]).unwrap_err();
        assert!(e.message.len() < 200, "{}", e.message);
        assert!(e.message.contains("(100000 dimensions)"), "{}", e.message);
    }
}
