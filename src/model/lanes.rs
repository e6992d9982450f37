//! Bytes regrouped by their position in 4-byte words, and back: build.rs deflates the
//! embedded f32 network regrouped (its weights' exponent bytes then sit together and
//! repeat), `model::embedded` puts the inflated bytes back. build.rs includes this file.

/// The bytes regrouped by lane: every `lanes`-th byte from offset 0, then from 1, …; the
/// tail that fills no whole word stays at the end as it was.
#[cfg_attr(not(test), allow(dead_code))] // build.rs's; the library only tests it
pub fn group(bytes: &[u8], lanes: usize) -> Vec<u8> {
    let words = bytes.len() / lanes;
    let mut out = Vec::with_capacity(bytes.len());
    for lane in 0..lanes {
        out.extend((0..words).map(|w| bytes[w * lanes + lane]));
    }
    out.extend_from_slice(&bytes[words * lanes..]);
    out
}

/// The inverse of `group`.
pub fn ungroup(grouped: Vec<u8>, lanes: usize) -> Vec<u8> {
    let words = grouped.len() / lanes;
    if lanes == 1 || words == 0 {
        return grouped;
    }
    let mut out = vec![0u8; grouped.len()];
    for (lane, run) in grouped[..words * lanes].chunks_exact(words).enumerate() {
        for (w, &b) in run.iter().enumerate() {
            out[w * lanes + lane] = b;
        }
    }
    out[words * lanes..].copy_from_slice(&grouped[words * lanes..]);
    out
}
