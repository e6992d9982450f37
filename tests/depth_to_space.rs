//! The depth head's pixel shuffles as nexo's operator (`NexoDepthToSpace`): both of the
//! shipped networks' taken (the depth and the confidence map), and the network's output
//! bitwise tract's own graph for them.

mod common;

use nexo::model::depth_to_space::{fused_depth_to_space, NexoDepthToSpace};

#[test]
fn the_heads_pixel_shuffles_are_taken_and_give_tracts_bits() {
    common::pass_keeps_tracts_bits(
        |m| {
            assert_eq!(fused_depth_to_space(m).unwrap(), 2);
            m.nodes()
                .iter()
                .filter(|n| n.op_is::<NexoDepthToSpace>())
                .count()
        },
        2,
    );
}
