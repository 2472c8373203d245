//! What each step of a stage optimises, and which stage trains which component.

use unidwm_models::world_model::Component;

/// What a training step optimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Objective {
    /// Stage 0: the static autoencoder's reconstruction.
    Autoencoder,
    /// Stage 1: the dynamic encoder and decoders.
    World,
    /// Stage 1's last `geometry_refine_steps`: the geometry decoder alone, on the z of the
    /// frozen encoder (z does not change, so stage 2 is the same with or without it).
    GeometryRefinement,
    /// Stage 2: the DiTs' flow losses on the frozen z.
    Flows,
    /// Stage 2's last `frame_refine_steps`: the frame DiT alone, from its moving average.
    FrameRefinement,
}

impl Objective {
    /// The objective of `stage`'s steps (stage 1's refinement aside).
    pub(crate) fn of_stage(stage: usize) -> Self {
        match stage {
            0 => Objective::Autoencoder,
            1 => Objective::World,
            _ => Objective::Flows,
        }
    }

    pub(crate) fn stage(self) -> usize {
        match self {
            Objective::Autoencoder => 0,
            Objective::World | Objective::GeometryRefinement => 1,
            Objective::Flows | Objective::FrameRefinement => 2,
        }
    }

    /// The refinement that ends `stage`, if it has one.
    pub(crate) fn refinement_of(stage: usize) -> Option<Self> {
        match stage {
            1 => Some(Objective::GeometryRefinement),
            2 => Some(Objective::FrameRefinement),
            _ => None,
        }
    }

    /// The one component a refinement trains.
    pub(crate) fn refined_component(self) -> Option<Component> {
        match self {
            Objective::GeometryRefinement => Some(Component::GeometryDecoder),
            Objective::FrameRefinement => Some(Component::FrameDit),
            _ => None,
        }
    }

    /// Whether this objective's steps train `component` (for the DiTs' moving averages).
    pub(crate) fn trains(self, component: Component) -> bool {
        match self.refined_component() {
            Some(refined) => refined == component,
            None => first_stage(component) == self.stage(),
        }
    }

    /// The name reports give this objective's steps.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Objective::Autoencoder => "autoencoder",
            Objective::World => "world",
            Objective::GeometryRefinement => "geometry_refinement",
            Objective::Flows => "flows",
            Objective::FrameRefinement => "frame_refinement",
        }
    }

    pub(crate) fn describe(self) -> &'static str {
        match self {
            Objective::GeometryRefinement => "refining the geometry decoder on the frozen z",
            Objective::FrameRefinement => "refining the frame DiT from its moving average",
            Objective::Autoencoder => "the static autoencoder",
            Objective::World => "the dynamic encoder and decoders",
            Objective::Flows => "the DiTs' flow losses",
        }
    }
}

/// The first stage that trains component `name` (stage 1: encoder and decoders, 2: DiTs).
pub(crate) fn first_stage(component: Component) -> usize {
    if component.is_dit() {
        2
    } else {
        1
    }
}
