//! The network as nexo loads it: the shipped ONNX files, the contract they must meet, and
//! their preparation with tract.

pub mod anchor_bias;
pub mod anchor_prior;
pub mod attention;
mod contract;
pub mod conv;
pub mod conv_int8;
pub mod deconv;
pub mod depth_to_space;
pub mod depthwise;
mod embedded;
mod lanes;
pub mod layer_norm;
pub mod linear;
pub mod linear_group;
mod load;
pub mod map_chain;
pub mod passes;
mod patch;
pub mod patch_embed;
pub mod plane_deconv;
pub mod pointwise;
pub mod product_layout;
pub mod tent_sample;
pub mod thread_scratch;
pub mod up_stage;

pub use contract::{DepthQuantity, ModelContract, Precision};
pub use embedded::{embedded_network, has_embedded_network};
pub use load::{by_op, ErpeMlp, Network, NetworkPlan, NodeProfile, OpProfile, PlanOptions};

use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where the two ONNX files come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// The models compiled into nexo (`models/` at build time).
    Embedded(Precision),
    /// Files on disk: the network and the ERPE MLP.
    Files { network: PathBuf, erpe_mlp: PathBuf },
    /// Models already in memory (on a vehicle, a blob whose signature was checked before it
    /// reached nexo): the network, and the ERPE MLP or, when `None`, the embedded one.
    Bytes {
        network: Arc<[u8]>,
        erpe_mlp: Option<Arc<[u8]>>,
    },
}

/// The shipped ERPE MLP.
pub static EMBEDDED_ERPE_MLP: &[u8] = include_bytes!("../../models/erpe_mlp.onnx");

/// A model file's display name and contents.
pub type NamedBytes = (String, Vec<u8>);

impl ModelSource {
    /// A network file; the ERPE MLP is looked for beside it (`erpe_mlp.onnx`).
    pub fn file(network: impl AsRef<Path>) -> ModelSource {
        let network = network.as_ref().to_path_buf();
        let erpe_mlp = network.with_file_name("erpe_mlp.onnx");
        ModelSource::Files { network, erpe_mlp }
    }

    /// Parses a CLI model argument: `f32`, `int8` (embedded) or a path.
    pub fn parse(spec: &str) -> ModelSource {
        match spec {
            "f32" | "embedded" => ModelSource::Embedded(Precision::F32),
            "int8" => ModelSource::Embedded(Precision::Int8),
            path => ModelSource::file(path),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            ModelSource::Embedded(p) => format!("embedded nexo-small ({})", p.name()),
            ModelSource::Files { network, .. } => network.display().to_string(),
            ModelSource::Bytes { network, .. } => format!("<memory: {} bytes>", network.len()),
        }
    }

    /// (name, bytes) of the network and of the ERPE MLP.
    pub fn read(&self) -> crate::Result<(NamedBytes, NamedBytes)> {
        let read = |p: &Path| {
            std::fs::read(p)
                .map(|b| (p.display().to_string(), b))
                .map_err(|e| crate::Error::Model {
                    path: p.display().to_string(),
                    reason: e.to_string(),
                })
        };
        match self {
            ModelSource::Embedded(p) => {
                let net = embedded_network(*p)?;
                Ok((
                    (format!("<embedded {}>", p.name()), net),
                    (
                        "<embedded erpe_mlp>".to_string(),
                        EMBEDDED_ERPE_MLP.to_vec(),
                    ),
                ))
            }
            ModelSource::Files { network, erpe_mlp } => Ok((read(network)?, read(erpe_mlp)?)),
            ModelSource::Bytes { network, erpe_mlp } => Ok((
                ("<memory network>".to_string(), network.to_vec()),
                match erpe_mlp {
                    Some(m) => ("<memory erpe_mlp>".to_string(), m.to_vec()),
                    None => (
                        "<embedded erpe_mlp>".to_string(),
                        EMBEDDED_ERPE_MLP.to_vec(),
                    ),
                },
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With the `embedded-networks` feature the shipped f32 network is in the library;
    /// without it, asking for it is a typed model error that says why, and the ERPE MLP is
    /// still there for networks given as bytes.
    #[test]
    fn the_embedded_networks_follow_the_feature() {
        let embedded = ModelSource::Embedded(Precision::F32).read();
        if cfg!(feature = "embedded-networks") {
            let ((_, net), _) = embedded.unwrap();
            assert_eq!(net, embedded_network(Precision::F32).unwrap());
            assert!(!net.is_empty());
        } else {
            assert!(!has_embedded_network(Precision::F32));
            assert!(!has_embedded_network(Precision::Int8));
            match embedded {
                Err(crate::Error::Model { reason, .. }) => {
                    assert!(reason.contains("embedded-networks"), "{reason}")
                }
                other => panic!("expected a model error, got {:?}", other.map(|_| ())),
            }
        }
        let bytes = ModelSource::Bytes {
            network: Arc::from(&b"not onnx"[..]),
            erpe_mlp: None,
        };
        let (_, (_, mlp)) = bytes.read().unwrap();
        assert!(!mlp.is_empty());
        assert_eq!(mlp, EMBEDDED_ERPE_MLP);
    }
}
