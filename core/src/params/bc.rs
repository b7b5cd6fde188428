//! `train_bc` (stage 4): one behaviour-cloning policy over a variant's shards, and the variant's choices that its
//! evaluation repeats (its input, the estimate's source and filter).

use super::encoder::EncoderParams;
use super::is_default;
use crate::learn::BcConfig;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainBcParams {
    /// The campaign's name for the variant.
    pub variant: String,
    /// Training layouts per task (the row of the scaling sweep).
    pub train_layouts: usize,
    pub input: Input,
    /// The variant's encoder (`null` for the inputs that read the episode shards).
    #[serde(default)]
    pub encoder: Option<EncoderParams>,
    /// Whether the shards were rendered with visual and semantic randomization.
    pub augmentation: bool,
    pub episodes: Episodes,
    pub seed: u64,
    pub bc: BcConfig,
    /// `estimated-state`: where the object DoFs sit in each camera's estimate (the encoder's `state_targets`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dofs_at: Option<usize>,
    /// `estimated-state`: which DoFs come from the cameras (all, or the task's joint alone).
    #[serde(default, skip_serializing_if = "is_default")]
    pub estimate: Estimate,
    /// `estimated-state`: smooth the estimate along each episode with a filter fitted on these shards.
    #[serde(default, skip_serializing_if = "is_default")]
    pub filter: Filter,
    /// `estimated-state`: the calibration also reads where the hand is from each joint's handle.
    #[serde(default, skip_serializing_if = "is_default")]
    pub grasp: bool,
    /// `fine-tuned`: how the encoder trains through the BC loss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fine_tune: Option<FineTuneParams>,
    /// `estimated-state`: false for the control that ignores the cameras (the calibration fitted on no camera
    /// reading, so the estimate is the prior, the filter and the grasp cues alone). Absent means true.
    #[serde(default = "super::yes", skip_serializing_if = "super::is_true")]
    pub cameras: bool,
}

/// The name the jobs that apply a fine-tuned policy's own encoder give it: `<variant>` and this.
pub const FINE_TUNED_SUFFIX: &str = " (fine-tuned by BC)";

impl TrainBcParams {
    /// The encoder a `fine-tuned` policy's training writes (its `encoder` output), as the jobs that apply it
    /// (its evaluations, its probe's embeddings) name it; `None` for every other input.
    pub fn tuned_encoder(&self) -> Option<EncoderParams> {
        match (self.input, &self.encoder) {
            (Input::FineTuned, Some(e)) => Some(EncoderParams {
                name: format!("{}{FINE_TUNED_SUFFIX}", self.variant),
                weights: super::encoder::WeightsParams::Trained,
                ..e.clone()
            }),
            _ => None,
        }
    }
}

/// What a policy reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Input {
    /// Every camera's embedding (the variant names its encoder).
    #[default]
    Embeddings,
    /// The simulator state (the paper's state-based upper reference).
    State,
    /// Nothing of the scene: the 44-dim context and the robot's proprioception alone (the blind ablation, the floor
    /// a visual policy must beat).
    Proprio,
    /// The part of the simulator state a frame shows (robot q, object DoFs, TCP), the joint velocities and the
    /// context: the ceiling of a policy on a perfect visible-state encoder (`state_targets = "visible"`).
    #[serde(rename = "visible-state")]
    VisibleState,
    /// `visible-state` and each object's goal error (its goal, in the context, minus its DoF).
    #[serde(rename = "visible-goals")]
    VisibleGoals,
    /// State estimation from the cameras: a supervised encoder's estimate of the object DoFs (`weights =
    /// "state"`, `head_output = true`), calibrated on the policy's training rows, rebuilt with the proprioception
    /// and the context into the state policy's input. Not the paper's method.
    #[serde(rename = "estimated-state")]
    EstimatedState,
    /// Every camera's frames through the variant's encoder, trained through the BC loss from its weights (the
    /// paper's fine-tuned representation). The job also writes the fine-tuned encoder, which the evaluation applies.
    #[serde(rename = "fine-tuned")]
    FineTuned,
}

/// How a `fine-tuned` variant's encoder trains through the BC loss.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneParams {
    /// The encoder's last units that train, the stem counting as the first (the small encoder has 4); absent:
    /// all of them. The others keep the starting weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_units: Option<usize>,
    /// The encoder's peak learning rate (the policy's is `[train.bc] lr`; both follow its schedule).
    #[serde(default = "FineTuneParams::default_encoder_lr")]
    pub encoder_lr: f64,
    /// Each training frame shifted by up to this many pixels in x and y, edges repeated (DrQ's and robomimic's
    /// random shift); 0 (the default): the frames as rendered.
    #[serde(default, skip_serializing_if = "super::is_default")]
    pub shift: usize,
}

impl FineTuneParams {
    fn default_encoder_lr() -> f64 {
        1e-4
    }
}

impl Default for FineTuneParams {
    fn default() -> Self {
        FineTuneParams {
            last_units: None,
            encoder_lr: FineTuneParams::default_encoder_lr(),
            shift: 0,
        }
    }
}

impl Input {
    /// The name the campaign file and the job's parameters give it.
    pub fn name(self) -> &'static str {
        match self {
            Input::Embeddings => "embeddings",
            Input::State => "state",
            Input::Proprio => "proprio",
            Input::VisibleState => "visible-state",
            Input::VisibleGoals => "visible-goals",
            Input::EstimatedState => "estimated-state",
            Input::FineTuned => "fine-tuned",
        }
    }

    /// Whether the policy reads embedding shards (and so names an encoder) rather than the episode shards.
    pub fn reads_embeddings(self) -> bool {
        matches!(self, Input::Embeddings | Input::EstimatedState)
    }

    /// Whether the policy names an encoder: it reads embedding shards, or trains the encoder on the frames.
    pub fn names_encoder(self) -> bool {
        self.reads_embeddings() || self == Input::FineTuned
    }
}

/// Which recorded episodes become training rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Episodes {
    /// Those the expert solved (the reference rule: more than 5 solved steps).
    #[default]
    Successful,
    All,
}

/// Which object DoFs an estimated state takes from the cameras.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimate {
    /// All 15.
    #[default]
    All,
    /// The task's joint alone; every other DoF at its goal in the context (where the objects the task does not
    /// name start, and must stay: the success rule fails an episode that moves them). An ablation that tells the
    /// cost of the cameras' noise on the other objects' joints from the cost of their reading of the task's own.
    Target,
}

/// Whether an estimated state is smoothed along its episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Filter {
    /// Each frame's estimate on its own.
    #[default]
    None,
    /// `cacti_models::dof_filter`: a moving average per DoF whose gain is fitted on the policy's shards.
    Ema,
    /// `cacti_models::contact_filter`: a Kalman filter per DoF from the task's start, its process noise gated by
    /// the hand's nearness to the joint's handle, fitted on the policy's shards.
    Contact,
}
