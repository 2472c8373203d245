//! Model definitions, one per file, each with its config struct.

pub mod blocks;
pub mod dcae;
pub mod dinov3;
pub mod dynamic_encoder;
pub mod ego_decoder;
pub mod flow;
pub mod frame_dit;
pub mod geometry_decoder;
pub mod layers;
pub mod pixel_decoder;
pub mod trajectory_dit;
pub mod world_model;
