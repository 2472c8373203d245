//! The planner's closed-loop training data, DAgger-style (Ross et al., 2011): the model drives
//! the sim car, and at every state it reaches the sim's expert, run from that state
//! ([`ExpertPlanner`]), says what it should have planned. Open-loop training only ever shows the model the expert's own states; once its
//! plans move the car it meets states the expert never drove (late into a turn, a metre off the
//! lane centre, too close behind a lead) and nothing taught it how to recover from them.
//!
//! [`DaggerPlanner`] plans as a streaming session of the model does (the same window, ego
//! status, command and sampling, through the runtime's own pipeline calls) and keeps, per state,
//! what the trajectory DiT read (the current frame's z, the window's ego status, the command)
//! with the expert's plan as the target: [`PlannerItems`] for
//! [`unidwm_train::tune_planner`]. A share of the steps follows the teacher instead of the
//! model (DAgger's beta), so the states also cover the expert's own and the episodes, which end
//! at a collision or on leaving the road, last long enough to reach junctions.

use std::collections::VecDeque;

use candle_core::Tensor;

use super::{ego_status, observed_frame, plan_of, MODEL_PLANNER};
use unidwm_core::domain::EgoStatus;
use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;
use unidwm_eval::closed_loop::{ExpertPlanner, Observation, Plan, Planner};
use unidwm_eval::EgoStatusInput;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::Sampling;
use unidwm_train::PlannerItems;

/// The model drives (or, at a `teacher_share` of its steps, the expert does), and every
/// state of a full window is kept with the expert's plan.
pub struct DaggerPlanner<'a> {
    pipeline: &'a Pipeline,
    teacher: ExpertPlanner<'a>,
    teacher_share: f64,
    rng: Rng,
    /// The session's window: each frame's static tokens `[1, 1, l, c]` and ego status.
    window: VecDeque<(Tensor, EgoStatus)>,
    items: Vec<PlannerItems>,
}

impl<'a> DaggerPlanner<'a> {
    pub fn new(
        pipeline: &'a Pipeline,
        teacher: ExpertPlanner<'a>,
        teacher_share: f64,
        seed: u64,
    ) -> Result<Self> {
        if !(0.0..=1.0).contains(&teacher_share) {
            return Err(Error::invalid(format!(
                "--teacher-share {teacher_share}: a share is between 0 and 1"
            )));
        }
        Ok(Self {
            pipeline,
            teacher,
            teacher_share,
            rng: Rng::for_name(seed, "dagger"),
            window: VecDeque::new(),
            items: Vec::new(),
        })
    }

    /// The states kept so far, one item each.
    pub fn items(&self) -> Result<Option<PlannerItems>> {
        if self.items.is_empty() {
            return Ok(None);
        }
        Ok(Some(PlannerItems::cat(
            &self.items.iter().collect::<Vec<_>>(),
        )?))
    }

    /// The model's plan from the window with the new frame, as a session's push makes it
    /// (`unidwm_runtime::push::PushRequest::run`), and the item of this state when the window
    /// is full.
    fn model_plan(
        &mut self,
        observation: &Observation<'_>,
        target: &Plan,
    ) -> Result<(Plan, Option<PlannerItems>)> {
        let pipeline = self.pipeline;
        let frames = pipeline.model_frames(std::slice::from_ref(observed_frame(observation)?));
        let tokens = pipeline.static_tokens(&frames)?;
        self.window.push_back((tokens, ego_status(observation)));
        let history = pipeline.limits().history_frames;
        while self.window.len() > history {
            self.window.pop_front();
        }
        let tokens = Tensor::cat(&self.window.iter().map(|(t, _)| t).collect::<Vec<_>>(), 1)?;
        let ego: Vec<EgoStatus> = self.window.iter().map(|(_, e)| *e).collect();
        let enc = pipeline.encode_window(&tokens, &ego, observation.command)?;
        let sampling = Sampling::new(None, 0).map_err(|e| Error::internal(e.message))?;
        let plan = plan_of(&pipeline.plan_encoded(&enc, &sampling)?.trajectory.poses)?;
        let item = if self.window.len() == history && !observation.warmup {
            let n = enc.latent.dim(1)?;
            let future: Vec<f32> = target.iter().flatten().copied().collect();
            Some(PlannerItems {
                z: enc.latent.narrow(1, n - 1, 1)?.squeeze(1)?,
                ego: enc.ego_status.clone(),
                command: enc.command.clone(),
                future: Tensor::from_vec(future, (1, target.len(), 3), enc.latent.device())?,
            })
        } else {
            None
        };
        Ok((plan, item))
    }
}

impl Planner for DaggerPlanner<'_> {
    fn name(&self) -> String {
        format!("{MODEL_PLANNER}-dagger")
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let target = self.teacher.plan(observation)?;
        let (plan, item) = self.model_plan(observation, &target)?;
        self.items.extend(item);
        Ok(if self.rng.uniform() < self.teacher_share {
            target
        } else {
            plan
        })
    }
}

/// The open-loop data the model was trained on, as planner items: the sim sequences of
/// `seeds` (the expert's states, with the sim's own future poses as the targets), encoded by
/// `pipeline`'s model as stage 2 encoded them, once per ego-status input of `inputs` (the
/// static tokens computed once). Tuning on these beside the closed-loop states keeps what the
/// planner knew of the expert's own states; with [`EgoStatusInput::Steady`] the same states
/// come without the trend of the recorded status, so braking and turning must be read from the
/// camera, as in the loop, where the status is the car's own.
pub fn expert_items(
    pipeline: &Pipeline,
    seeds: std::ops::Range<u64>,
    inputs: &[EgoStatusInput],
) -> Result<Vec<PlannerItems>> {
    use rayon::prelude::*;
    let cfg = pipeline.config();
    let (height, width) = (cfg.input.height, cfg.input.width);
    let seeds: Vec<u64> = seeds.collect();
    let mut parts: Vec<Vec<PlannerItems>> = inputs.iter().map(|_| Vec::new()).collect();
    for chunk in seeds.chunks(32) {
        let samples: Vec<unidwm_sim::Sample> = chunk
            .par_iter()
            .map(|&seed| unidwm_sim::sample(seed, height, width))
            .collect::<Result<_>>()?;
        for sample in &samples {
            for (set, item) in parts.iter_mut().zip(expert_item(pipeline, sample, inputs)?) {
                set.push(item);
            }
        }
    }
    parts
        .iter()
        .map(|set| PlannerItems::cat(&set.iter().collect::<Vec<_>>()))
        .collect()
}

/// One sequence's items, one per input of `inputs`: its history through the static and
/// dynamic encoders with the ego status as the input gives it, its command and its future.
fn expert_item(
    pipeline: &Pipeline,
    sample: &unidwm_sim::Sample,
    inputs: &[EgoStatusInput],
) -> Result<Vec<PlannerItems>> {
    let n = sample.images.len() - 1;
    let frames = pipeline.model_frames(&sample.images[..n]);
    let tokens = pipeline.static_tokens(&frames)?;
    let device = tokens.device();
    let dim = unidwm_core::domain::EGO_STATUS_DIM;
    let poses = sample.future.len() / 3;
    let command = Tensor::from_vec(sample.command.one_hot().to_vec(), (1, 4), device)?;
    let future = Tensor::from_vec(sample.future.clone(), (1, poses, 3), device)?;
    inputs
        .iter()
        .map(|input| {
            let ego = Tensor::from_vec(
                status_rows(&sample.ego[..n * dim], *input),
                (1, n, dim),
                device,
            )?;
            let z = pipeline.dynamic(&tokens, &ego)?;
            Ok(PlannerItems {
                z: z.narrow(1, n - 1, 1)?.squeeze(1)?,
                ego,
                command: command.clone(),
                future: future.clone(),
            })
        })
        .collect()
}

/// Rows of the model's ego-status input (motion, then the command's one-hot) with the motion
/// as `input` gives it; the commands stay.
fn status_rows(rows: &[f32], input: EgoStatusInput) -> Vec<f32> {
    let dim = unidwm_core::domain::EGO_STATUS_DIM;
    let motion: Vec<EgoStatus> = rows
        .chunks_exact(dim)
        .map(|r| EgoStatus::from_values([r[0], r[1], r[2], r[3]]))
        .collect();
    let mut out = rows.to_vec();
    for (row, status) in out.chunks_exact_mut(dim).zip(input.applied(motion)) {
        row[..4].copy_from_slice(&status.values());
    }
    out
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;
    use crate::drive::InProcessModel;
    use crate::embedded::embedded_model;
    use unidwm_eval::closed_loop::{run_episode, EpisodeOptions, EpisodeRecord};
    use unidwm_kernels::precision::Compute;
    use unidwm_sim::{Episode, TRAIN_SEEDS};

    const STEPS: usize = 6;

    fn dagger_episode(
        pipeline: &Pipeline,
        episode: &Episode,
        share: f64,
    ) -> (EpisodeRecord, PlannerItems) {
        let mut planner =
            DaggerPlanner::new(pipeline, ExpertPlanner::new(episode), share, 1).unwrap();
        let opts = EpisodeOptions {
            steps: STEPS,
            ..EpisodeOptions::default()
        };
        let record = run_episode(episode, &mut planner, &opts).unwrap();
        (record, planner.items().unwrap().expect("items"))
    }

    /// With no teacher steps the DAgger planner drives exactly as the model's streaming
    /// session does; with all of them, exactly as the expert does. Either way each state
    /// after the warm-up is kept once, with the expert's plan as its target and what the
    /// trajectory DiT read of it.
    #[test]
    fn it_drives_as_the_session_or_the_teacher_and_keeps_the_teachers_plans() {
        let episode = Episode::new(TRAIN_SEEDS.start + 41, None).unwrap();
        let opts = EpisodeOptions {
            steps: STEPS,
            ..EpisodeOptions::default()
        };
        let pipeline = Pipeline::new(embedded_model(&Device::Cpu, Compute::F32).unwrap());
        let model = InProcessModel::load(None, Compute::F32).unwrap();
        let session = run_episode(&episode, &mut model.planner().unwrap(), &opts).unwrap();
        let expert = run_episode(&episode, &mut ExpertPlanner::new(&episode), &opts).unwrap();
        assert_ne!(session.poses, expert.poses, "the test needs two drives");

        let (driven, items) = dagger_episode(&pipeline, &episode, 0.0);
        assert_eq!(driven.poses, session.poses);
        let (taught, taught_items) = dagger_episode(&pipeline, &episode, 1.0);
        assert_eq!(taught.poses, expert.poses);

        for (record, items) in [(&taught, &taught_items), (&driven, &items)] {
            assert_eq!(items.len(), record.steps.len());
            let futures = items.future.to_vec3::<f32>().unwrap();
            if std::ptr::eq(record, &taught) {
                for (step, future) in record.steps.iter().zip(&futures) {
                    let plan: Vec<Vec<f32>> = step.plan.iter().map(|p| p.to_vec()).collect();
                    assert_eq!(&plan, future, "at t = {}", step.t);
                }
            }
            let (_, tokens, channels) = items.z.dims3().unwrap();
            let cfg = pipeline.config();
            assert_eq!(channels, cfg.trajectory_dit.latent_dim);
            assert!(tokens > 1);
            let history = pipeline.limits().history_frames;
            assert_eq!(items.ego.dims3().unwrap(), (record.steps.len(), history, 8));
            assert_eq!(items.command.dims2().unwrap(), (record.steps.len(), 4));
        }
        // Where the drives part, the states differ, and so do the expert's plans for them.
        let last = |i: &PlannerItems| i.future.get(i.len() - 1).unwrap().to_vec2::<f32>().unwrap();
        assert_ne!(last(&items), last(&taught_items));
    }

    /// An open-loop item holds what the served planner reads when the sequence's frames, ego
    /// statuses and command arrive as a plan request: the same z, ego status and command, with
    /// the statuses as recorded or made steady.
    #[test]
    fn expert_items_hold_what_a_plan_request_of_the_sequence_reads() {
        use unidwm_core::domain::{EgoInput, EgoStatus};
        use unidwm_runtime::request::{validate, PlanRequest, RawEgo, RawFrame, RawRequest};

        let pipeline = Pipeline::new(embedded_model(&Device::Cpu, Compute::F32).unwrap());
        let seed = TRAIN_SEEDS.start + 700_003;
        let inputs = [EgoStatusInput::Recorded, EgoStatusInput::Steady];
        let mut sets = expert_items(&pipeline, seed..seed + 2, &inputs).unwrap();
        assert_eq!(sets.len(), 2, "one set per input");
        let (steady, items) = (sets.pop().unwrap(), sets.pop().unwrap());
        assert_eq!(items.len(), 2);
        let cfg = pipeline.config();
        let sample = unidwm_sim::sample(seed, cfg.input.height, cfg.input.width).unwrap();
        let n = sample.images.len() - 1;
        let statuses = sample.ego[..n * 8]
            .chunks_exact(8)
            .map(|r| EgoStatus {
                velocity: [r[0], r[1]],
                acceleration: [r[2], r[3]],
                command: None,
            })
            .collect::<Vec<EgoStatus>>();
        for (items, input) in [(&items, inputs[0]), (&steady, inputs[1])] {
            let raw = RawRequest {
                frames: sample.images[..n]
                    .iter()
                    .map(|i| RawFrame::Decoded(i.clone()))
                    .collect(),
                ego: RawEgo::Given(EgoInput::PerFrame(input.applied(statuses.clone()))),
                command: Some(sample.command.name().to_string()),
                options: Default::default(),
            };
            let request: PlanRequest = validate(raw, &pipeline.limits()).unwrap();
            let enc = pipeline.encode(&request.history).unwrap();
            let close = |a: &Tensor, b: &Tensor, what: &str| {
                let gap = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                let gap = gap.to_scalar::<f32>().unwrap();
                assert!(
                    gap <= 1e-5,
                    "{} input: {what} differs by {gap}",
                    input.name()
                );
            };
            let z = enc.latent.narrow(1, n - 1, 1).unwrap().squeeze(1).unwrap();
            close(&items.z.narrow(0, 0, 1).unwrap(), &z, "z");
            close(
                &items.ego.narrow(0, 0, 1).unwrap(),
                &enc.ego_status,
                "the ego status",
            );
            close(
                &items.command.narrow(0, 0, 1).unwrap(),
                &enc.command,
                "the command",
            );
            let future: Vec<f32> = items
                .future
                .get(0)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(future, sample.future);
        }
        // The steady input is a different state: the same frames, another z.
        let gap = (&items.z - &steady.z)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(gap.to_scalar::<f32>().unwrap() > 1e-3);
    }
}
