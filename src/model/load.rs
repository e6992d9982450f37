//! Loading the ONNX files with tract and preparing runnable plans.

use std::sync::Arc;
use std::time::Instant;

use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::konst::Const;

use super::contract::{erpe_mlp_contract, network_contract, ModelContract};
use crate::error::{Error, Result};

fn decode(name: &str, bytes: &[u8]) -> Result<pb::ModelProto> {
    if bytes.is_empty() {
        return Err(Error::Model {
            path: name.into(),
            reason: "file is empty".into(),
        });
    }
    let mut r: &[u8] = bytes;
    tract_onnx::onnx()
        .proto_model_for_read(&mut r)
        .map_err(|e| Error::Model {
            path: name.into(),
            reason: format!("not a readable ONNX model ({e})"),
        })
}

fn tract_err(name: &str, stage: &str) -> impl Fn(anyhow::Error) -> Error {
    let (name, stage) = (name.to_string(), stage.to_string());
    move |e| Error::Model {
        path: name.clone(),
        reason: format!("{stage}: {e:#}"),
    }
}

/// How [`Network::plan_with`] prepares a plan.
///
/// tract's executor runs single-threaded on the thread that runs the plan: nexo's operators
/// split their work over the runtime's worker pool, and tract's own threads (its rayon
/// executor) measured slower beside it (`docs/performance.md`, lever 5b), so the library
/// is built without them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanOptions {
    /// Replace attention subgraphs by nexo's fused operator
    /// ([`super::passes::fused_attention`]).
    pub fused_attention: bool,
    /// Replace the depth head's anchor prior and SMA's bilinear sampling of the tokens at
    /// the anchors by nexo's operators ([`super::anchor_prior::fused_anchor_prior`],
    /// [`super::tent_sample::fused_tent_sample`]).
    pub fused_prior: bool,
    /// Replace 1×1 convolutions (and their bias) and overlapping-window convolutions by
    /// nexo's operators ([`super::pointwise::fused_pointwise`], [`super::conv::fused_conv`]).
    pub fused_conv: bool,
    /// Replace constant-weight matrix products (with their bias, scale, GELU, residual add
    /// and the layer norm before them) by nexo's operator ([`super::linear::fused_linear`],
    /// [`super::linear::fused_layer_norm`]).
    pub fused_linear: bool,
    /// In an int8 network, integer attention scores where the CPU has a SIMD kernel for
    /// them ([`super::attention::int8_scores`]; needs `fused_linear`, whose pass finds the
    /// quantized products).
    pub int8_scores: bool,
    /// bf16 products in every attention node where the CPU has AVX-512 BF16
    /// ([`super::attention::bf16_products`]); on an int8 network in place of integer scores.
    /// `None`: for an int8 network (one whose products run on integer kernels) only.
    pub bf16_attention: Option<bool>,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            fused_attention: crate::runtime::RuntimeConfig::default().fused_attention,
            fused_prior: crate::runtime::RuntimeConfig::default().fused_prior,
            fused_conv: crate::runtime::RuntimeConfig::default().fused_conv,
            fused_linear: crate::runtime::RuntimeConfig::default().fused_linear,
            int8_scores: crate::runtime::RuntimeConfig::default().int8_scores,
            bf16_attention: crate::runtime::RuntimeConfig::default().bf16_attention,
        }
    }
}

/// A decoded, contract-checked network, ready to be planned for a camera count.
pub struct Network {
    pub name: String,
    pub contract: ModelContract,
    proto: pb::ModelProto,
}

/// An optimized tract plan with its reusable state.
pub struct NetworkPlan {
    pub plan: Arc<TypedSimplePlan>,
    pub state: TypedSimpleState,
    /// Whether the ERPE table is a constant of this plan (not an input).
    pub baked_erpe: bool,
    /// Softmax nodes moved to a trailing axis by [`super::passes::trailing_softmax`].
    pub softmax_rewrites: usize,
    /// Attention subgraphs replaced by [`super::attention::NexoAttention`].
    pub fused_attention: usize,
    /// Anchor-prior subgraphs replaced by [`super::anchor_prior::NexoAnchorPrior`] (0 or 1).
    pub fused_prior: usize,
    /// How far the fused prior was from tract's subgraph in the load-time check (relative),
    /// when the pass found one.
    pub fused_prior_difference: Option<f32>,
    /// SMA's sampling products replaced by [`super::tent_sample::NexoTentSample`].
    pub fused_tent_sample: usize,
    /// SMA's spatial biases replaced by [`super::anchor_bias::NexoAnchorBias`].
    pub fused_anchor_bias: usize,
    /// The head's pixel shuffles replaced by [`super::depth_to_space::NexoDepthToSpace`].
    pub fused_depth_to_space: usize,
    pub fused_map_chains: usize,
    /// Convolutions replaced by [`super::pointwise::NexoPointwiseConv`] (1×1),
    /// [`super::conv::NexoConv`] (overlapping windows), [`super::patch_embed::NexoPatchEmbed`]
    /// (the patch embedding), [`super::depthwise::NexoDepthwise`] and the
    /// transposed-convolution ops.
    pub fused_conv: usize,
    /// Of those, transposed convolutions run with their skip and following 1×1
    /// convolutions a band of rows at a time ([`super::up_stage::NexoUpStage`]).
    pub fused_up_stages: usize,
    /// Matrix products replaced by [`super::linear::NexoLinear`], and how many of them took
    /// the layer norm before them into their prologue.
    pub fused_linear: usize,
    pub fused_layer_norm: usize,
    /// Of the products with a layer norm, those that share it with their siblings in a
    /// [`super::linear_group::NexoLinearGroup`] (the attention blocks' q, k and v).
    pub grouped_linear: usize,
    /// Layer norms whose output goes elsewhere, replaced by
    /// [`super::layer_norm::NexoLayerNorm`].
    pub fused_standalone_norms: usize,
    /// Of them, the quantized products that run on integer kernels
    /// ([`crate::kernels::linear_int8`]).
    pub int8_linears: usize,
    /// Of those, the ones with 7-bit weights.
    pub int8_narrow_linears: usize,
    /// Quantized convolutions on integer kernels ([`super::conv_int8::NexoConvInt8`];
    /// counted in `fused_conv` too).
    pub int8_convs: usize,
    /// Attention nodes with integer scores (an int8 network on a CPU with a SIMD integer
    /// kernel for them: [`super::attention::int8_scores`]).
    pub int8_attention: usize,
    /// Attention nodes with bf16 products ([`super::attention::bf16_products`]).
    pub bf16_attention: usize,
    /// Load + optimize time.
    pub prepare_ms: f64,
}

/// Time spent in one kind of tract operator over a profiled run.
#[derive(Debug, Clone, PartialEq)]
pub struct OpProfile {
    pub op: String,
    pub nodes: usize,
    pub total_ns: u64,
}

/// Time spent in one node over a profiled run.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeProfile {
    pub node: String,
    pub op: String,
    pub ns: u64,
}

/// Node times summed per operator kind, slowest first.
pub fn by_op(nodes: &[NodeProfile]) -> Vec<OpProfile> {
    let mut by_op: Vec<OpProfile> = Vec::new();
    for n in nodes {
        match by_op.iter_mut().find(|p| p.op == n.op) {
            Some(p) => {
                p.nodes += 1;
                p.total_ns += n.ns;
            }
            None => by_op.push(OpProfile {
                op: n.op.clone(),
                nodes: 1,
                total_ns: n.ns,
            }),
        }
    }
    by_op.sort_by_key(|p| std::cmp::Reverse(p.total_ns));
    by_op
}

impl NetworkPlan {
    /// Runs the plan `runs` times on `inputs`, timing every node; returns each node's time
    /// (averaged per run), slowest first. Allocates: a diagnostic, not for the frame loop.
    pub fn profile_nodes(
        &mut self,
        inputs: &TVec<TValue>,
        runs: usize,
    ) -> Result<Vec<NodeProfile>> {
        let n = self.plan.model().nodes().len();
        let mut times = vec![0u64; n];
        for _ in 0..runs.max(1) {
            self.state
                .run_plan_with_eval(inputs.clone(), |ctx, st, node, inp| {
                    let t = Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, st, node, inp);
                    times[node.id] += t.elapsed().as_nanos() as u64;
                    r
                })
                .map_err(|e| Error::Inference(format!("{e:#}")))?;
        }
        let mut nodes: Vec<NodeProfile> = self
            .plan
            .model()
            .nodes()
            .iter()
            .map(|node| NodeProfile {
                node: node.name.clone(),
                op: node.op().name().to_string(),
                ns: times[node.id] / runs.max(1) as u64,
            })
            .collect();
        nodes.sort_by_key(|p| std::cmp::Reverse(p.ns));
        Ok(nodes)
    }

    /// [`NetworkPlan::profile_nodes`] summed per operator kind, slowest first.
    pub fn profile(&mut self, inputs: &TVec<TValue>, runs: usize) -> Result<Vec<OpProfile>> {
        Ok(by_op(&self.profile_nodes(inputs, runs)?))
    }
}

impl Network {
    pub fn decode(name: &str, bytes: &[u8]) -> Result<Network> {
        Network::from_proto(name, decode(name, bytes)?)
    }

    /// A network from an ONNX model already parsed (e.g. edited in memory), checked against
    /// the contract as [`Network::decode`] does.
    pub fn from_proto(name: &str, proto: pb::ModelProto) -> Result<Network> {
        let contract = network_contract(name, &proto)?;
        Ok(Network {
            name: name.into(),
            contract,
            proto,
        })
    }

    /// The ONNX graph loaded by tract with every input shape fixed for `v` cameras (the
    /// contract's H, W, N, C, A): the common start of planning and of FLOP counting.
    fn inference_model(&self, v: usize) -> Result<InferenceModel> {
        let name = self.name.as_str();
        let c = &self.contract;
        let mut model = tract_onnx::onnx()
            .model_for_proto_model(&self.proto)
            .map_err(tract_err(name, "loading"))?;
        let (h, w, n, ch, a) = (
            c.height as usize,
            c.width as usize,
            c.tokens(),
            c.channels,
            c.anchors,
        );
        let f = c.fourier_dim;
        let mut facts: Vec<Vec<usize>> =
            vec![vec![v, 3, h, w], vec![v, n, ch], vec![v, a, 3], vec![v, a]];
        if c.streaming {
            facts.extend([vec![v, n, ch], vec![v, n, f], vec![1, 4], vec![v]]);
        }
        if c.camera_mask {
            facts.push(vec![v]);
        }
        if c.anchor_age {
            facts.push(vec![v, a]);
        }
        for (i, shape) in facts.iter().enumerate() {
            model
                .set_input_fact(i, f32::fact(shape.to_vec()).into())
                .map_err(tract_err(name, "setting input shapes"))?;
        }
        Ok(model)
    }

    /// Floating-point (or integer) operations of one run for `v` cameras, from tract's cost
    /// model of the decluttered graph: 2 per multiply-accumulate.
    pub fn flops(&self, v: usize) -> Result<f64> {
        self.operations(v).map(|(f, i)| f + i)
    }

    /// [`Network::flops`] split into floating-point operations and integer ones (the
    /// quantized products of an int8 network: i8 × i8 → i32 multiply-adds, two each).
    pub fn operations(&self, v: usize) -> Result<(f64, f64)> {
        let name = self.name.as_str();
        let typed = self
            .inference_model(v)?
            .into_typed()
            .and_then(|m| m.into_decluttered())
            .map_err(tract_err(name, "typing"))?;
        let (mut fma, mut int) = (0f64, 0f64);
        for node in typed.nodes() {
            let inputs: Vec<&TypedFact> = node
                .inputs
                .iter()
                .map(|o| typed.outlet_fact(*o))
                .collect::<TractResult<_>>()
                .map_err(tract_err(name, "facts"))?;
            for (cost, count) in node.op.cost(&inputs).map_err(tract_err(name, "cost"))? {
                if let tract_onnx::tract_core::ops::Cost::FMA(dt) = cost {
                    let count = count.to_i64().unwrap_or(0) as f64;
                    if dt.is_float() {
                        fma += count;
                    } else {
                        int += count;
                    }
                }
            }
        }
        Ok((2.0 * fma, 2.0 * int))
    }

    /// Plans the network for `v` cameras. With `erpe` given, the table becomes a constant
    /// of the graph (folded before optimization) and the plan has three inputs. The other
    /// options are the defaults ([`PlanOptions`]).
    pub fn plan(&self, v: usize, erpe: Option<Arc<Tensor>>) -> Result<NetworkPlan> {
        self.plan_with(v, erpe, &PlanOptions::default())
    }

    /// [`Network::plan`] with every option given.
    pub fn plan_with(
        &self,
        v: usize,
        erpe: Option<Arc<Tensor>>,
        options: &PlanOptions,
    ) -> Result<NetworkPlan> {
        let t0 = Instant::now();
        let name = self.name.as_str();
        let (n, ch) = (self.contract.tokens(), self.contract.channels);
        let model = self.inference_model(v)?;
        let mut typed = model.into_typed().map_err(tract_err(name, "typing"))?;
        let baked = erpe.is_some();
        if let Some(table) = erpe {
            if table.shape() != [v, n, ch] {
                return Err(Error::Shape(format!(
                    "ERPE table {:?}, expected [{v}, {n}, {ch}]",
                    table.shape()
                )));
            }
            let outlet = typed.input_outlets().map_err(tract_err(name, "inputs"))?[1];
            typed.node_mut(outlet.node).op =
                Box::new(Const::new(table.clone()).map_err(tract_err(name, "baking ERPE"))?);
            typed.inputs.retain(|o| *o != outlet);
            let fact = TypedFact::try_from(table).map_err(tract_err(name, "baking ERPE"))?;
            typed
                .set_outlet_fact(outlet, fact)
                .map_err(tract_err(name, "baking ERPE"))?;
        }
        let (mut fused, mut prior, mut pointwise, mut linear) = (0, (0, None), 0, (0, 0));
        let (mut tent, mut standalone_norms, mut anchor_bias) = (0, 0, 0);
        let mut depth_to_space = 0;
        let mut int8_linears = 0;
        let mut grouped_linear = 0;
        let mut up_stages = 0;
        let mut int8_convs = 0;
        let mut int8_narrow_linears = 0;
        let mut int8_attention = 0;
        let mut bf16_attention = 0;
        if options.fused_attention
            || options.fused_prior
            || options.fused_conv
            || options.fused_linear
        {
            // The patterns are matched on the decluttered graph, where tract has folded the
            // transposes around the attention MatMuls into EinSum axes.
            typed.declutter().map_err(tract_err(name, "decluttering"))?;
        }
        if options.fused_attention {
            fused = super::passes::fused_attention(&mut typed)
                .map_err(tract_err(name, "attention pass"))?;
        }
        if options.fused_prior {
            prior = super::anchor_prior::fused_anchor_prior(&mut typed, &self.contract)
                .map_err(tract_err(name, "anchor prior pass"))?;
            let c = &self.contract;
            tent = super::tent_sample::fused_tent_sample(
                &mut typed,
                (c.width / c.patch) as usize,
                (c.height / c.patch) as usize,
            )
            .map_err(tract_err(name, "anchor sampling pass"))?
            .0;
            anchor_bias = super::anchor_bias::fused_anchor_bias(&mut typed)
                .map_err(tract_err(name, "anchor bias pass"))?
                .0;
        }
        if options.fused_conv {
            // Before the f32 passes: its ConvInteger is no f32 Conv, but its f32 fallback is
            // a NexoConv, which the ReLU pass then takes like the others.
            // The patch embedding first: its quantized convolution would match the int8
            // convolution pass too.
            let patch = super::patch_embed::fused_patch_embed(&mut typed)
                .map_err(tract_err(name, "patch embedding pass"))?;
            let (convs, _) = super::conv_int8::fused_conv_int8(&mut typed)
                .map_err(tract_err(name, "int8 convolution pass"))?;
            int8_convs = super::conv_int8::int8_convs(&typed);
            pointwise = patch
                + convs
                + super::pointwise::fused_pointwise(&mut typed)
                    .map_err(tract_err(name, "pointwise convolution pass"))?
                + super::conv::fused_conv(&mut typed)
                    .map_err(tract_err(name, "convolution pass"))?
                + super::deconv::fused_deconv(&mut typed)
                    .map_err(tract_err(name, "transposed convolution pass"))?
                + super::plane_deconv::fused_plane_deconv(&mut typed)
                    .map_err(tract_err(name, "one-channel transposed convolution pass"))?
                + super::depthwise::fused_depthwise(&mut typed)
                    .map_err(tract_err(name, "depthwise convolution pass"))?;
            // Not counted: the ReLUs join ops counted above.
            super::pointwise::fused_relu(&mut typed).map_err(tract_err(name, "ReLU pass"))?;
            // After the ReLU pass, whose ReLUs the stage's 1×1 convolutions carry.
            up_stages = super::up_stage::fused_up_stage(&mut typed)
                .map_err(tract_err(name, "upsampling stage pass"))?;
            depth_to_space = super::depth_to_space::fused_depth_to_space(&mut typed)
                .map_err(tract_err(name, "depth-to-space pass"))?;
        }
        if options.fused_linear {
            // Products writing their weight's axis mid-output take that axis last first, so
            // that the next pass takes them with their bias.
            super::product_layout::plain_products(&mut typed)
                .map_err(tract_err(name, "product layout pass"))?;
            // After the attention pass, which matches the projections' consumers.
            linear.0 =
                super::linear::fused_linear(&mut typed).map_err(tract_err(name, "linear pass"))?;
            linear.1 = super::linear::fused_layer_norm(&mut typed)
                .map_err(tract_err(name, "layer norm pass"))?;
            grouped_linear = super::linear_group::grouped_linear(&mut typed)
                .map_err(tract_err(name, "linear group pass"))?;
            // The norms left (their output goes elsewhere than into linear layers).
            standalone_norms = super::layer_norm::fused_standalone_layer_norm(&mut typed)
                .map_err(tract_err(name, "standalone layer norm pass"))?;
            int8_linears = super::linear::int8_linears(&typed);
            int8_narrow_linears = super::linear::int8_narrow_linears(&typed);
            if options.bf16_attention.unwrap_or(int8_linears > 0) {
                bf16_attention = super::attention::bf16_products(&mut typed);
            }
            // The network is quantized: its attention takes integer scores too (unless it
            // took bf16 products, faster on every attention kind: docs/performance.md).
            if int8_linears > 0 && options.int8_scores && bf16_attention == 0 {
                int8_attention = super::attention::int8_scores(&mut typed);
            }
            crate::kernels::linear::prepare().map_err(|e| Error::Model {
                path: name.into(),
                reason: e.to_string(),
            })?;
        }
        // Last: the element-wise chains the other passes left (the output stage).
        let map_chains = if options.fused_conv {
            super::map_chain::fused_map_chains(&mut typed)
                .map_err(tract_err(name, "element-wise chain pass"))?
                .0
        } else {
            0
        };
        let mut optimized = typed
            .into_optimized()
            .map_err(tract_err(name, "optimizing"))?;
        let rewritten = super::passes::trailing_softmax(&mut optimized)
            .map_err(tract_err(name, "softmax pass"))?;
        let plan = optimized
            .into_runnable()
            .map_err(tract_err(name, "planning"))?;
        let state = plan.spawn().map_err(tract_err(name, "spawning state"))?;
        Ok(NetworkPlan {
            plan,
            state,
            baked_erpe: baked,
            softmax_rewrites: rewritten,
            fused_attention: fused,
            fused_prior: prior.0,
            fused_prior_difference: prior.1,
            fused_tent_sample: tent,
            fused_anchor_bias: anchor_bias,
            fused_depth_to_space: depth_to_space,
            fused_map_chains: map_chains,
            fused_standalone_norms: standalone_norms,
            fused_conv: pointwise,
            fused_up_stages: up_stages,
            fused_linear: linear.0,
            fused_layer_norm: linear.1,
            grouped_linear,
            int8_linears,
            int8_convs,
            int8_narrow_linears,
            int8_attention,
            bf16_attention,
            prepare_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// The ERPE MLP, planned for a camera count: Fourier features → ERPE embedding.
pub struct ErpeMlp {
    pub name: String,
    plan: Arc<TypedSimplePlan>,
    v: usize,
    n: usize,
    f: usize,
}

impl ErpeMlp {
    pub fn load(name: &str, bytes: &[u8], net: &ModelContract, v: usize) -> Result<ErpeMlp> {
        let proto = decode(name, bytes)?;
        erpe_mlp_contract(name, &proto, net)?;
        let mut model = tract_onnx::onnx()
            .model_for_proto_model(&proto)
            .map_err(tract_err(name, "loading"))?;
        let (n, f) = (net.tokens(), net.fourier_dim);
        model
            .set_input_fact(0, f32::fact([v, n, f]).into())
            .map_err(tract_err(name, "setting input shape"))?;
        let plan = model
            .into_optimized()
            .and_then(|m| m.into_runnable())
            .map_err(tract_err(name, "optimizing"))?;
        Ok(ErpeMlp {
            name: name.into(),
            plan,
            v,
            n,
            f,
        })
    }

    /// Runs the MLP once on a [V, N, F] table; returns the [V, N, C] embedding tensor.
    /// Calibration-time work: allocates.
    pub fn run(&self, fourier: &[f32]) -> Result<Arc<Tensor>> {
        let input = Tensor::from_shape(&[self.v, self.n, self.f], fourier)
            .map_err(tract_err(&self.name, "input"))?;
        let mut out = self
            .plan
            .run(tvec![input.into_tvalue()])
            .map_err(tract_err(&self.name, "running"))?;
        let t = out.remove(0).into_tensor();
        Ok(t.into_arc_tensor())
    }
}
