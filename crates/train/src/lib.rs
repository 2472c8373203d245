//! Training in Candle (`unidwm train`): the paper's recipe on the synthetic world.
//!
//! - Stage 0: the static encoder (a DC-AE-layout autoencoder) on rendered frames, then frozen,
//!   as the paper freezes its pretrained static encoder.
//! - Stage 1: dynamic encoder and decoders: ego L2, VGGT's confidence-weighted depth and point
//!   losses with their gradient term, RGB L1 with an edge term, plus lambda * SIGReg on z; then
//!   the geometry decoder alone on the frozen encoder's z (`geometry_refine_steps`).
//! - Stage 2: the frame-DiT and trajectory-DiT flow-matching losses (Eq. 9) on z from the
//!   stage-1 encoder, held fixed (a stop-gradient; see [`Trainer::world_loss`]); then the
//!   frame DiT alone, from its moving average (`frame_refine_steps`).
//!
//! Checkpoints (weights and AdamW moments) are written every `checkpoint_every` steps and at the
//! end of each stage, so an interrupted run resumes where it stopped.
//!
//! The trainer is split by concern: `options` (what a run does, and its checks), `trainer` (the
//! parameters and their initialisation), `schedule` (each step's objective, learning rate and
//! batch seeds), `stage0` (the static autoencoder), `stage1` (the dynamic encoder and decoders,
//! and the geometry refinement), `flow_losses` (the DiTs' flow-matching losses), `stage2`
//! (stage 2's rendered set and steps), `averages` (the DiTs' moving averages), `optimise`
//! (optimisers and their steps), `checkpoint` (checkpoints and resuming), `progress` (progress
//! display and reports), `export` (the model directory), `run` (the stages in order) and
//! `planner_tuning` (the trajectory DiT of a trained model alone, on closed-loop states).

pub mod data;
pub mod latents;
pub mod losses;
pub mod params;
pub mod planner_tuning;
pub mod sigreg;

mod averages;
mod checkpoint;
mod export;
mod flow_losses;
mod objective;
mod optimise;
mod options;
mod progress;
mod run;
mod schedule;
mod stage0;
mod stage1;
mod stage2;
mod trainer;

pub use flow_losses::PlannerItems;
pub use options::TrainOptions;
pub use planner_tuning::{tune_planner, PlannerTuning};
pub use progress::{StageReport, StepLosses};
pub use stage1::SIGREG_LAMBDA;
pub use trainer::Trainer;
pub use unidwm_sim::TRAIN_SEEDS;
