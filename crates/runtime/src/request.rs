//! The request contract: one validated request type per task, built by one function
//! ([`validate`]) from a transport-neutral [`RawRequest`]. HTTP (multipart and JSON), the Open
//! Inference Protocol (REST and gRPC), `unidwm.v1.WorldModel` and the CLI only map their wire
//! format to a [`RawRequest`]; every check and every limit lives here, so the transports cannot
//! drift apart, and the pipeline takes only what passed.

use std::sync::Arc;

use image::RgbImage;

use unidwm_core::domain::{DrivingCommand, EgoInput, EgoStatus};
pub use unidwm_core::refusal::{quote, quote_shape, Refusal, RequestError};
use unidwm_models::image_input::{decode_image, image_size, ModelFrame};

/// Most future frames one predict request may ask for.
pub const MAX_HORIZON: usize = 16;
/// Most Euler steps one request may ask for.
pub const MAX_STEPS: usize = 200;

/// The three tasks, and one frame of a streaming session, before their options are checked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskKind {
    Plan,
    Reconstruct,
    Predict,
    /// One frame pushed to a streaming session, answered with the plan of its window.
    SessionFrame,
}

impl TaskKind {
    /// The tasks a stateless request names (the OIP `task` parameter).
    pub const ALL: [TaskKind; 3] = [TaskKind::Plan, TaskKind::Reconstruct, TaskKind::Predict];

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Plan => "plan",
            TaskKind::Reconstruct => "reconstruct",
            TaskKind::Predict => "predict",
            TaskKind::SessionFrame => "session frame",
        }
    }

    /// The options ([`RawOptions`]) this task takes.
    pub fn options(self) -> &'static [&'static str] {
        match self {
            TaskKind::Plan => &["steps", "seed"],
            TaskKind::Reconstruct => &[],
            TaskKind::Predict => &["horizon", "steps", "seed", "render"],
            TaskKind::SessionFrame => &["steps", "seed", "include"],
        }
    }

    /// By name (the OIP `task` parameter).
    pub fn parse(field: &str, text: &str) -> Result<Self, RequestError> {
        Self::ALL
            .into_iter()
            .find(|t| t.name().eq_ignore_ascii_case(text.trim()))
            .ok_or_else(|| {
                RequestError::malformed(
                    field,
                    format!(
                        "{field}: unknown task `{}` (expected plan, reconstruct or predict)",
                        quote(text)
                    ),
                )
            })
    }
}

/// Pixels of maps one predict or reconstruct answers at most by default
/// (`--max-answer-pixels`), over all its frames (the history's for a reconstruct, the horizon's
/// for a predict): maps come at the size the frames arrived in, 6 floats a pixel (depth, points,
/// their confidences), so the request's frame size, frame count and horizon choose the answer's
/// memory. 1 MiP is 24 MiB of floats before encoding: 4 frames of 512 x 512, or one of 1280 x
/// 720.
pub const DEFAULT_MAX_ANSWER_PIXELS: u64 = 1 << 20;

/// Pixels per frame accepted by default (`--max-image-pixels`): a 32-megapixel frame, four
/// times a 4K camera's.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 1 << 25;

/// What the model takes (its history length and input size, from its config) and how large a
/// frame may be.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelLimits {
    pub history_frames: usize,
    /// `(height, width)` the static encoder reads: frames are resized to it as they are decoded.
    pub input_size: (usize, usize),
    /// Width x height of one frame, checked from the image header before decoding.
    pub max_image_pixels: u64,
    /// Pixels of maps one predict or reconstruct may answer, over all its frames.
    pub max_answer_pixels: u64,
}

impl ModelLimits {
    pub fn new(history_frames: usize, input_size: (usize, usize)) -> Self {
        Self {
            history_frames,
            input_size,
            max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
            max_answer_pixels: DEFAULT_MAX_ANSWER_PIXELS,
        }
    }
}

/// A number as a transport carried it: parsed and range-checked here.
#[derive(Clone, Debug, PartialEq)]
pub enum RawNumber {
    Int(i64),
    Unsigned(u64),
    /// Query strings and string parameters.
    Text(String),
    /// A value of another type; the text says which.
    Other(String),
}

/// The options of a request as given; absent ones take the model's defaults.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawOptions {
    pub horizon: Option<RawNumber>,
    pub steps: Option<RawNumber>,
    pub seed: Option<RawNumber>,
    /// What a session frame's answer adds (`depth` or `points`).
    pub include: Option<String>,
    /// How a predict draws its frames (`reprojected` or `decoded`, [`FrameRender`]).
    pub render: Option<String>,
}

/// One history frame as a transport carried it.
pub enum RawFrame {
    /// A PNG or JPEG file.
    Encoded { name: String, bytes: Vec<u8> },
    /// Pixels already (OIP's UINT8 tensors).
    Decoded(RgbImage),
}

/// The `ego` of a request as given.
#[derive(Default)]
pub enum RawEgo {
    #[default]
    Absent,
    /// JSON text (a multipart part, a JSON body field, a CLI file).
    Json(String),
    /// Already structured (gRPC messages, OIP tensors).
    Given(EgoInput),
}

/// A request before any check: what every transport extracts from its wire format.
#[derive(Default)]
pub struct RawRequest {
    pub frames: Vec<RawFrame>,
    pub ego: RawEgo,
    pub command: Option<String>,
    pub options: RawOptions,
}

/// The checked history every task reads: 1 to `history_frames` frames that arrived at one
/// size, oldest first, resized to the model's input size; one finite ego status per frame, and
/// the current command.
#[derive(Clone, Debug)]
pub struct History {
    frames: Vec<ModelFrame>,
    /// The newest frame as it arrived, kept where a predict draws its frames from it
    /// ([`FrameRender::Reprojected`]): the one frame a request holds at its full size.
    last_image: Option<Arc<RgbImage>>,
    ego: Vec<EgoStatus>,
    command: DrivingCommand,
    /// [`ModelLimits::max_answer_pixels`] of the limits it was checked against.
    max_answer_pixels: u64,
}

impl History {
    /// A history of decoded images (the CLI, the evaluator, tests): each is checked, then
    /// resized to the model's input size as [`validate`] does it.
    pub fn from_images(
        images: &[RgbImage],
        ego: EgoInput,
        command: DrivingCommand,
        limits: &ModelLimits,
    ) -> Result<Self, RequestError> {
        check_frame_count(images.len(), limits)?;
        let frames = images
            .iter()
            .map(|image| {
                check_frame_size("frame", image.dimensions(), limits.max_image_pixels)?;
                Ok(model_frame(image, limits))
            })
            .collect::<Result<_, RequestError>>()?;
        let last = images.last().map(|image| Arc::new(image.clone()));
        Ok(Self::new(frames, ego, command, limits)?.with_last_image(last))
    }

    /// This history keeping `image` as its newest frame at its full size (it must be the
    /// image the newest frame was resized from).
    fn with_last_image(mut self, image: Option<Arc<RgbImage>>) -> Self {
        self.last_image = image;
        self
    }

    /// The newest frame as it arrived, where the history kept it (every history built from
    /// images, and a predict's).
    pub fn last_image(&self) -> Option<&Arc<RgbImage>> {
        self.last_image.as_ref()
    }

    /// The one check of a history, whatever built it (a transport, the CLI, the evaluator).
    pub fn new(
        frames: Vec<ModelFrame>,
        ego: EgoInput,
        command: DrivingCommand,
        limits: &ModelLimits,
    ) -> Result<Self, RequestError> {
        check_frame_count(frames.len(), limits)?;
        let first = frames[0].source_size();
        if let Some((i, f)) = frames
            .iter()
            .enumerate()
            .find(|(_, f)| f.source_size() != first)
        {
            let (w, h) = f.source_size();
            return Err(RequestError::unacceptable(
                "frames",
                format!(
                    "frames differ in size: frame 0 is {}x{}, frame {i} is {w}x{h} (width x height)",
                    first.0, first.1,
                ),
            ));
        }
        if let Some(f) = frames.iter().find(|f| f.size() != limits.input_size) {
            let (h, w) = f.size();
            return Err(RequestError::unacceptable(
                "frames",
                format!(
                    "a frame resized to {w}x{h}, where the model reads {}x{} (width x height)",
                    limits.input_size.1, limits.input_size.0
                ),
            ));
        }
        let n = frames.len();
        let ego = match ego {
            EgoInput::One(s) => vec![s; n],
            EgoInput::PerFrame(v) if v.len() == n => v,
            EgoInput::PerFrame(v) => {
                return Err(RequestError::unacceptable(
                    "ego",
                    format!(
                        "ego: {} statuses for {n} frames (give one object, or a list with one per frame)",
                        v.len()
                    ),
                ))
            }
        };
        if let Some(i) = ego
            .iter()
            .position(|s| s.values().iter().any(|v| !v.is_finite()))
        {
            return Err(RequestError::unacceptable(
                "ego",
                format!("ego: status {i} has a NaN or infinite value"),
            ));
        }
        Ok(Self {
            frames,
            last_image: None,
            ego,
            command,
            max_answer_pixels: limits.max_answer_pixels,
        })
    }

    /// Oldest first, at the model's input size.
    pub fn frames(&self) -> &[ModelFrame] {
        &self.frames
    }

    /// `(width, height)` the frames arrived at.
    pub fn source_size(&self) -> (u32, u32) {
        self.frames[0].source_size()
    }

    /// `(height, width)` of the frames, depth and point maps that a predict or reconstruct of
    /// this history answers with: the size the frames arrived in. Refused where one frame of it
    /// is over [`ModelLimits::max_answer_pixels`].
    pub fn answer_size(&self) -> Result<(usize, usize), RequestError> {
        self.answer_size_for(1)
    }

    /// [`History::answer_size`] for an answer of `frames` frames, refused where their pixels
    /// together are over [`ModelLimits::max_answer_pixels`]. Frames no larger than the model's
    /// working size are never refused: their maps cost what the model's own do.
    pub fn answer_size_for(&self, frames: usize) -> Result<(usize, usize), RequestError> {
        let (w, h) = self.source_size();
        let (model_h, model_w) = self.frames[0].size();
        let frame_pixels = u64::from(w) * u64::from(h);
        let pixels = (frames as u64).saturating_mul(frame_pixels);
        if frame_pixels > (model_h * model_w) as u64 && pixels > self.max_answer_pixels {
            return Err(RequestError::unacceptable(
                "frames",
                format!(
                    "an answer of {frames} frame(s) of {w}x{h} is {pixels} pixels of maps: \
                     predict and reconstruct answer at the frames' size, up to {} pixels an \
                     answer here (--max-answer-pixels); send smaller frames, fewer of them or a \
                     shorter horizon (the model works at {model_w}x{model_h}; plan takes any size)",
                    self.max_answer_pixels
                ),
            ));
        }
        Ok((h as usize, w as usize))
    }

    /// One status per frame.
    pub fn ego(&self) -> &[EgoStatus] {
        &self.ego
    }

    pub fn command(&self) -> DrivingCommand {
        self.command
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The diffusion sampling of a request: Euler steps of the task's DiT (the model's default
/// when `None`) and the noise seed (the same seed gives the same outputs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sampling {
    steps: Option<usize>,
    seed: u64,
}

impl Sampling {
    pub fn new(steps: Option<usize>, seed: u64) -> Result<Self, RequestError> {
        if let Some(s) = steps {
            in_range("steps", s as u64, MAX_STEPS)?;
        }
        Ok(Self { steps, seed })
    }

    pub fn steps(&self) -> Option<usize> {
        self.steps
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }
}

/// Plan: the trajectory after the history.
#[derive(Clone, Debug)]
pub struct PlanRequest {
    pub history: History,
    /// Of the trajectory DiT.
    pub sampling: Sampling,
}

/// Reconstruct: depth, points and ego poses of every history frame.
#[derive(Clone, Debug)]
pub struct ReconstructRequest {
    pub history: History,
}

impl ReconstructRequest {
    pub fn new(history: History) -> Result<Self, RequestError> {
        history.answer_size_for(history.len())?;
        Ok(Self { history })
    }
}

/// Predict: the next `horizon` frames (and the plan).
#[derive(Clone, Debug)]
pub struct PredictRequest {
    pub history: History,
    horizon: usize,
    /// Of the frame DiT; the plan uses the model's default steps and the same seed.
    pub sampling: Sampling,
    pub render: FrameRender,
}

impl PredictRequest {
    /// A predict whose frames are [`FrameRender::Reprojected`] (see [`PredictRequest::rendered`]).
    pub fn new(history: History, horizon: usize, sampling: Sampling) -> Result<Self, RequestError> {
        in_range("horizon", horizon as u64, MAX_HORIZON)?;
        history.answer_size_for(horizon)?;
        Ok(Self {
            history,
            horizon,
            sampling,
            render: FrameRender::default(),
        })
    }

    /// This predict drawing its frames as `render` says.
    pub fn rendered(mut self, render: FrameRender) -> Self {
        self.render = render;
        self
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }
}

/// One frame of a streaming session: a one-frame history (its ego status and command), how
/// the window's plan is sampled, and what the answer adds.
#[derive(Clone, Debug)]
pub struct SessionFrameRequest {
    pub frame: History,
    pub sampling: Sampling,
    pub include: Include,
}

/// A task's validated request, built from its history and checked options.
pub trait TaskInput: Sized + Send + 'static {
    const KIND: TaskKind;
    fn from_parts(history: History, options: &Options) -> Result<Self, RequestError>;
    fn history(&self) -> &History;
}

impl TaskInput for PlanRequest {
    const KIND: TaskKind = TaskKind::Plan;
    fn from_parts(history: History, options: &Options) -> Result<Self, RequestError> {
        Ok(Self {
            history,
            sampling: Sampling::new(options.steps, options.seed)?,
        })
    }
    fn history(&self) -> &History {
        &self.history
    }
}

impl TaskInput for ReconstructRequest {
    const KIND: TaskKind = TaskKind::Reconstruct;
    fn from_parts(history: History, _: &Options) -> Result<Self, RequestError> {
        Self::new(history)
    }
    fn history(&self) -> &History {
        &self.history
    }
}

impl TaskInput for SessionFrameRequest {
    const KIND: TaskKind = TaskKind::SessionFrame;
    fn from_parts(frame: History, options: &Options) -> Result<Self, RequestError> {
        Ok(Self {
            frame,
            sampling: Sampling::new(options.steps, options.seed)?,
            include: options.include,
        })
    }
    fn history(&self) -> &History {
        &self.frame
    }
}

impl TaskInput for PredictRequest {
    const KIND: TaskKind = TaskKind::Predict;
    fn from_parts(history: History, options: &Options) -> Result<Self, RequestError> {
        let sampling = Sampling::new(options.steps, options.seed)?;
        Ok(PredictRequest::new(history, options.horizon, sampling)?.rendered(options.render))
    }
    fn history(&self) -> &History {
        &self.history
    }
}

/// Checks and decodes a raw request for task `T`: options and command first, the frame count
/// before any frame is decoded, then the frames (one at a time, each resized to the model's
/// input size as it is decoded) and the history.
pub fn validate<T: TaskInput>(raw: RawRequest, limits: &ModelLimits) -> Result<T, RequestError> {
    let options = Options::parse(T::KIND, &raw.options)?;
    let command = parse_command(raw.command.as_deref())?;
    let ego = parse_ego(raw.ego)?;
    check_session_frame(T::KIND, raw.frames.len())?;
    check_frame_count(raw.frames.len(), limits)?;
    let keep_last = T::KIND == TaskKind::Predict && options.render == FrameRender::Reprojected;
    let (frames, last_image) = decode_frames(raw.frames, limits, keep_last)?;
    let history = History::new(frames, ego, command, limits)?.with_last_image(last_image);
    T::from_parts(history, &options)
}

/// A session push is one frame: refused before any frame is decoded.
fn check_session_frame(task: TaskKind, n: usize) -> Result<(), RequestError> {
    if task == TaskKind::SessionFrame && n != 1 {
        return Err(RequestError::unacceptable(
            "frame",
            format!("a session push carries exactly one frame ({n} given)"),
        ));
    }
    Ok(())
}

fn check_frame_count(n: usize, limits: &ModelLimits) -> Result<(), RequestError> {
    if n == 0 || n > limits.history_frames {
        return Err(RequestError::unacceptable(
            "frames",
            format!(
                "{n} frames given; the model takes 1 to {} history frames, oldest first",
                limits.history_frames
            ),
        ));
    }
    Ok(())
}

/// Refuses a frame of no pixels, or of more than `max_pixels` (read from its header, before a
/// small file that declares a huge image is decoded).
fn check_frame_size(name: &str, (w, h): (u32, u32), max_pixels: u64) -> Result<(), RequestError> {
    let pixels = u64::from(w) * u64::from(h);
    if pixels == 0 {
        return Err(RequestError::unacceptable(
            "frames",
            format!("{}: {w}x{h} is an empty image", quote(name)),
        ));
    }
    if pixels > max_pixels {
        return Err(RequestError::unacceptable(
            "frame",
            format!(
                "{}: {w}x{h} is {pixels} pixels, over the server's {max_pixels}-pixel limit \
                 (--max-image-pixels)",
                quote(name)
            ),
        ));
    }
    Ok(())
}

fn model_frame(image: &RgbImage, limits: &ModelLimits) -> ModelFrame {
    let (height, width) = limits.input_size;
    ModelFrame::from_rgb(image, height, width)
}

/// Decodes and resizes the frames one at a time, each full-size image dropped as soon as it is
/// resized, except the newest where `keep_last` asks for it: a request then holds model-size
/// frames, and at most one frame at its full size (two while the newest is decoded).
fn decode_frames(
    frames: Vec<RawFrame>,
    limits: &ModelLimits,
    keep_last: bool,
) -> Result<(Vec<ModelFrame>, Option<Arc<RgbImage>>), RequestError> {
    let n = frames.len();
    let mut last = None;
    let mut resized = Vec::with_capacity(n);
    for (i, f) in frames.into_iter().enumerate() {
        let image = match f {
            RawFrame::Encoded { name, bytes } => {
                let malformed =
                    |e: unidwm_core::Error| RequestError::malformed("frame", e.to_string());
                let size = image_size(&bytes, &name).map_err(malformed)?;
                check_frame_size(&name, size, limits.max_image_pixels)?;
                decode_image(&bytes, &name).map_err(malformed)?
            }
            RawFrame::Decoded(image) => {
                check_frame_size("frame", image.dimensions(), limits.max_image_pixels)?;
                image
            }
        };
        resized.push(model_frame(&image, limits));
        if keep_last && i + 1 == n {
            last = Some(Arc::new(image));
        }
    }
    Ok((resized, last))
}

/// The checked options of a task (defaults filled in).
pub struct Options {
    horizon: usize,
    steps: Option<usize>,
    seed: u64,
    include: Include,
    render: FrameRender,
}

impl Options {
    fn parse(task: TaskKind, raw: &RawOptions) -> Result<Self, RequestError> {
        let given = [
            ("horizon", raw.horizon.is_some()),
            ("steps", raw.steps.is_some()),
            ("seed", raw.seed.is_some()),
            ("include", raw.include.is_some()),
            ("render", raw.render.is_some()),
        ];
        if let Some((name, _)) = given
            .iter()
            .find(|(name, given)| *given && !task.options().contains(name))
        {
            return Err(RequestError::malformed(
                name,
                format!(
                    "{name}: {} takes no `{name}` option (it takes: {})",
                    task.name(),
                    if task.options().is_empty() {
                        "none".to_string()
                    } else {
                        task.options().join(", ")
                    }
                ),
            ));
        }
        let horizon = match &raw.horizon {
            Some(v) => in_range("horizon", number("horizon", v)?, MAX_HORIZON)?,
            None => 1,
        };
        let steps = match &raw.steps {
            Some(v) => Some(in_range("steps", number("steps", v)?, MAX_STEPS)?),
            None => None,
        };
        let seed = match &raw.seed {
            Some(v) => number("seed", v)?,
            None => 0,
        };
        let include = Include::parse(raw.include.as_deref().unwrap_or(""))?;
        let render = FrameRender::parse(raw.render.as_deref().unwrap_or(""))?;
        Ok(Self {
            horizon,
            steps,
            seed,
            include,
            render,
        })
    }
}

/// What the newest frame's reconstruction adds to a session frame's answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Include {
    #[default]
    Nothing,
    Depth,
    Points,
}

impl Include {
    pub fn parse(text: &str) -> Result<Self, RequestError> {
        match text.trim().to_ascii_lowercase().as_str() {
            "" => Ok(Include::Nothing),
            "depth" => Ok(Include::Depth),
            "points" => Ok(Include::Points),
            _ => Err(RequestError::malformed(
                "include",
                format!("include: `{}` is not depth or points", quote(text)),
            )),
        }
    }
}

/// How a predict draws its frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FrameRender {
    /// The newest camera frame carried to each predicted frame's pose through its predicted
    /// depth, the decoded frame only where the camera did not see
    /// ([`crate::reproject`]); the decoded frame for a model without a camera.
    #[default]
    Reprojected,
    /// The RGB decoder's frame at the model's working size, resampled to the camera's.
    Decoded,
}

impl FrameRender {
    pub fn parse(text: &str) -> Result<Self, RequestError> {
        match text.trim().to_ascii_lowercase().as_str() {
            "" | "reprojected" => Ok(FrameRender::Reprojected),
            "decoded" => Ok(FrameRender::Decoded),
            _ => Err(RequestError::malformed(
                "render",
                format!("render: `{}` is not reprojected or decoded", quote(text)),
            )),
        }
    }

    /// As the option names it.
    pub fn name(self) -> &'static str {
        match self {
            FrameRender::Reprojected => "reprojected",
            FrameRender::Decoded => "decoded",
        }
    }
}

/// A non-negative integer.
fn number(name: &str, raw: &RawNumber) -> Result<u64, RequestError> {
    let not_a_number = |what: String| {
        RequestError::malformed(
            name,
            format!("{name}: {what} is not a non-negative integer"),
        )
    };
    match raw {
        RawNumber::Unsigned(v) => Ok(*v),
        RawNumber::Int(v) => u64::try_from(*v).map_err(|_| not_a_number(v.to_string())),
        RawNumber::Text(t) => t
            .trim()
            .parse::<u64>()
            .map_err(|_| not_a_number(format!("`{}`", quote(t)))),
        RawNumber::Other(what) => Err(not_a_number(quote(what))),
    }
}

fn in_range(name: &str, v: u64, max: usize) -> Result<usize, RequestError> {
    if v == 0 || v > max as u64 {
        return Err(RequestError::unacceptable(
            name,
            format!("{name}: {v} is out of range (1 to {max})"),
        ));
    }
    Ok(v as usize)
}

/// The `command` field; absent or empty means `unknown`.
pub fn parse_command(text: Option<&str>) -> Result<DrivingCommand, RequestError> {
    match text.map(str::trim) {
        None | Some("") => Ok(DrivingCommand::Unknown),
        Some(t) => t.parse().map_err(|_| {
            RequestError::malformed(
                "command",
                format!(
                    "unknown driving command `{}` (expected left, straight, right or unknown)",
                    quote(t)
                ),
            )
        }),
    }
}

fn parse_ego(raw: RawEgo) -> Result<EgoInput, RequestError> {
    match raw {
        RawEgo::Absent => Ok(EgoInput::default()),
        RawEgo::Json(text) if text.trim().is_empty() || text.trim() == "null" => {
            Ok(EgoInput::default())
        }
        RawEgo::Json(text) => parse_ego_json(&text),
        RawEgo::Given(ego) => Ok(ego),
    }
}

/// The `ego` JSON: one status object for every frame, or a list with one per frame. Parsed
/// once, as a value, so each problem names the entry at fault.
pub fn parse_ego_json(text: &str) -> Result<EgoInput, RequestError> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(|_| {
        RequestError::malformed("ego", format!("ego: not valid JSON: `{}`", quote(text)))
    })?;
    let one = |v: serde_json::Value, at: String| {
        serde_json::from_value::<EgoStatus>(v)
            .map_err(|e| RequestError::unacceptable("ego", format!("ego: {at}{e}")))
    };
    match value {
        serde_json::Value::Array(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, v)| one(v, format!("entry {i}: ")))
            .collect::<Result<Vec<_>, _>>()
            .map(EgoInput::PerFrame),
        v @ serde_json::Value::Object(_) => Ok(EgoInput::One(one(v, String::new())?)),
        _ => Err(RequestError::unacceptable(
            "ego",
            "ego: expected an ego status object or an array of them",
        )),
    }
}

#[cfg(test)]
mod tests;
