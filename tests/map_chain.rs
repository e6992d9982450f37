//! Chains of element-wise nodes as nexo's operator (`NexoMapChain`): the output stage of
//! both shipped networks (depth and confidence) taken, and the network's output bitwise
//! tract's own graph for them.

mod common;

use nexo::model::map_chain::{fused_map_chains, NexoMapChain};

#[test]
fn the_output_stage_is_taken_and_gives_tracts_bits() {
    common::pass_keeps_tracts_bits(
        |m| {
            let (fused, left) = fused_map_chains(m).unwrap();
            assert_eq!(left, 0, "a chain whose bits differed");
            let names: Vec<String> = m
                .nodes()
                .iter()
                .filter(|n| n.op_is::<NexoMapChain>())
                .map(|n| n.name.clone())
                .collect();
            assert_eq!(names.len(), fused);
            // The depth's exp(clamp(·)) and the confidence's exp(clamp(·)) + 1; on the
            // graph before nexo's other passes also the ReLU chains of the head and of SMA's
            // anchor sampling and the prior's scaling.
            for want in ["/Exp.", "/Add_5.", "/head/Relu.low.", "/prior/Mul_4."] {
                assert!(
                    names.iter().any(|n| n.starts_with(want)),
                    "{want}: {names:?}"
                );
            }
            fused
        },
        8,
    );
}
