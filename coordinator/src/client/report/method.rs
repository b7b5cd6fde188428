//! What a policy's method is, decided by what it reads and where its encoder's weights come from, never by the
//! variant's name: the report prints a paper figure only beside a row whose method is the paper's, and labels every
//! other row for what it is (an ablation, a privileged ceiling, state estimation from the cameras).

use serde::Serialize;
use serde_json::Value;

/// A policy's method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The simulator state: the paper's state-based reference.
    State,
    /// Frozen embeddings of an encoder trained by MoCo on the campaign's own frames: the paper's in-domain row.
    FrozenInDomain,
    /// Frozen embeddings of an encoder that never saw kitchen frames (MoCo on photographs, or user-supplied
    /// pretrained weights): the paper's out-of-domain row.
    FrozenOutOfDomain,
    /// Frozen embeddings of the ImageNet-pretrained EfficientNet-Lite0 (`weights:efficientnet-lite0`): the paper's
    /// out-of-domain row with an internet-pretrained network, as its R3M is.
    FrozenImageNet,
    /// Frozen embeddings of MoCo trained on the 14 bundled photographs: out-of-domain, but no internet-scale
    /// pretraining (the out-of-domain row until 2026-12-24), so an ablation without the paper's figure.
    FrozenPhotos,
    /// One of the two above trained on shards rendered without randomization: the paper's no-augmentation ablation,
    /// which has no figure in its Table 1.
    NoAugmentation,
    /// Frozen embeddings of a randomly initialised encoder: a floor for the learned encoders.
    FrozenRandom,
    /// Embeddings of an encoder trained to regress the simulator state (privileged labels): not the paper's.
    Supervised,
    /// The state input rebuilt from a supervised encoder's estimate (calibration, filters): state estimation from
    /// the cameras, not the paper's method.
    StateEstimation,
    /// Frozen embeddings of an encoder whose MoCo training started from another encoder's weights (`init`): a
    /// fine-tuning by MoCo, not the paper's fine-tuning through the BC loss, so no paper figure.
    FineTunedMoco,
    /// The encoder trained through the BC loss from in-domain MoCo weights: the paper's fine-tuned representation
    /// (its figures are the real robot's only, so no Sim figure).
    FineTunedInDomain,
    /// The same from weights that never saw kitchen frames (photographs, pretrained).
    FineTunedOutOfDomain,
    /// The same from random weights: not the paper's (it fine-tunes a trained encoder), and of no domain.
    FineTunedRandom,
    /// A state estimation's control: the same filter, prior and grasp cues with the cameras ignored.
    CamerasIgnored,
    /// The part of the simulator state a frame shows (privileged): a ceiling for a perfect encoder.
    VisibleState,
    /// The context and proprioception alone: the floor a visual policy must beat.
    Blind,
    /// Frozen embeddings of an encoder whose weights an `[[exec]]` stage wrote (`pretrained = "exec:..."`): the
    /// campaign's own training code, on whatever data it chose, so neither of the paper's rows and no figure.
    FrozenExec,
    /// The same encoder trained through the BC loss from those weights.
    FineTunedExec,
    /// Not enough in the job's parameters to tell.
    Unknown,
}

impl Method {
    /// How the report labels the row.
    pub fn label(self) -> &'static str {
        match self {
            Method::State => "state (paper)",
            Method::FrozenInDomain => "frozen in-domain MoCo (paper)",
            Method::FrozenOutOfDomain => "frozen out-of-domain (paper)",
            Method::FrozenImageNet => {
                "out-of-domain: ImageNet-pretrained EfficientNet-Lite0, frozen (paper's R3M row)"
            }
            Method::FrozenPhotos => {
                "frozen MoCo on 14 bundled photographs (out-of-domain ablation)"
            }
            Method::NoAugmentation => "no augmentation (ablation)",
            Method::FrozenRandom => "frozen random encoder (ablation)",
            Method::FineTunedMoco => {
                "frozen MoCo fine-tuned from another encoder (not the paper's BC fine-tuning)"
            }
            Method::FineTunedInDomain => {
                "in-domain MoCo fine-tuned through the BC loss (paper's fine-tuned)"
            }
            Method::FineTunedOutOfDomain => {
                "out-of-domain weights fine-tuned through the BC loss (paper's fine-tuned)"
            }
            Method::FineTunedRandom => "random weights fine-tuned through the BC loss (ablation)",
            Method::Supervised => "supervised encoder, privileged labels (not the paper's)",
            Method::StateEstimation => "state estimation from cameras (not the paper's)",
            Method::CamerasIgnored => "state estimation with the cameras ignored (control)",
            Method::VisibleState => "privileged visible state (ceiling)",
            Method::Blind => "context + proprioception (floor)",
            Method::FrozenExec => "frozen encoder trained by the campaign's own code (exec)",
            Method::FineTunedExec => {
                "encoder trained by the campaign's own code (exec), fine-tuned through the BC loss"
            }
            Method::Unknown => "unknown",
        }
    }

    /// Table 1 of the paper (train %, held-out %) at Sim 10, 50 and 100, for the methods it has.
    pub fn paper_row(self) -> Option<[(f64, f64); 3]> {
        match self {
            Method::State => Some([(81.2, 14.1), (83.3, 31.6), (91.3, 47.2)]),
            Method::FrozenOutOfDomain | Method::FrozenImageNet => {
                Some([(51.3, 9.5), (64.7, 30.4), (62.0, 33.1)])
            }
            Method::FrozenInDomain => Some([(88.7, 18.8), (72.1, 30.2), (75.9, 38.4)]),
            _ => None,
        }
    }
}

/// The `pretrained` of the ImageNet EfficientNet-Lite0 the workers fetch from PyPI.
const IMAGENET_LITE0: &str = "weights:efficientnet-lite0";

/// What `source_of` answers for an encoder whose training started from another's weights.
pub const FINE_TUNED_SOURCE: &str = "fine-tuned";

/// The method of a `train_bc` job, from its parameters (`input`, `encoder`, `augmentation`) and, for an encoder
/// trained in the campaign, what the `train_encoder` job of that name trained on (`source_of(name)`: `shards`,
/// `photos` or `state`).
pub fn method_of<'a>(p: &Value, source_of: impl Fn(&str) -> Option<&'a str>) -> Method {
    if let Some(m) = exec_method(p) {
        return m;
    }
    let augmented = p["augmentation"].as_bool().unwrap_or(true);
    match p["input"].as_str().unwrap_or("embeddings") {
        "state" => Method::State,
        "proprio" => Method::Blind,
        "visible-state" | "visible-goals" => Method::VisibleState,
        "estimated-state" if p["cameras"] == false => Method::CamerasIgnored,
        "estimated-state" => Method::StateEstimation,
        "fine-tuned" => match p["encoder"]["weights"]["kind"].as_str() {
            Some("trained") => match p["encoder"]["name"].as_str().and_then(source_of) {
                Some("shards") => Method::FineTunedInDomain,
                Some("photos" | FINE_TUNED_SOURCE) => Method::FineTunedOutOfDomain,
                _ => Method::Unknown,
            },
            Some("pretrained") => Method::FineTunedOutOfDomain,
            Some("random") => Method::FineTunedRandom,
            _ => Method::Unknown,
        },
        "embeddings" => {
            let frozen = match p["encoder"]["weights"]["kind"].as_str() {
                Some("random") => return Method::FrozenRandom,
                Some("pretrained") => match p["encoder"]["weights"]["uri"].as_str() {
                    Some(IMAGENET_LITE0) => Method::FrozenImageNet,
                    _ => Method::FrozenOutOfDomain,
                },
                Some("trained") => match p["encoder"]["name"].as_str().and_then(source_of) {
                    Some("shards") => Method::FrozenInDomain,
                    Some("photos") => Method::FrozenPhotos,
                    Some(FINE_TUNED_SOURCE) => Method::FineTunedMoco,
                    Some("state") => return Method::Supervised,
                    _ => return Method::Unknown,
                },
                _ => return Method::Unknown,
            };
            if augmented {
                frozen
            } else {
                Method::NoAugmentation
            }
        }
        _ => Method::Unknown,
    }
}

/// A policy on an encoder whose weights an `[[exec]]` stage wrote (`exec:<stage>/<file>`): labelled for that,
/// whatever the stage trained on (the report's encoder lineage names the stage, the file and the job).
fn exec_method(p: &Value) -> Option<Method> {
    let uri = p["encoder"]["weights"]["uri"].as_str()?;
    cacti_core::params::exec_weights(uri)?.ok()?;
    match p["input"].as_str().unwrap_or("embeddings") {
        "embeddings" => Some(Method::FrozenExec),
        "fine-tuned" => Some(Method::FineTunedExec),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn sources(name: &str) -> Option<&'static str> {
        match name {
            "moco" => Some("shards"),
            "ood" => Some("photos"),
            "sup" => Some("state"),
            "tuned" => Some(FINE_TUNED_SOURCE),
            _ => None,
        }
    }

    #[test]
    fn the_method_comes_from_the_inputs_and_the_weights_never_from_the_name() {
        let m = |p: Value| method_of(&p, sources);
        let enc = |name: &str, kind: &str| json!({"name": name, "arch": "small", "weights": {"kind": kind}});
        assert_eq!(m(json!({"variant": "x", "input": "state"})), Method::State);
        let moco =
            json!({"variant": "x", "input": "embeddings", "encoder": enc("moco", "trained")});
        assert_eq!(m(moco), Method::FrozenInDomain);
        let ood = json!({"input": "embeddings", "encoder": enc("ood", "trained")});
        assert_eq!(m(ood), Method::FrozenPhotos);
        assert!(Method::FrozenPhotos.paper_row().is_none());
        let lite0 = json!({"input": "embeddings", "encoder": {"name": "ood", "arch": "efficientnet_lite0",
            "weights": {"kind": "pretrained", "uri": "weights:efficientnet-lite0"}}});
        assert_eq!(m(lite0), Method::FrozenImageNet);
        assert_eq!(
            Method::FrozenImageNet.paper_row(),
            Method::FrozenOutOfDomain.paper_row()
        );
        let given = json!({"input": "embeddings", "encoder": enc("given", "pretrained")});
        assert_eq!(m(given), Method::FrozenOutOfDomain);
        let plain = json!({"input": "embeddings", "encoder": enc("moco", "trained"), "augmentation": false});
        assert_eq!(m(plain), Method::NoAugmentation);
        assert_eq!(
            m(json!({"input": "embeddings", "encoder": enc("r", "random")})),
            Method::FrozenRandom
        );
        assert_eq!(
            m(json!({"input": "embeddings", "encoder": enc("sup", "trained")})),
            Method::Supervised
        );
        let tuned = json!({"variant": "in-domain", "input": "embeddings", "encoder": enc("tuned", "trained")});
        assert_eq!(m(tuned), Method::FineTunedMoco);
        assert!(Method::FineTunedMoco.paper_row().is_none());
        // fine-tuned through the BC loss: by where its start's weights come from, no Sim figure
        let bc =
            |name: &str, kind: &str| json!({"input": "fine-tuned", "encoder": enc(name, kind)});
        assert_eq!(m(bc("moco", "trained")), Method::FineTunedInDomain);
        assert_eq!(m(bc("ood", "trained")), Method::FineTunedOutOfDomain);
        assert_eq!(m(bc("given", "pretrained")), Method::FineTunedOutOfDomain);
        assert_eq!(m(bc("r", "random")), Method::FineTunedRandom);
        assert!(Method::FineTunedRandom.paper_row().is_none());
        assert_eq!(m(bc("sup", "trained")), Method::Unknown);
        assert!(Method::FineTunedInDomain.paper_row().is_none());
        // a variant named like the paper's row, whose method is not the paper's, gets no paper figure
        let named = json!({"variant": "in-domain", "input": "estimated-state", "encoder": enc("sup", "trained")});
        assert_eq!(m(named), Method::StateEstimation);
        assert!(Method::StateEstimation.paper_row().is_none());
        assert!(Method::Supervised.paper_row().is_none());
        assert_eq!(m(json!({"input": "proprio"})), Method::Blind);
        let ignored =
            json!({"input": "estimated-state", "encoder": enc("sup", "trained"), "cameras": false});
        assert_eq!(m(ignored), Method::CamerasIgnored);
        assert_eq!(m(json!({"input": "visible-goals"})), Method::VisibleState);
    }

    #[test]
    fn a_policy_on_exec_weights_is_the_campaigns_own_training_without_a_paper_figure() {
        let exec = json!({"name": "mine", "arch": "small",
            "weights": {"kind": "pretrained", "uri": "exec:moco/encoder.safetensors"}});
        let m = |p: Value| method_of(&p, sources);
        let frozen = json!({"input": "embeddings", "encoder": exec});
        assert_eq!(m(frozen), Method::FrozenExec);
        let plain = json!({"input": "embeddings", "encoder": exec, "augmentation": false});
        assert_eq!(m(plain), Method::FrozenExec);
        let tuned = json!({"input": "fine-tuned", "encoder": exec});
        assert_eq!(m(tuned), Method::FineTunedExec);
        for method in [Method::FrozenExec, Method::FineTunedExec] {
            assert!(method.paper_row().is_none());
            assert!(method.label().contains("campaign's own code (exec)"));
        }
        // a checkpoint at a URL stays what it was
        let url = json!({"name": "given", "arch": "small",
            "weights": {"kind": "pretrained", "uri": "file:///w.safetensors"}});
        let given = json!({"input": "embeddings", "encoder": url});
        assert_ne!(m(given), Method::FrozenExec);
    }
}
