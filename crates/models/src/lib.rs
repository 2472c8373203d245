//! The UniDWM networks, one per file, each with its config struct and built from a
//! checkpoint with the names its reference uses: the static encoders (DINOv3, DC-AE), the
//! dynamic encoder, the decoders, the two DiTs and the world model that holds them; strict
//! checkpoint loading and the frame preprocessing the encoders expect. Nothing here knows the
//! synthetic world, a request or a transport.

pub mod blocks;
pub mod checkpoint;
pub mod dcae;
pub mod dinov3;
pub mod dynamic_encoder;
pub mod ego_decoder;
pub mod flow;
pub mod frame_dit;
pub mod geometry_decoder;
pub mod image_input;
pub mod layers;
pub mod pixel_decoder;
pub mod static_encoder;
pub mod trajectory_dit;
pub mod vars;
pub mod weights;
pub mod world_model;
