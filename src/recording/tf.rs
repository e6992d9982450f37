//! The transform tree of a recording (`/tf_static`, `/tf`): each frame's latest pose in
//! its parent, and chains resolved to the base frame. No interpolation: a dynamic link
//! is taken at its latest message, which holds for the rigid sensor mounts a depth rig
//! needs (static in every logger that nexo knows); a chain that loops or does not reach
//! the base frame is an error that names the frames.

use std::collections::HashMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::msgs::TransformStamped;

/// Why a frame does not resolve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TfError {
    #[error("tf: frame {frame:?} has no chain to {base:?} (the chain ends at {end:?})")]
    Unconnected {
        frame: String,
        base: String,
        end: String,
    },
    #[error("tf: the chain from {frame:?} loops through {at:?}")]
    Loop { frame: String, at: String },
    #[error("tf: transform {parent:?} → {child:?} is not finite or its quaternion is not unit (norm {norm})")]
    Invalid {
        parent: String,
        child: String,
        norm: f64,
    },
}

/// tf2 names frames without a leading slash.
fn norm(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

#[derive(Debug, Clone, Default)]
pub struct TfTree {
    /// child → (parent, pose of child in parent).
    links: HashMap<String, (String, Isometry3<f64>)>,
}

impl TfTree {
    pub fn new() -> TfTree {
        TfTree::default()
    }

    /// Adds or replaces one link.
    pub fn insert(&mut self, t: &TransformStamped) -> Result<(), TfError> {
        let [x, y, z, w] = t.rotation;
        let q = Quaternion::new(w, x, y, z);
        let finite = q.coords.iter().chain(&t.translation).all(|v| v.is_finite());
        if !finite || (q.norm() - 1.0).abs() > 1e-3 {
            return Err(TfError::Invalid {
                parent: t.header.frame_id.clone(),
                child: t.child_frame_id.clone(),
                norm: q.norm(),
            });
        }
        let iso = Isometry3::from_parts(
            Translation3::new(t.translation[0], t.translation[1], t.translation[2]),
            UnitQuaternion::from_quaternion(q),
        );
        self.links.insert(
            norm(&t.child_frame_id).to_string(),
            (norm(&t.header.frame_id).to_string(), iso),
        );
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.links.len()
    }

    pub fn is_empty(&self) -> bool {
        self.links.is_empty()
    }

    /// The root of `frame`'s chain and the pose of `frame` in it.
    fn to_root(&self, frame: &str) -> Result<(String, Isometry3<f64>), TfError> {
        let mut at = frame.to_string();
        let mut pose = Isometry3::identity();
        let mut seen = vec![at.clone()];
        while let Some((parent, link)) = self.links.get(&at) {
            pose = link * pose;
            if seen.contains(parent) {
                return Err(TfError::Loop {
                    frame: frame.into(),
                    at: parent.clone(),
                });
            }
            seen.push(parent.clone());
            at = parent.clone();
        }
        Ok((at, pose))
    }

    /// The pose of `frame` in `base` (maps points of `frame` into `base`).
    pub fn resolve(&self, frame: &str, base: &str) -> Result<Isometry3<f64>, TfError> {
        let (frame, base) = (norm(frame), norm(base));
        if frame == base {
            return Ok(Isometry3::identity());
        }
        let (root_f, pose_f) = self.to_root(frame)?;
        let (root_b, pose_b) = self.to_root(base)?;
        if root_f != root_b {
            return Err(TfError::Unconnected {
                frame: frame.into(),
                base: base.into(),
                end: root_f,
            });
        }
        // Both poses are in the common root, whether base is an ancestor of the frame
        // (the common case) or on a sibling branch.
        Ok(pose_b.inverse() * pose_f)
    }
}

#[cfg(test)]
mod tests {
    use super::super::msgs::Header;
    use super::*;

    fn link(parent: &str, child: &str, t: [f64; 3], q: [f64; 4]) -> TransformStamped {
        TransformStamped {
            header: Header::from_ns(0, parent),
            child_frame_id: child.into(),
            translation: t,
            rotation: q,
        }
    }

    #[test]
    fn chains_loops_and_missing_links() {
        let mut tf = TfTree::new();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        // odom → base_link → cam (rotated 90° about z, 1 m forward) ; base_link → lidar.
        tf.insert(&link(
            "odom",
            "base_link",
            [10.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ))
        .unwrap();
        tf.insert(&link("base_link", "cam", [1.0, 0.0, 0.0], [0.0, 0.0, s, s]))
            .unwrap();
        tf.insert(&link(
            "/base_link",
            "lidar",
            [0.0, 0.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ))
        .unwrap();
        let p = tf.resolve("cam", "base_link").unwrap() * nalgebra::Point3::new(1.0, 0.0, 0.0);
        assert!((p - nalgebra::Point3::new(1.0, 1.0, 0.0)).norm() < 1e-12);
        // Through a sibling: cam in lidar.
        let p = tf.resolve("cam", "lidar").unwrap() * nalgebra::Point3::origin();
        assert!((p - nalgebra::Point3::new(1.0, 0.0, -2.0)).norm() < 1e-12);
        assert!(matches!(
            tf.resolve("radar", "base_link"),
            Err(TfError::Unconnected { .. })
        ));
        tf.insert(&link("cam", "odom", [0.0; 3], [0.0, 0.0, 0.0, 1.0]))
            .unwrap();
        assert!(matches!(
            tf.resolve("lidar", "base_link"),
            Err(TfError::Loop { .. })
        ));
        assert!(matches!(
            tf.insert(&link("a", "b", [0.0; 3], [0.0, 0.0, 0.0, 2.0])),
            Err(TfError::Invalid { .. })
        ));
    }
}
