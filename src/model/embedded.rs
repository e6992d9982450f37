//! The networks compiled into the library, deflated by build.rs, the int8 one as a patch of
//! the f32 one (`model::patch`): 2.3 MB of the library where the files are 3.3 MB. A load
//! inflates one into the bytes the ONNX parser reads, the copy the load made from the
//! uncompressed bytes before.

use super::lanes::ungroup;
use super::{patch, Precision};

#[cfg(feature = "embedded-networks")]
static F32: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/nexo-small.onnx.nxz"));
#[cfg(not(feature = "embedded-networks"))]
static F32: &[u8] = &[];
#[cfg(all(nexo_int8, feature = "embedded-networks"))]
static INT8: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/nexo-small-int8.onnx.nxz"));
#[cfg(not(all(nexo_int8, feature = "embedded-networks")))]
static INT8: &[u8] = &[];

/// Whether this build embeds the network of that precision.
pub fn has_embedded_network(precision: Precision) -> bool {
    !packed(precision).is_empty()
}

/// The shipped network of that precision, as the ONNX file in `models/` it was built from.
/// A typed model error where this build has none (built without the `embedded-networks`
/// feature, or without `models/nexo-small-int8.onnx`).
pub fn embedded_network(precision: Precision) -> crate::Result<Vec<u8>> {
    let err = |reason: String| crate::Error::Model {
        path: format!("<embedded {}>", precision.name()),
        reason,
    };
    let packed = packed(precision);
    if packed.is_empty() {
        return Err(err(if cfg!(feature = "embedded-networks") {
            "this build ships no int8 model (models/nexo-small-int8.onnx was absent)".into()
        } else {
            "this build has no embedded networks (built without the `embedded-networks` \
             feature): give the network as a file or as bytes"
                .into()
        }));
    }
    let bytes = unpack(packed).map_err(err)?;
    match precision {
        Precision::F32 => Ok(bytes),
        // The int8 network is a patch of the f32 one (build.rs): most of its f32 tensors are
        // the f32 network's.
        Precision::Int8 => {
            let base = unpack(F32).map_err(err)?;
            patch::apply(&bytes, &base).map_err(|e| err(format!("patch: {e}")))
        }
    }
}

fn packed(precision: Precision) -> &'static [u8] {
    match precision {
        Precision::F32 => F32,
        Precision::Int8 => INT8,
    }
}

/// build.rs's form: one byte of lanes (1 or 4), the inflated length as u64 little-endian,
/// then a zlib stream of the bytes regrouped by lane.
fn unpack(packed: &[u8]) -> Result<Vec<u8>, String> {
    let (&lanes, rest) = packed.split_first().ok_or("empty")?;
    let (len, stream) = rest.split_at_checked(8).ok_or("no length")?;
    let len = u64::from_le_bytes(len.try_into().expect("8 bytes"));
    let len = usize::try_from(len).map_err(|_| "length beyond the address space")?;
    let lanes = usize::from(lanes);
    if !(lanes == 1 || lanes == 4) {
        return Err(format!("{lanes} lanes"));
    }
    let grouped = miniz_oxide::inflate::decompress_to_vec_zlib_with_limit(stream, len)
        .map_err(|e| format!("inflate: {e}"))?;
    if grouped.len() != len {
        return Err(format!("{} bytes inflated, {len} expected", grouped.len()));
    }
    Ok(ungroup(grouped, lanes))
}

#[cfg(test)]
mod tests {
    use super::super::lanes::group;
    use super::*;

    /// Each embedded network inflates to the bytes of the file in `models/` it was built
    /// from (a file whose length is no multiple of 4 included: the int8 network's tail).
    #[test]
    fn embedded_networks_inflate_to_the_shipped_files() {
        let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for (p, file) in [
            (Precision::F32, "nexo-small.onnx"),
            (Precision::Int8, "nexo-small-int8.onnx"),
        ] {
            if !has_embedded_network(p) {
                continue;
            }
            let shipped = std::fs::read(models.join(file)).unwrap();
            let net = embedded_network(p).unwrap();
            assert!(
                net == shipped,
                "{file}: {} vs {} bytes",
                net.len(),
                shipped.len()
            );
            assert!(packed(p).len() < shipped.len(), "{file} not deflated");
            if p == Precision::Int8 {
                // The f32 tensors it shares with the f32 network (0.36 MB) are copies.
                let patch = unpack(packed(p)).unwrap();
                assert!(
                    patch.len() < shipped.len() * 3 / 4,
                    "int8 patch {} bytes for a {}-byte network",
                    patch.len(),
                    shipped.len()
                );
            }
        }
    }

    /// Regrouping by lane and back is the identity, on lengths with and without a tail.
    #[test]
    fn lanes_regroup_and_back() {
        for n in [0usize, 3, 4, 11, 64] {
            let bytes: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
            for lanes in [1, 4] {
                let grouped = group(&bytes, lanes);
                if n >= 8 && lanes == 4 {
                    assert_eq!(grouped[1], bytes[4], "n = {n}");
                }
                assert_eq!(ungroup(grouped, lanes), bytes, "n = {n}, lanes {lanes}");
            }
        }
    }

    /// A damaged or mislabelled blob is an error, never bytes handed to the parser.
    #[test]
    fn a_damaged_blob_is_an_error() {
        let blob = |lanes: u8, len: u64, stream: &[u8]| {
            let mut b = vec![lanes];
            b.extend_from_slice(&len.to_le_bytes());
            b.extend_from_slice(stream);
            b
        };
        let hello = miniz_oxide::deflate::compress_to_vec_zlib(b"hello, world", 6);
        assert_eq!(unpack(&blob(1, 12, &hello)).unwrap(), b"hello, world");
        assert!(unpack(&[]).is_err());
        assert!(unpack(&[4, 1, 2]).is_err());
        assert!(unpack(&blob(3, 12, &hello)).is_err(), "lanes");
        assert!(
            unpack(&blob(1, 11, &hello)).is_err(),
            "shorter than its stream"
        );
        assert!(
            unpack(&blob(1, 13, &hello)).is_err(),
            "longer than its stream"
        );
        assert!(
            unpack(&blob(1, 12, &hello[..hello.len() - 3])).is_err(),
            "truncated"
        );
        let mut flipped = hello.clone();
        flipped[4] ^= 0x20;
        assert!(unpack(&blob(1, 12, &flipped)).is_err(), "a flipped bit");
    }
}
