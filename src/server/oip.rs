//! The Open Inference Protocol (KServe v2) model: named, typed tensors in and out, shared by
//! the REST (JSON and binary tensor extension) and gRPC front ends.
//!
//! Inputs: `FRAMES` UINT8 `[B, n, H, W, 3]` (any H, W; resized), optional `EGO` FP32 `[B, 4]`
//! or `[B, n, 4]` (vx, vy, ax, ay), optional `COMMAND` BYTES `[B]` or `[1]`. Parameters: `task`
//! (plan | reconstruct | predict, default plan), `horizon`, `steps`, `seed`.

use std::collections::HashMap;

use image::RgbImage;
use serde_json::{json, Value};

use super::engine::{Engine, ModelInfo, Output, Task};
use super::error::{ApiError, ErrorKind};
use super::input::{parse_command, validate};
use super::tasks::{MAX_HORIZON, MAX_STEPS};
use crate::pipeline::{DrivingCommand, EgoInput, EgoStatus, Request, SamplingOptions};

/// The extensions this server implements (OIP server metadata).
pub const EXTENSIONS: &[&str] = &["binary_tensor_data"];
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
            Data::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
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
                let mut out = Vec::with_capacity(count);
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

pub fn output_specs(info: &ModelInfo) -> Vec<TensorSpec> {
    let (h, w) = (info.height as i64, info.width as i64);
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
pub fn metadata_json(info: &ModelInfo) -> Value {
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
        "parameters": {"preset": info.preset, "trained": info.trained, "source": info.source},
    })
}

/// The model `name`, or 404.
pub fn check_model<'a>(
    engine: &'a Engine,
    name: &str,
    version: &str,
) -> Result<Option<&'a ModelInfo>, ApiError> {
    let known =
        name == super::engine::MODEL_NAME && (version.is_empty() || version == MODEL_VERSION);
    if !known {
        return Err(ApiError::new(
            ErrorKind::NotFound,
            Some("model"),
            format!(
                "unknown model `{name}`{} (this server serves `{}` version {MODEL_VERSION})",
                if version.is_empty() {
                    String::new()
                } else {
                    format!(" version `{version}`")
                },
                super::engine::MODEL_NAME
            ),
        ));
    }
    Ok(engine.info())
}

fn task_options(params: &HashMap<String, Param>) -> Result<(Task, SamplingOptions), ApiError> {
    let int = |key: &str| -> Result<Option<i64>, ApiError> {
        match params.get(key) {
            None => Ok(None),
            Some(Param::Int(v)) => Ok(Some(*v)),
            Some(Param::Str(s)) => s.trim().parse().map(Some).map_err(|_| {
                ApiError::bad_request(key, format!("parameter {key}: `{s}` is not an integer"))
            }),
            Some(Param::Bool(_)) => Err(ApiError::bad_request(
                key,
                format!("parameter {key}: expected an integer"),
            )),
        }
    };
    let ranged = |key: &str, max: usize| -> Result<Option<usize>, ApiError> {
        match int(key)? {
            Some(v) if v < 1 || v as usize > max => Err(ApiError::unprocessable(
                key,
                format!("parameter {key}: {v} is out of range (1 to {max})"),
            )),
            v => Ok(v.map(|v| v as usize)),
        }
    };
    let horizon = ranged("horizon", MAX_HORIZON)?.unwrap_or(1);
    let steps = ranged("steps", MAX_STEPS)?;
    let seed = match int("seed")? {
        Some(v) if v < 0 => {
            return Err(ApiError::unprocessable(
                "seed",
                "parameter seed: must be non-negative",
            ))
        }
        v => v.unwrap_or(0) as u64,
    };
    let task = match params.get("task") {
        None => Task::Plan,
        Some(Param::Str(s)) => match s.trim().to_ascii_lowercase().as_str() {
            "plan" => Task::Plan,
            "reconstruct" => Task::Reconstruct,
            "predict" => Task::Predict { horizon },
            other => {
                return Err(ApiError::bad_request(
                    "task",
                    format!("parameter task: unknown task `{other}` (expected plan, reconstruct or predict)"),
                ))
            }
        },
        Some(_) => return Err(ApiError::bad_request("task", "parameter task: expected a string")),
    };
    let sampling = SamplingOptions {
        seed,
        frame_steps: if matches!(task, Task::Predict { .. }) {
            steps
        } else {
            None
        },
        trajectory_steps: if task == Task::Plan { steps } else { None },
    };
    Ok((task, sampling))
}

fn dims(t: &InTensor, rank: &[usize]) -> Result<Vec<usize>, ApiError> {
    if !rank.contains(&t.shape.len()) || t.shape.iter().any(|d| *d < 0) {
        return Err(ApiError::unprocessable(
            &t.name,
            format!(
                "{}: shape {:?} is not of rank {rank:?} with non-negative dimensions",
                t.name, t.shape
            ),
        ));
    }
    let d: Vec<usize> = t.shape.iter().map(|d| *d as usize).collect();
    if d.iter().product::<usize>() != t.data.len() {
        return Err(ApiError::bad_request(
            &t.name,
            format!(
                "{}: {} values for shape {:?}",
                t.name,
                t.data.len(),
                t.shape
            ),
        ));
    }
    Ok(d)
}

/// The requests of a batch of OIP inputs (one per `B`).
pub fn requests(
    inputs: Vec<InTensor>,
    sampling: SamplingOptions,
    info: &ModelInfo,
) -> Result<Vec<Request>, ApiError> {
    let mut frames = None;
    let mut ego = None;
    let mut command = None;
    for t in inputs {
        match t.name.as_str() {
            "FRAMES" => frames = Some(t),
            "EGO" => ego = Some(t),
            "COMMAND" => command = Some(t),
            other => {
                return Err(ApiError::bad_request(
                    other,
                    format!("unknown input `{other}` (expected FRAMES, EGO, COMMAND)"),
                ))
            }
        }
    }
    let frames =
        frames.ok_or_else(|| ApiError::bad_request("FRAMES", "the FRAMES input is missing"))?;
    let Data::U8(pixels) = &frames.data else {
        return Err(ApiError::bad_request(
            "FRAMES",
            format!("FRAMES: expected UINT8, got {}", frames.datatype),
        ));
    };
    let d = dims(&frames, &[5])?;
    let (b, n, h, w, c) = (d[0], d[1], d[2], d[3], d[4]);
    if c != 3 || h == 0 || w == 0 {
        return Err(ApiError::unprocessable(
            "FRAMES",
            format!("FRAMES: shape {d:?} is not [B, n, H, W, 3]"),
        ));
    }
    let ego_values: Option<(Vec<f32>, bool)> = match &ego {
        None => None,
        Some(t) => {
            let Data::F32(v) = &t.data else {
                return Err(ApiError::bad_request(
                    "EGO",
                    format!("EGO: expected FP32, got {}", t.datatype),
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
            Some((v.clone(), per_frame))
        }
    };
    let commands: Vec<DrivingCommand> = match &command {
        None => vec![DrivingCommand::Unknown; b],
        Some(t) => {
            let Data::Bytes(v) = &t.data else {
                return Err(ApiError::bad_request(
                    "COMMAND",
                    format!("COMMAND: expected BYTES, got {}", t.datatype),
                ));
            };
            dims(t, &[1])?;
            if v.len() != b && v.len() != 1 {
                return Err(ApiError::unprocessable(
                    "COMMAND",
                    format!("COMMAND: {} values for a batch of {b}", v.len()),
                ));
            }
            let parsed = v
                .iter()
                .map(|s| parse_command(Some(String::from_utf8_lossy(s).as_ref())))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| ApiError::bad_request("COMMAND", e.message))?;
            if parsed.len() == 1 {
                vec![parsed[0]; b]
            } else {
                parsed
            }
        }
    };
    let frame_len = h * w * 3;
    (0..b)
        .map(|i| {
            let images = (0..n)
                .map(|k| {
                    let start = (i * n + k) * frame_len;
                    RgbImage::from_raw(
                        w as u32,
                        h as u32,
                        pixels[start..start + frame_len].to_vec(),
                    )
                    .expect("the slice holds one frame")
                })
                .collect();
            let status = |v: &[f32]| EgoStatus {
                velocity: [v[0], v[1]],
                acceleration: [v[2], v[3]],
                command: None,
            };
            let ego = match &ego_values {
                None => EgoInput::default(),
                Some((v, false)) => EgoInput::One(status(&v[i * 4..i * 4 + 4])),
                Some((v, true)) => EgoInput::PerFrame(
                    (0..n)
                        .map(|k| status(&v[(i * n + k) * 4..(i * n + k) * 4 + 4]))
                        .collect(),
                ),
            };
            validate(images, ego, commands[i], sampling, info).map_err(|mut e| {
                // Name the OIP tensor rather than the task API's field.
                e.field = e.field.map(|f| match f.as_str() {
                    "frames" | "frame" => "FRAMES".to_string(),
                    "ego" => "EGO".to_string(),
                    _ => f,
                });
                e
            })
        })
        .collect()
}

/// Runs an inference: every batch item is queued at once, so they batch in the engine.
pub async fn infer(
    engine: &Engine,
    inputs: Vec<InTensor>,
    params: &HashMap<String, Param>,
    requested: &[String],
) -> Result<Vec<OutTensor>, ApiError> {
    let info = engine.ready_info()?.clone();
    let (task, sampling) = task_options(params)?;
    let known: Vec<&str> = output_specs(&info).iter().map(|s| s.0).collect();
    if let Some(bad) = requested.iter().find(|r| !known.contains(&r.as_str())) {
        return Err(ApiError::bad_request(
            "outputs",
            format!("unknown output `{bad}` (outputs: {})", known.join(", ")),
        ));
    }
    let info2 = info.clone();
    let requests = tokio::task::spawn_blocking(move || requests(inputs, sampling, &info2))
        .await
        .map_err(|e| ApiError::internal(format!("input conversion failed: {e}")))??;
    let pending = requests
        .into_iter()
        .map(|r| engine.enqueue(task, r))
        .collect::<Result<Vec<_>, _>>()?;
    let mut outputs = Vec::with_capacity(pending.len());
    for p in pending {
        outputs.push(p.wait().await?);
    }
    let tensors = outputs_of(&outputs, &info)?;
    Ok(tensors
        .into_iter()
        .filter(|t| requested.is_empty() || requested.iter().any(|r| r == t.name))
        .collect())
}

fn outputs_of(outputs: &[Output], info: &ModelInfo) -> Result<Vec<OutTensor>, ApiError> {
    let b = outputs.len();
    let f32s = |name, shape, data| OutTensor {
        name,
        datatype: "FP32",
        shape,
        data: Data::F32(data),
    };
    let trajectory =
        |t: &crate::pipeline::Trajectory| t.poses.iter().flatten().copied().collect::<Vec<f32>>();
    let mut plans = Vec::new();
    let mut recs = Vec::new();
    let mut preds = Vec::new();
    for o in outputs {
        match o {
            Output::Plan(p) => plans.push(p),
            Output::Reconstruct(r) => recs.push(r),
            Output::Predict(p) => preds.push(p),
        }
    }
    let (h, w) = (info.height, info.width);
    if plans.len() == b {
        let data = plans
            .iter()
            .flat_map(|p| trajectory(&p.trajectory))
            .collect();
        return Ok(vec![f32s("TRAJECTORY", vec![b, info.poses, 3], data)]);
    }
    if recs.len() == b {
        let n = recs[0].frames.len();
        let cat = |f: fn(&crate::pipeline::FrameGeometry) -> &Vec<f32>| -> Vec<f32> {
            recs.iter()
                .flat_map(|r| r.frames.iter().flat_map(|g| f(g).iter().copied()))
                .collect()
        };
        let poses = recs
            .iter()
            .flat_map(|r| r.ego_poses.iter().flatten().copied())
            .collect();
        return Ok(vec![
            f32s("DEPTH", vec![b, n, h, w], cat(|g| &g.depth)),
            f32s("DEPTH_CONF", vec![b, n, h, w], cat(|g| &g.depth_conf)),
            f32s("POINTS", vec![b, n, h, w, 3], cat(|g| &g.points)),
            f32s("POINTS_CONF", vec![b, n, h, w], cat(|g| &g.points_conf)),
            f32s("EGO_POSES", vec![b, n, 3], poses),
        ]);
    }
    if preds.len() == b {
        let k = preds[0].frames.len();
        let pixels = preds
            .iter()
            .flat_map(|p| p.frames.iter().flat_map(|f| f.image.data.iter().copied()))
            .collect();
        let depth = preds
            .iter()
            .flat_map(|p| {
                p.frames
                    .iter()
                    .flat_map(|f| f.geometry.depth.iter().copied())
            })
            .collect();
        let traj = preds
            .iter()
            .flat_map(|p| trajectory(&p.trajectory))
            .collect();
        return Ok(vec![
            OutTensor {
                name: "NEXT_FRAMES",
                datatype: "UINT8",
                shape: vec![b, k, h, w, 3],
                data: Data::U8(pixels),
            },
            f32s("NEXT_DEPTH", vec![b, k, h, w], depth),
            f32s("TRAJECTORY", vec![b, info.poses, 3], traj),
        ]);
    }
    Err(ApiError::internal(
        "the engine answered a batch with mixed tasks",
    ))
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

/// Flattens nested JSON arrays into `datatype` values.
pub fn data_from_json(name: &str, datatype: &str, value: &Value) -> Result<Data, ApiError> {
    fn flatten<'a>(v: &'a Value, out: &mut Vec<&'a Value>) {
        match v {
            Value::Array(items) => items.iter().for_each(|i| flatten(i, out)),
            other => out.push(other),
        }
    }
    let mut items = Vec::new();
    flatten(value, &mut items);
    let bad = |i: usize| {
        ApiError::bad_request(
            name,
            format!("{name}: element {i} is not a {datatype} value"),
        )
    };
    match datatype {
        "UINT8" => items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_u64()
                    .filter(|x| *x <= 255)
                    .map(|x| x as u8)
                    .ok_or_else(|| bad(i))
            })
            .collect::<Result<_, _>>()
            .map(Data::U8),
        "FP32" => items
            .iter()
            .enumerate()
            .map(|(i, v)| v.as_f64().map(|x| x as f32).ok_or_else(|| bad(i)))
            .collect::<Result<_, _>>()
            .map(Data::F32),
        "BYTES" => items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_str()
                    .map(|s| s.as_bytes().to_vec())
                    .ok_or_else(|| bad(i))
            })
            .collect::<Result<_, _>>()
            .map(Data::Bytes),
        other => Err(ApiError::bad_request(
            name,
            format!("{name}: unsupported datatype {other}"),
        )),
    }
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
    fn task_parameters_select_the_task_and_are_range_checked() {
        let params = |kv: &[(&str, Param)]| -> HashMap<String, Param> {
            kv.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
        };
        let (task, _) = task_options(&params(&[])).unwrap();
        assert_eq!(task, Task::Plan);
        let (task, sampling) = task_options(&params(&[
            ("task", Param::Str("predict".into())),
            ("horizon", Param::Int(3)),
            ("steps", Param::Str("2".into())),
            ("seed", Param::Int(9)),
        ]))
        .unwrap();
        assert_eq!(task, Task::Predict { horizon: 3 });
        assert_eq!((sampling.frame_steps, sampling.seed), (Some(2), 9));
        let e = task_options(&params(&[("horizon", Param::Int(0))])).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Unprocessable);
        let e = task_options(&params(&[("task", Param::Str("dream".into()))])).unwrap_err();
        assert_eq!(e.kind, ErrorKind::BadRequest);
    }
}
