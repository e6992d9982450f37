//! The nexo model contract (what `python/export.py` writes and the runtime relies on).
//!
//! Network: inputs `images` [V,3,H,W], `erpe` [V,N,C], `anchors` [V,A,3], `anchor_mask`
//! [V,A]; outputs `depth` [V,1,H,W] (metres), `confidence` [V,1,H,W]; all f32; V symbolic.
//! `metadata_props` carry `nexo.format`, `nexo.input_size` (`WxH`), `nexo.patch`,
//! `nexo.fourier_dim`, `nexo.channels`, `nexo.anchors`, `nexo.norm_mean`, `nexo.norm_std`,
//! `nexo.depth_range`, `nexo.camera_order`, `nexo.precision` and, optionally,
//! `nexo.depth_quantity` (`z` or `range`: what depth and the anchors' third value mean).
//! ERPE MLP: input `fourier` [V,N,F] → output `erpe` [V,N,C].
//!
//! A streaming network (`nexo.format` = `nexo-small-stream/1`) has the cross-frame
//! attention of the paper's decomposed stage and four more inputs — `past_tokens` [V,N,C]
//! (the previous frame's `tokens` output), `past_fourier` [V,N,F] (Fourier features of the
//! previous frame's patch rays rotated into the current ego frame), `past_motion` [1,4]
//! (the previous ego origin in the current ego frame, metres, and the time since it,
//! seconds), `past_valid` [V] (1 where a camera's past may be used) — and one more output,
//! `tokens` [V,N,C], to cache for the next frame.
//!
//! Format version 2 of either (`nexo-small/2`, `nexo-small-stream/2`) adds the camera mask:
//! one more input, last, `camera_valid` [V] — 1 for a camera seen in the frame, 0 for one
//! missing (or frozen and masked), whose tokens cross-view and global attention then
//! ignore.
//!
//! Format version 3 of the streaming network (`nexo-small-stream/3`) has the camera mask
//! and one more input after it, last: `anchor_age` [V,A] — the seconds since the sweep each
//! anchor came from, 0 for the current sweep's and for empty slots, the gap to an older
//! sweep for the anchors past sweeps fill in (`RuntimeConfig::past_sweeps`).

use std::collections::HashMap;

use tract_onnx::pb;

use crate::error::{Error, Result};

/// Numeric form of the network's weights and matmuls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    F32,
    Int8,
}

impl Precision {
    pub fn name(&self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Int8 => "int8",
        }
    }

    pub fn parse(s: &str) -> Option<Precision> {
        match s {
            "f32" => Some(Precision::F32),
            "int8" => Some(Precision::Int8),
            _ => None,
        }
    }
}

/// The depth quantity a network predicts (and its anchors carry).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DepthQuantity {
    /// Along the optical axis (the models trained on pinhole cameras).
    Z,
    /// Along each pixel's ray: defined for every lens, fisheyes past 90° included.
    Range,
}

impl DepthQuantity {
    pub fn name(self) -> &'static str {
        match self {
            DepthQuantity::Z => "z",
            DepthQuantity::Range => "range",
        }
    }
}

/// What the metadata of a network says, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelContract {
    pub format: String,
    pub width: u32,
    pub height: u32,
    pub patch: u32,
    pub fourier_dim: usize,
    pub channels: usize,
    pub anchors: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub depth_min: f32,
    pub depth_max: f32,
    /// Cameras must be fed in ring order (sorted by yaw).
    pub ring_order: bool,
    pub precision: Precision,
    /// `nexo.depth_quantity` (`z` when absent: the models before lens support).
    pub depth_quantity: DepthQuantity,
    /// A streaming network (`nexo-small-stream/*`): past inputs and a `tokens` output.
    pub streaming: bool,
    /// Format version 2: a `camera_valid` [V] input masks missing cameras' tokens.
    pub camera_mask: bool,
    /// Format version 3 of the streaming network: an `anchor_age` [V, A] input, last.
    pub anchor_age: bool,
}

impl ModelContract {
    /// Tokens per camera.
    pub fn tokens(&self) -> usize {
        ((self.width / self.patch) * (self.height / self.patch)) as usize
    }
}

const ONNX_FLOAT: i32 = 1;

struct Io {
    name: String,
    elem: i32,
    /// Dimensions: Some(n) fixed, None symbolic.
    dims: Vec<Option<i64>>,
}

fn ios(list: &[pb::ValueInfoProto], initializers: &[String]) -> Vec<Io> {
    list.iter()
        .filter(|v| !initializers.contains(&v.name))
        .map(|v| {
            let (elem, dims) = match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
                Some(pb::type_proto::Value::TensorType(t)) => (
                    t.elem_type,
                    t.shape
                        .as_ref()
                        .map(|s| {
                            s.dim
                                .iter()
                                .map(|d| match d.value {
                                    Some(pb::tensor_shape_proto::dimension::Value::DimValue(n)) => {
                                        Some(n)
                                    }
                                    _ => None,
                                })
                                .collect()
                        })
                        .unwrap_or_default(),
                ),
                None => (0, Vec::new()),
            };
            Io {
                name: v.name.clone(),
                elem,
                dims,
            }
        })
        .collect()
}

fn fmt_dims(d: &[Option<i64>]) -> String {
    let parts: Vec<String> = d
        .iter()
        .map(|x| x.map_or("?".into(), |n| n.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Checks that `list` holds exactly the expected tensors: (name, dims with `None` = symbolic).
fn expect_ios(
    path: &str,
    kind: &str,
    list: &[Io],
    expected: &[(&str, Vec<Option<i64>>)],
) -> Result<()> {
    let bad = |what: String| Error::Contract {
        path: path.into(),
        what,
    };
    let names: Vec<&str> = list.iter().map(|i| i.name.as_str()).collect();
    let want: Vec<&str> = expected.iter().map(|e| e.0).collect();
    if names != want {
        return Err(bad(format!("{kind} are {names:?}, expected {want:?}")));
    }
    for (io, (name, dims)) in list.iter().zip(expected) {
        if io.elem != ONNX_FLOAT {
            return Err(bad(format!(
                "{kind} `{name}` has ONNX element type {}, expected float32 (1)",
                io.elem
            )));
        }
        if io.dims.len() != dims.len() {
            return Err(bad(format!(
                "{kind} `{name}` has rank {} {}, expected rank {} {}",
                io.dims.len(),
                fmt_dims(&io.dims),
                dims.len(),
                fmt_dims(dims)
            )));
        }
        for (k, (got, want)) in io.dims.iter().zip(dims).enumerate() {
            if let Some(w) = want {
                if *got != Some(*w) {
                    return Err(bad(format!(
                        "{kind} `{name}` dimension {k} is {}, expected {w} (shape {} vs {})",
                        got.map_or("symbolic".into(), |n| n.to_string()),
                        fmt_dims(&io.dims),
                        fmt_dims(dims)
                    )));
                }
            }
        }
    }
    Ok(())
}

fn metadata(proto: &pb::ModelProto) -> HashMap<String, String> {
    proto
        .metadata_props
        .iter()
        .map(|e| (e.key.clone(), e.value.clone()))
        .collect()
}

fn initializers(proto: &pb::ModelProto) -> Vec<String> {
    proto
        .graph
        .as_ref()
        .map(|g| g.initializer.iter().map(|t| t.name.clone()).collect())
        .unwrap_or_default()
}

fn graph<'a>(path: &str, proto: &'a pb::ModelProto) -> Result<&'a pb::GraphProto> {
    proto.graph.as_ref().ok_or_else(|| Error::Contract {
        path: path.into(),
        what: "the file has no graph".into(),
    })
}

/// Reads and validates the network's contract from its ONNX proto.
pub fn network_contract(path: &str, proto: &pb::ModelProto) -> Result<ModelContract> {
    let bad = |what: String| Error::Contract {
        path: path.into(),
        what,
    };
    let md = metadata(proto);
    let get = |k: &str| {
        md.get(k)
            .cloned()
            .ok_or_else(|| bad(format!("metadata `{k}` is missing")))
    };
    let num = |k: &str| -> Result<usize> {
        let v = get(k)?;
        v.trim()
            .parse::<usize>()
            .map_err(|_| bad(format!("metadata `{k}` = {v:?} is not a positive integer")))
    };
    let floats = |k: &str, n: usize| -> Result<Vec<f32>> {
        let v = get(k)?;
        let xs: Vec<f32> = v
            .split(',')
            .map(|s| s.trim().parse::<f32>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad(format!("metadata `{k}` = {v:?} is not {n} numbers")))?;
        if xs.len() != n || xs.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!(
                "metadata `{k}` = {v:?} is not {n} finite numbers"
            )));
        }
        Ok(xs)
    };
    let format = get("nexo.format")?;
    let (streaming, camera_mask, anchor_age) = match format.as_str() {
        "nexo-small/1" => (false, false, false),
        "nexo-small/2" => (false, true, false),
        "nexo-small-stream/1" => (true, false, false),
        "nexo-small-stream/2" => (true, true, false),
        "nexo-small-stream/3" => (true, true, true),
        _ => {
            return Err(bad(format!(
                "metadata `nexo.format` is {format:?}, expected \"nexo-small/1\", \
                 \"nexo-small/2\", \"nexo-small-stream/1\", \"nexo-small-stream/2\" or \
                 \"nexo-small-stream/3\""
            )))
        }
    };
    let (width, height) = crate::parse_size(&get("nexo.input_size")?)
        .map_err(|e| bad(format!("metadata `nexo.input_size`: {e}")))?;
    let patch = num("nexo.patch")? as u32;
    if patch == 0 || width % patch != 0 || height % patch != 0 {
        return Err(bad(format!(
            "input size {width}x{height} is not a multiple of patch {patch}"
        )));
    }
    let mean = floats("nexo.norm_mean", 3)?;
    let std = floats("nexo.norm_std", 3)?;
    if std.iter().any(|s| *s <= 0.0) {
        return Err(bad("metadata `nexo.norm_std` must be positive".into()));
    }
    let range = floats("nexo.depth_range", 2)?;
    let precision_s = get("nexo.precision")?;
    let precision = Precision::parse(&precision_s).ok_or_else(|| {
        bad(format!(
            "metadata `nexo.precision` = {precision_s:?}, expected f32 or int8"
        ))
    })?;
    let c = ModelContract {
        format,
        width,
        height,
        patch,
        fourier_dim: num("nexo.fourier_dim")?,
        channels: num("nexo.channels")?,
        anchors: num("nexo.anchors")?,
        mean: [mean[0], mean[1], mean[2]],
        std: [std[0], std[1], std[2]],
        depth_min: range[0],
        depth_max: range[1],
        ring_order: md.get("nexo.camera_order").map(String::as_str) == Some("ring"),
        precision,
        depth_quantity: match md.get("nexo.depth_quantity").map(String::as_str) {
            None | Some("z") => DepthQuantity::Z,
            Some("range") => DepthQuantity::Range,
            Some(other) => {
                return Err(bad(format!(
                    "metadata `nexo.depth_quantity` = {other:?}, expected z or range"
                )))
            }
        },
        streaming,
        camera_mask,
        anchor_age,
    };
    if c.fourier_dim != crate::erpe::FOURIER_DIM {
        return Err(bad(format!(
            "metadata `nexo.fourier_dim` = {}, but this nexo computes {} Fourier features",
            c.fourier_dim,
            crate::erpe::FOURIER_DIM
        )));
    }
    if c.anchors == 0 || c.anchors > crate::anchors::MAX_ANCHORS {
        return Err(bad(format!(
            "metadata `nexo.anchors` = {} is outside 1..={}",
            c.anchors,
            crate::anchors::MAX_ANCHORS
        )));
    }
    let g = graph(path, proto)?;
    let init = initializers(proto);
    let (h, w, n, ch, a) = (
        c.height as i64,
        c.width as i64,
        c.tokens() as i64,
        c.channels as i64,
        c.anchors as i64,
    );
    let f = c.fourier_dim as i64;
    let mut inputs = vec![
        ("images", vec![None, Some(3), Some(h), Some(w)]),
        ("erpe", vec![None, Some(n), Some(ch)]),
        ("anchors", vec![None, Some(a), Some(3)]),
        ("anchor_mask", vec![None, Some(a)]),
    ];
    let mut outputs = vec![
        ("depth", vec![None, Some(1), Some(h), Some(w)]),
        ("confidence", vec![None, Some(1), Some(h), Some(w)]),
    ];
    if streaming {
        inputs.extend([
            ("past_tokens", vec![None, Some(n), Some(ch)]),
            ("past_fourier", vec![None, Some(n), Some(f)]),
            ("past_motion", vec![Some(1), Some(4)]),
            ("past_valid", vec![None]),
        ]);
        outputs.push(("tokens", vec![None, Some(n), Some(ch)]));
    }
    if camera_mask {
        inputs.push(("camera_valid", vec![None]));
    }
    if anchor_age {
        inputs.push(("anchor_age", vec![None, Some(a)]));
    }
    expect_ios(path, "inputs", &ios(&g.input, &init), &inputs)?;
    expect_ios(path, "outputs", &ios(&g.output, &[]), &outputs)?;
    quantization(g).map_err(bad)?;
    Ok(c)
}

/// ONNX data types of the zero points nexo runs (TensorProto.DataType UINT8, INT8).
const UINT8: i32 = 2;
const INT8: i32 = 3;
const FLOAT: i32 = 1;

/// The values of a constant float tensor (an initializer or a `Constant` node's value).
fn const_floats(g: &pb::GraphProto, name: &str) -> Option<Vec<f32>> {
    let t = g.initializer.iter().find(|t| t.name == name).or_else(|| {
        g.node
            .iter()
            .find(|n| n.op_type == "Constant" && n.output.first().is_some_and(|o| o == name))
            .and_then(|n| n.attribute.iter().find(|a| a.name == "value"))
            .and_then(|a| a.t.as_ref())
    })?;
    if t.data_type != FLOAT {
        return None;
    }
    if !t.float_data.is_empty() {
        return Some(t.float_data.clone());
    }
    Some(
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    )
}

/// The data type of a constant tensor.
fn const_type(g: &pb::GraphProto, name: &str) -> Option<i32> {
    g.initializer
        .iter()
        .find(|t| t.name == name)
        .map(|t| t.data_type)
        .or_else(|| {
            g.node
                .iter()
                .find(|n| n.op_type == "Constant" && n.output.first().is_some_and(|o| o == name))
                .and_then(|n| n.attribute.iter().find(|a| a.name == "value"))
                .and_then(|a| a.t.as_ref())
                .map(|t| t.data_type)
        })
}

/// The static quantization of an int8 model (what `python/quantize.py` writes): every
/// QuantizeLinear / DequantizeLinear scale a constant of finite positive floats, every
/// zero point (theirs, MatMulInteger's and ConvInteger's) a constant int8 or uint8, and the
/// rescale after an integer product (`MatMulInteger | ConvInteger → Cast → Mul(s)`) a
/// constant of finite positive floats. Names the tensor.
fn quantization(g: &pb::GraphProto) -> std::result::Result<(), String> {
    rescales(g)?;
    for n in &g.node {
        let zero_points: &[usize] = match n.op_type.as_str() {
            "QuantizeLinear" | "DequantizeLinear" => {
                let Some(scale) = n.input.get(1) else {
                    return Err(format!("{} {:?} has no scale input", n.op_type, n.name));
                };
                match const_floats(g, scale) {
                    None => {
                        return Err(format!(
                            "{} {:?}: scale {scale:?} is not a constant float tensor \
                             (nexo runs static quantization only)",
                            n.op_type, n.name
                        ))
                    }
                    Some(v) if v.is_empty() => {
                        return Err(format!(
                            "{} {:?}: scale {scale:?} is empty",
                            n.op_type, n.name
                        ))
                    }
                    Some(v) => {
                        if let Some(bad) = v.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
                            return Err(format!(
                                "{} {:?}: scale {scale:?} holds {bad}, not a finite positive number",
                                n.op_type, n.name
                            ));
                        }
                    }
                }
                &[2]
            }
            "MatMulInteger" | "ConvInteger" => &[2, 3],
            _ => continue,
        };
        for &i in zero_points {
            let Some(zp) = n.input.get(i).filter(|z| !z.is_empty()) else {
                continue;
            };
            match const_type(g, zp) {
                Some(UINT8 | INT8) => {}
                Some(t) => {
                    return Err(format!(
                        "{} {:?}: zero point {zp:?} has ONNX data type {t}, not int8 or uint8",
                        n.op_type, n.name
                    ))
                }
                None => {
                    return Err(format!(
                        "{} {:?}: zero point {zp:?} is not a constant",
                        n.op_type, n.name
                    ))
                }
            }
        }
    }
    Ok(())
}

/// The Mul after `MatMulInteger | ConvInteger → Cast`: its other input must be a constant
/// of finite positive floats (the product's scales, `sx · sw`).
fn rescales(g: &pb::GraphProto) -> std::result::Result<(), String> {
    let producer = |name: &str| g.node.iter().find(|n| n.output.iter().any(|o| o == name));
    for mul in g
        .node
        .iter()
        .filter(|n| n.op_type == "Mul" && n.input.len() == 2)
    {
        for (i, input) in mul.input.iter().enumerate() {
            let from_integer = producer(input)
                .filter(|c| c.op_type == "Cast")
                .and_then(|c| c.input.first())
                .and_then(|x| producer(x))
                .is_some_and(|p| matches!(p.op_type.as_str(), "MatMulInteger" | "ConvInteger"));
            if !from_integer {
                continue;
            }
            let scale = &mul.input[1 - i];
            match const_floats(g, scale) {
                None => {
                    return Err(format!(
                        "Mul {:?}: the rescale {scale:?} of an integer product is not a constant                          float tensor",
                        mul.name
                    ))
                }
                Some(v) => {
                    if let Some(bad) = v.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
                        return Err(format!(
                            "Mul {:?}: the rescale {scale:?} of an integer product holds {bad},                              not a finite positive number",
                            mul.name
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}

/// Validates the ERPE MLP against the network's contract.
pub fn erpe_mlp_contract(path: &str, proto: &pb::ModelProto, net: &ModelContract) -> Result<()> {
    let bad = |what: String| Error::Contract {
        path: path.into(),
        what,
    };
    let md = metadata(proto);
    match md.get("nexo.format").map(String::as_str) {
        Some("nexo-erpe-mlp/1") => {}
        other => {
            return Err(bad(format!(
                "metadata `nexo.format` is {other:?}, expected \"nexo-erpe-mlp/1\""
            )))
        }
    }
    let g = graph(path, proto)?;
    let (n, f, c) = (
        net.tokens() as i64,
        net.fourier_dim as i64,
        net.channels as i64,
    );
    expect_ios(
        path,
        "inputs",
        &ios(&g.input, &initializers(proto)),
        &[("fourier", vec![None, Some(n), Some(f)])],
    )?;
    expect_ios(
        path,
        "outputs",
        &ios(&g.output, &[]),
        &[("erpe", vec![None, Some(n), Some(c)])],
    )
}
