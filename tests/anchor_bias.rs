//! SMA's spatial bias as nexo's operator (`NexoAnchorBias`): both SMA blocks' chains of the
//! shipped networks taken, and the network's output bitwise tract's own graph for them.

mod common;

use nexo::model::anchor_bias::{fused_anchor_bias, NexoAnchorBias};

#[test]
fn both_sma_biases_are_taken_and_give_tracts_bits() {
    common::pass_keeps_tracts_bits(
        |m| {
            assert_eq!(fused_anchor_bias(m).unwrap(), (2, 0), "(taken, left)");
            m.nodes()
                .iter()
                .filter(|n| n.op_is::<NexoAnchorBias>())
                .count()
        },
        2,
    );
}
