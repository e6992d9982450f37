//! One file as a patch of another: runs of bytes copied from the other file, and the rest
//! as literals. The int8 network keeps 0.36 MB of the f32 network's tensors verbatim (the
//! convolutions, biases and norms that stay in f32), so build.rs embeds the int8 network
//! as a patch of the f32 one and `model::embedded` applies it to the inflated f32 bytes.
//! build.rs includes this file.
//!
//! Form (little-endian): the target's length (u64), the base's (u64), the number of ops
//! (u32), the ops as `(literal_len, copy_offset, copy_len)` u32 triples, then every op's
//! literal bytes in order. An op writes its literal bytes, then `copy_len` bytes of the base from
//! `copy_offset`. The literals sit together after the ops so that they deflate as one run.

/// Shortest run worth a copy: an op costs 12 bytes, and a short run is as likely to be a
/// coincidence of small integers as a shared tensor.
#[cfg_attr(not(test), allow(dead_code))] // build.rs's; the library only tests it
const MIN_COPY: usize = 64;
/// Window of the base's index, and its stride: a shared run of `WINDOW + STRIDE - 1`
/// bytes or more holds one indexed window, which is found and then extended both ways.
#[cfg_attr(not(test), allow(dead_code))]
const WINDOW: usize = 32;
#[cfg_attr(not(test), allow(dead_code))]
const STRIDE: usize = 16;

/// `target` as a patch of `base`.
#[cfg_attr(not(test), allow(dead_code))]
pub fn diff(target: &[u8], base: &[u8]) -> Vec<u8> {
    let mut index = std::collections::HashMap::new();
    let mut b = 0;
    while b + WINDOW <= base.len() {
        index.entry(&base[b..b + WINDOW]).or_insert(b);
        b += STRIDE;
    }
    let mut ops: Vec<[u32; 3]> = Vec::new();
    let mut literals = Vec::new();
    let (mut done, mut p) = (0usize, 0usize);
    while p + WINDOW <= target.len() {
        let Some(&at) = index.get(&target[p..p + WINDOW]) else {
            p += 1;
            continue;
        };
        let (mut start, mut from) = (p, at);
        while start > done && from > 0 && target[start - 1] == base[from - 1] {
            start -= 1;
            from -= 1;
        }
        let mut end = p + WINDOW;
        while end < target.len()
            && from + (end - start) < base.len()
            && target[end] == base[from + (end - start)]
        {
            end += 1;
        }
        if end - start < MIN_COPY {
            p += 1;
            continue;
        }
        ops.push([u32_of(start - done), u32_of(from), u32_of(end - start)]);
        literals.extend_from_slice(&target[done..start]);
        done = end;
        p = end;
    }
    ops.push([u32_of(target.len() - done), 0, 0]);
    literals.extend_from_slice(&target[done..]);
    let mut out = Vec::with_capacity(20 + ops.len() * 12 + literals.len());
    out.extend_from_slice(&(target.len() as u64).to_le_bytes());
    out.extend_from_slice(&(base.len() as u64).to_le_bytes());
    out.extend_from_slice(&u32_of(ops.len()).to_le_bytes());
    for op in &ops {
        for v in op {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out.extend_from_slice(&literals);
    out
}

#[cfg_attr(not(test), allow(dead_code))]
fn u32_of(n: usize) -> u32 {
    u32::try_from(n).expect("a network under 4 GiB")
}

/// The target that `diff(target, base)` wrote `patch` from; an error where the patch is
/// damaged or was written against another base, never bytes of the wrong length.
#[allow(dead_code)] // build.rs includes this file and only diffs
pub fn apply(patch: &[u8], base: &[u8]) -> Result<Vec<u8>, String> {
    let (len, rest) = patch.split_at_checked(8).ok_or("no length")?;
    let len = u64::from_le_bytes(len.try_into().expect("8 bytes"));
    let (base_len, rest) = rest.split_at_checked(8).ok_or("no base length")?;
    if u64::from_le_bytes(base_len.try_into().expect("8 bytes")) != base.len() as u64 {
        return Err("written against another base".into());
    }
    let (n, rest) = rest.split_at_checked(4).ok_or("no op count")?;
    let n = u32::from_le_bytes(n.try_into().expect("4 bytes")) as usize;
    let (ops, literals) = rest
        .split_at_checked(n.checked_mul(12).ok_or("op count")?)
        .ok_or("fewer ops than counted")?;
    let field = |op: &[u8], i: usize| {
        u32::from_le_bytes(op[i * 4..i * 4 + 4].try_into().expect("4 bytes")) as usize
    };
    // Every op checked before a byte is written: the length allocated is one the ops fill.
    let (mut total, mut literal_total) = (0u64, 0u64);
    for op in ops.chunks_exact(12) {
        let (lit, from, copy) = (field(op, 0), field(op, 1), field(op, 2));
        if from.checked_add(copy).is_none_or(|end| end > base.len()) {
            return Err("a copy beyond the base".into());
        }
        literal_total += lit as u64;
        total += lit as u64 + copy as u64;
    }
    if literal_total != literals.len() as u64 {
        return Err(format!(
            "{literal_total} literal bytes in the ops, {} in the patch",
            literals.len()
        ));
    }
    if total != len {
        return Err(format!("the ops make {total} bytes, the patch says {len}"));
    }
    let mut out =
        Vec::with_capacity(usize::try_from(total).map_err(|_| "beyond the address space")?);
    let mut rest = literals;
    for op in ops.chunks_exact(12) {
        let (lit, from, copy) = (field(op, 0), field(op, 1), field(op, 2));
        let (l, tail) = rest.split_at(lit);
        rest = tail;
        out.extend_from_slice(l);
        out.extend_from_slice(&base[from..from + copy]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(n: usize, seed: u64) -> Vec<u8> {
        let mut r = crate::rng::Rng::new(seed);
        (0..n).map(|_| (r.next_u64() >> 56) as u8).collect()
    }

    /// A target made of runs of the base (at any alignment, at either end, adjacent) and of
    /// bytes of its own comes back whole, and the shared runs are copies, not literals.
    #[test]
    fn a_target_comes_back_from_its_patch() {
        let base = noise(20_000, 1);
        let own = noise(5_000, 2);
        let mut target = base[3..1003].to_vec();
        target.extend_from_slice(&own[..77]);
        target.extend_from_slice(&base[9_001..12_345]);
        target.extend_from_slice(&base[100..165]);
        target.extend_from_slice(&own[100..140]);
        target.extend_from_slice(&base[19_000..]);
        let patch = diff(&target, &base);
        assert_eq!(apply(&patch, &base).unwrap(), target);
        let shared = 1000 + 3344 + 65 + 1000;
        assert!(
            patch.len() < target.len() - shared + 200,
            "{} bytes of patch for {} of target",
            patch.len(),
            target.len()
        );
        for t in [Vec::new(), own[..10].to_vec(), own.clone()] {
            assert_eq!(apply(&diff(&t, &base), &base).unwrap(), t);
            assert_eq!(apply(&diff(&t, &[]), &[]).unwrap(), t);
        }
    }

    /// A damaged patch, or one applied to another base, is an error.
    #[test]
    fn a_damaged_patch_is_an_error() {
        let base = noise(4_000, 3);
        let mut target = noise(300, 4);
        target.extend_from_slice(&base[500..2500]);
        target.extend_from_slice(&noise(50, 5));
        let patch = diff(&target, &base);
        assert!(apply(&patch, &base[..2000]).is_err(), "a shorter base");
        assert!(
            apply(&patch[..patch.len() - 1], &base).is_err(),
            "a literal short"
        );
        let mut extra = patch.clone();
        extra.push(0);
        assert!(apply(&extra, &base).is_err(), "a literal over");
        assert!(apply(&patch[..6], &base).is_err(), "no length");
        assert!(apply(&patch[..12], &base).is_err(), "no base length");
        assert!(apply(&patch[..18], &base).is_err(), "no op count");
        assert!(apply(&patch[..30], &base).is_err(), "ops short");
        let mut other = base.clone();
        other.push(0);
        assert!(apply(&patch, &other).is_err(), "another base");
        let mut long = patch.clone();
        long[0] += 1;
        assert!(apply(&long, &base).is_err(), "a length it does not fill");
        let mut huge = patch.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(apply(&huge, &base).is_err(), "a length beyond reach");
        let mut far = patch.clone();
        far[20 + 4..20 + 8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(apply(&far, &base).is_err(), "a copy beyond the base");
        let mut count = patch.clone();
        count[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(
            apply(&count, &base).is_err(),
            "an op count beyond the patch"
        );
    }
}
