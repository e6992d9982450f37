//! The network as nexo loads it: the shipped ONNX files, the contract they must meet, and
//! their preparation with tract.

pub mod anchor_prior;
pub mod attention;
mod contract;
pub mod conv;
pub mod deconv;
pub mod depthwise;
pub mod layer_norm;
pub mod linear;
mod load;
pub mod passes;
pub mod patch_embed;
pub mod plane_deconv;
pub mod pointwise;
pub mod product_layout;
pub mod tent_sample;

pub use contract::{DepthQuantity, ModelContract, Precision};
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

/// The shipped f32 network (empty in a build without the `embedded-networks` feature).
#[cfg(feature = "embedded-networks")]
pub static EMBEDDED_F32: &[u8] = include_bytes!("../../models/nexo-small.onnx");
#[cfg(not(feature = "embedded-networks"))]
pub static EMBEDDED_F32: &[u8] = &[];
/// The shipped int8 network (empty when the build had none, or without the
/// `embedded-networks` feature).
#[cfg(all(nexo_int8, feature = "embedded-networks"))]
pub static EMBEDDED_INT8: &[u8] = include_bytes!("../../models/nexo-small-int8.onnx");
#[cfg(not(all(nexo_int8, feature = "embedded-networks")))]
pub static EMBEDDED_INT8: &[u8] = &[];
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
                let net = match p {
                    Precision::F32 => EMBEDDED_F32,
                    Precision::Int8 => EMBEDDED_INT8,
                };
                if net.is_empty() {
                    let reason = if cfg!(feature = "embedded-networks") {
                        "this build ships no int8 model (models/nexo-small-int8.onnx was absent)"
                    } else {
                        "this build has no embedded networks (built without the \
                         `embedded-networks` feature): give the network as a file or as bytes"
                    };
                    return Err(crate::Error::Model {
                        path: format!("<embedded {}>", p.name()),
                        reason: reason.into(),
                    });
                }
                Ok((
                    (format!("<embedded {}>", p.name()), net.to_vec()),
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
            assert_eq!(net, EMBEDDED_F32);
            assert!(!net.is_empty());
        } else {
            assert!(EMBEDDED_F32.is_empty() && EMBEDDED_INT8.is_empty());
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
