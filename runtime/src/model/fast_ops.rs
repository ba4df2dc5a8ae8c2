//! statedrive's own implementations of the ops tract runs slowly on this
//! model, plugged into tract without forking it: the maths of
//! [`crate::model::kernels`] behind tract's op traits.
//!
//! Three ops, each switchable for side-by-side measurement ([`FastOps`]):
//!
//! - **ELU**: registered for the ONNX `Elu` node through
//!   `Onnx::op_register`, as one in-place element-wise op, where tract
//!   expands it into `LT`, `Exp`, `Sub` and `Iff` over a boolean tensor;
//! - **Softmax**: after tract has optimised a part, each of its softmax
//!   nodes over the last axis of an f32 tensor (the attention rows) is
//!   swapped for [`RowSoftmax`], a fused single-row kernel. Swapping after
//!   optimisation, not at load, leaves tract's axis rewrites (which move the
//!   softmax between `[3, 73, 73]` and `[1, 3, 73, 73]`) as they were; a
//!   softmax over another axis keeps tract's op;
//! - **Conv**: before tract optimises a part, each chain of unpadded f32
//!   NCHW convolutions with constant weights (the backbone's five), with
//!   the ELU after each where our ELU op is there, is swapped for one
//!   [`ConvChainOp`] ([`crate::model::conv`]: direct, register-blocked,
//!   NHWC inside). Swapping before optimisation keeps tract from lowering
//!   them to im2col and a matrix product; a convolution of another kind
//!   (padded, dilated, grouped, quantised, weights not constant) keeps
//!   tract's op. Its buffers and its output tensor are made once per
//!   session (the op's state) and reused every frame.
//!
//! Start-up only (building the framework, rewriting a model). The ops' eval
//! runs on the tick: in place on the tensor tract hands over (ELU,
//! softmax) or into the session's own buffers (conv), no allocation, no
//! clock, no I/O, no panic (errors are `TractResult`s).

use tract_hir::internal::{ElementWiseIntoHir, InferenceOp};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use std::sync::Arc;

use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::model::conv::{Attention, AttentionScratch, ChainScratch, ConvChain, ConvSpec};
use crate::model::kernels::{self, Isa};

/// Which of statedrive's ops a plan uses; the default is all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastOps {
    /// ELU as one fused element-wise op.
    pub elu: bool,
    /// Softmax over the last axis as one fused row kernel.
    pub softmax: bool,
    /// Chains of convolutions (and their ELUs) as one direct-convolution op.
    pub conv: bool,
    /// Products of activations by constant weights (with their bias and
    /// residual adds) on the same kernel, reading the activations unpacked.
    pub linear: bool,
    /// The attention core (q kᵀ, scale, softmax, · v) as one op per layer.
    pub attention: bool,
}

impl Default for FastOps {
    fn default() -> FastOps {
        FastOps::ALL
    }
}

impl FastOps {
    /// Every op statedrive implements; each beats tract's own on this model
    /// (measured side by side, `scripts/bench.sh`, docs/performance.md).
    pub const ALL: FastOps = FastOps {
        elu: true,
        softmax: true,
        conv: true,
        linear: true,
        attention: true,
    };
    /// tract's own ops only (what the plan was before these existed).
    pub const NONE: FastOps = FastOps {
        elu: false,
        softmax: false,
        conv: false,
        linear: false,
        attention: false,
    };

    /// Parse a comma-separated list: `all`, `none`, or any of `elu`,
    /// `softmax`, `conv`, `linear`, `attention`.
    pub fn parse(s: &str) -> Result<FastOps, String> {
        let mut ops = FastOps::NONE;
        for word in s.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            match word {
                "all" => ops = FastOps::ALL,
                "none" => {}
                "elu" => ops.elu = true,
                "softmax" => ops.softmax = true,
                "conv" => ops.conv = true,
                "linear" => ops.linear = true,
                "attention" => ops.attention = true,
                other => {
                    return Err(format!(
                        "unknown op {other:?}: the ops are elu, softmax, conv, linear, attention (or all, none)"
                    ));
                }
            }
        }
        Ok(ops)
    }

    /// The list [`FastOps::parse`] reads back.
    pub fn name(self) -> String {
        if self == FastOps::ALL {
            return "all".into();
        }
        let on: Vec<&str> = [
            (self.elu, "elu"),
            (self.softmax, "softmax"),
            (self.conv, "conv"),
            (self.linear, "linear"),
            (self.attention, "attention"),
        ]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
        .collect();
        if on.is_empty() {
            "none".into()
        } else {
            on.join(",")
        }
    }

    /// tract's ONNX framework with these ops registered.
    pub fn framework(self) -> tract_onnx::Onnx {
        let mut onnx = tract_onnx::onnx();
        if self.elu {
            onnx.op_register.insert("Elu", elu_builder);
        }
        onnx
    }

    /// Swap each chain of convolutions of the decluttered (not yet
    /// optimised) model for one [`ConvChainOp`] (when `conv` is on); how
    /// many convolutions were swapped.
    pub fn rewrite_decluttered(self, model: &mut TypedModel) -> TractResult<usize> {
        if !self.conv {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        let mut taken = vec![false; model.nodes().len()];
        for id in model.eval_order()? {
            if taken.get(id).copied().unwrap_or(true) {
                continue;
            }
            let Some(first) = conv_spec(model, id)? else {
                continue;
            };
            // Follow the chain: conv, its ELU if ours follows, the next conv.
            let input = model.node(id).inputs[0];
            let Some([_, c, h, w]) = concrete4(model.outlet_fact(input)?) else {
                continue;
            };
            let mut specs = vec![first];
            let mut nodes = vec![id];
            let mut end = id;
            loop {
                if let Some(next) = sole_successor(model, end)
                    && let Some(alpha) = our_elu(model, next)
                    && let Some(last) = specs.last_mut()
                    && last.elu.is_none()
                {
                    last.elu = Some(alpha);
                    nodes.push(next);
                    end = next;
                    continue;
                }
                if let Some(next) = sole_successor(model, end)
                    && model.node(next).inputs.first() == Some(&OutletId::new(end, 0))
                    && let Some(spec) = conv_spec(model, next)?
                {
                    specs.push(spec);
                    nodes.push(next);
                    end = next;
                    continue;
                }
                break;
            }
            let Ok(chain) = ConvChain::new(&specs, c, h, w) else {
                continue;
            };
            let [oc, oh, ow] = chain.output_shape();
            let want = model.outlet_fact(OutletId::new(end, 0))?;
            if concrete4(want) != Some([1, oc, oh, ow]) {
                continue;
            }
            for n in &nodes {
                if let Some(t) = taken.get_mut(*n) {
                    *t = true;
                }
            }
            let op = ConvChainOp {
                chain: Arc::new(chain),
                isa,
                shape: [1, oc, oh, ow],
            };
            let mut patch = TypedModelPatch::new("statedrive conv chain");
            let tap = patch.tap_model(model, input)?;
            let name = format!("{}.statedrive_chain", model.node(id).name);
            let out = patch.wire_node(name, op, &[tap])?[0];
            patch.shunt_outside(model, OutletId::new(end, 0), out)?;
            patch.apply(model)?;
            swapped += specs.len();
        }
        Ok(swapped)
    }

    /// Swap each attention core of the decluttered model (the exporter's
    /// `qkv` reshape, its three slices, q kᵀ, the scale, the softmax and
    /// · v) for one [`AttentionOp`] (when `attention` is on); how many were
    /// swapped. A core whose softmax is also read elsewhere (the last
    /// layer's, which gives the attention map) keeps tract's nodes.
    pub fn rewrite_attention(self, model: &mut TypedModel) -> TractResult<usize> {
        if !self.attention {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        for id in model.eval_order()? {
            let Some((qkv, att, end)) = attention_core(model, id)? else {
                continue;
            };
            let op = AttentionOp { att, isa };
            let mut patch = TypedModelPatch::new("statedrive attention");
            let tap = patch.tap_model(model, qkv)?;
            let name = format!("{}.statedrive_attention", model.node(id).name);
            let out = patch.wire_node(name, op, &[tap])?[0];
            patch.shunt_outside(model, OutletId::new(end, 0), out)?;
            patch.apply(model)?;
            swapped += 1;
        }
        Ok(swapped)
    }

    /// Swap each product of an activation by constant weights in the
    /// decluttered model, with the bias add and the residual add that follow
    /// it, for one [`LinearOp`] (when `linear` is on); how many were swapped.
    pub fn rewrite_linear(self, model: &mut TypedModel) -> TractResult<usize> {
        if !self.linear {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        for id in model.eval_order()? {
            let Some((weight, m, k, n)) = linear_product(model, id)? else {
                continue;
            };
            // The bias add, then the residual add, when they follow.
            let mut end = id;
            let mut bias = None;
            if let Some(next) = sole_successor(model, end)
                && let Some(b) = const_add(model, next, end, n)?
            {
                bias = Some(b);
                end = next;
            }
            let out_fact = model.outlet_fact(OutletId::new(end, 0))?.clone();
            let mut residual = None;
            if let Some(next) = sole_successor(model, end)
                && let Some(other) = residual_add(model, next, end, &out_fact)?
            {
                residual = Some(other);
                end = next;
            }
            let Some(shape) = out_fact.shape.as_concrete().map(TVec::<usize>::from) else {
                continue;
            };
            let Ok(chain) = ConvChain::linear(&weight, bias.as_deref(), m, k, n) else {
                continue;
            };
            let op = LinearOp {
                chain: Arc::new(chain),
                isa,
                shape,
            };
            let mut patch = TypedModelPatch::new("statedrive linear");
            let mut inputs = tvec![patch.tap_model(model, model.node(id).inputs[0])?];
            if let Some(r) = residual {
                inputs.push(patch.tap_model(model, r)?);
            }
            let name = format!("{}.statedrive_linear", model.node(id).name);
            let out = patch.wire_node(name, op, &inputs)?[0];
            patch.shunt_outside(model, OutletId::new(end, 0), out)?;
            patch.apply(model)?;
            swapped += 1;
        }
        Ok(swapped)
    }

    /// Swap the optimised model's last-axis f32 softmax nodes for
    /// [`RowSoftmax`] (when `softmax` is on), and its ELU nodes for
    /// [`EluOp`] (when `elu` is on); how many softmaxes were swapped.
    pub fn rewrite(self, model: &mut TypedModel) -> TractResult<usize> {
        if self.elu {
            for id in 0..model.nodes().len() {
                if let Some(alpha) = our_elu(model, id) {
                    let isa = Isa::detect();
                    model.node_mut(id).op = Box::new(EluOp {
                        alpha_bits: alpha.to_bits(),
                        isa,
                    });
                }
            }
        }
        if !self.softmax {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        for id in 0..model.nodes().len() {
            let node = model.node(id);
            let Some(sm) = node.op_as::<Softmax>() else {
                continue;
            };
            let fact = model.outlet_fact(OutletId::new(id, 0))?;
            let rank = fact.rank();
            if sm.kind == SoftmaxKind::Softmax
                && sm.quant_output_dt.is_none()
                && fact.datum_type == f32::datum_type()
                && rank > 0
                && *sm.axes == [rank - 1]
            {
                let op = RowSoftmax {
                    isa,
                    tract: sm.clone(),
                };
                model.node_mut(id).op = Box::new(op);
                swapped += 1;
            }
        }
        Ok(swapped)
    }
}

fn elu_builder(
    _ctx: &tract_onnx::model::ParsingContext,
    node: &tract_onnx::pb::NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let alpha: f32 = node.get_attr_opt("alpha")?.unwrap_or(1.0);
    let op = ElementWiseOp(
        Box::new(FusedElu {
            alpha_bits: alpha.to_bits(),
            isa: Isa::detect(),
        }),
        None,
    );
    Ok((op.into_hir(), vec![]))
}

/// ELU as one in-place pass ([`kernels::elu`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct FusedElu {
    /// α's bits (an op must be `Eq`; f32 is not).
    alpha_bits: u32,
    isa: Isa,
}

impl ElementWiseMiniOp for FusedElu {
    fn name(&self) -> String {
        "StatedriveElu".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "alpha: {}, kernel: {}",
            f32::from_bits(self.alpha_bits),
            self.isa.name()
        )])
    }

    fn eval_in_place(&self, t: &mut Tensor, _out_dt: Option<DatumType>) -> TractResult<()> {
        let alpha = f32::from_bits(self.alpha_bits);
        let dt = t.datum_type();
        let mut plain = t.try_as_plain_ram_mut()?;
        if dt == f32::datum_type() {
            kernels::elu(self.isa, plain.as_slice_mut::<f32>()?, alpha);
        } else if dt == f64::datum_type() {
            let alpha = f64::from(alpha);
            for x in plain.as_slice_mut::<f64>()? {
                if *x <= 0.0 {
                    *x = alpha * x.exp_m1();
                }
            }
        } else {
            bail!("Elu: statedrive's kernel takes f32 or f64 tensors, this one is {dt:?}");
        }
        Ok(())
    }
}

/// ELU in the optimised plan: [`FusedElu`]'s arithmetic, in place on the
/// input when tract hands it over unshared, else into the session's own
/// tensor (tract's element-wise wrapper copies a shared input into a new
/// one every frame).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct EluOp {
    alpha_bits: u32,
    isa: Isa,
}

impl Op for EluOp {
    fn name(&self) -> StaticName {
        "StatedriveElu".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "alpha: {}, kernel: {}",
            f32::from_bits(self.alpha_bits),
            self.isa.name()
        )])
    }

    op_as_typed_op!();
}

impl EluOp {
    fn apply(&self, t: &mut Tensor) -> TractResult<()> {
        FusedElu {
            alpha_bits: self.alpha_bits,
            isa: self.isa,
        }
        .eval_in_place(t, None)
    }
}

impl EvalOp for EluOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let mut t = args_1!(inputs).into_tensor();
        self.apply(&mut t)?;
        Ok(tvec!(t.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(Kept::default())))
    }
}

/// The tensor an in-place op ([`EluOp`], [`RowSoftmax`]) writes when
/// tract hands it a shared input.
#[derive(Debug, Clone, Default)]
struct Kept {
    out: Option<Arc<Tensor>>,
}

impl Kept {
    /// `f` on `input` in place when it is unshared, else on a copy in the
    /// kept tensor (made once, again only if the shape or type changes or
    /// tract still holds last frame's).
    fn run(
        &mut self,
        input: TValue,
        f: impl FnOnce(&mut Tensor) -> TractResult<()>,
    ) -> TractResult<TValue> {
        let mut input = input.into_arc_tensor();
        if let Some(t) = Arc::get_mut(&mut input) {
            f(t)?;
            return Ok(TValue::from_const(input));
        }
        let fits = |o: &mut Arc<Tensor>| {
            o.shape() == input.shape()
                && o.datum_type() == input.datum_type()
                && Arc::get_mut(o).is_some()
        };
        if !self.out.as_mut().is_some_and(fits) {
            self.out = Some(Arc::new(input.deep_clone()));
        }
        let Some(out) = self.out.as_mut().and_then(Arc::get_mut) else {
            bail!("its output tensor is shared");
        };
        copy_values(&input, out)?;
        f(out)?;
        self.out
            .clone()
            .map(TValue::from_const)
            .ok_or_else(|| format_err!("no output tensor"))
    }
}

impl OpState for Kept {
    fn eval(
        &mut self,
        ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        if let Some(elu) = op.downcast_ref::<EluOp>() {
            return Ok(tvec!(self.run(input, |t| elu.apply(t))?));
        }
        let Some(sm) = op.downcast_ref::<RowSoftmax>() else {
            bail!("statedrive's kept tensor given another op: {}", op.name());
        };
        if !sm.plain(&input) {
            return sm.tract.eval(ctx, tvec!(input));
        }
        Ok(tvec!(self.run(input, |t| sm.apply(t))?))
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

/// `src`'s values into `dst` (same shape and type: f32 or f64, ELU's).
fn copy_values(src: &Tensor, dst: &mut Tensor) -> TractResult<()> {
    let from = src.try_as_plain_ram()?;
    let mut to = dst.try_as_plain_ram_mut()?;
    if src.datum_type() == f32::datum_type() {
        to.as_slice_mut::<f32>()?
            .copy_from_slice(from.as_slice::<f32>()?);
    } else if src.datum_type() == f64::datum_type() {
        to.as_slice_mut::<f64>()?
            .copy_from_slice(from.as_slice::<f64>()?);
    } else {
        bail!(
            "Elu: statedrive's kernel takes f32 or f64 tensors, this one is {:?}",
            src.datum_type()
        );
    }
    Ok(())
}

impl TypedOp for EluOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let Some(input) = inputs.first() else {
            bail!("StatedriveElu: no input");
        };
        Ok(tvec!(input.datum_type.fact(input.shape.clone())))
    }

    as_op!();
}

/// Softmax over the last axis of an f32 tensor, one row at a time, fused
/// ([`kernels::softmax_rows`]). Keeps tract's op for a tensor whose layout
/// is not plain row-major (never seen in these models).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowSoftmax {
    isa: Isa,
    tract: Softmax,
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        "StatedriveSoftmax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("last axis, kernel: {}", self.isa.name())])
    }

    op_as_typed_op!();
}

impl EvalOp for RowSoftmax {
    op_out_of_plan!();

    fn eval(&self, ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        if !self.plain(&input) {
            return self.tract.eval(ctx, tvec!(input));
        }
        let mut t = input.into_tensor();
        self.apply(&mut t)?;
        Ok(tvec!(t.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(Kept::default())))
    }
}

impl RowSoftmax {
    /// Whether our kernel takes this tensor (f32, row-major).
    fn plain(&self, t: &Tensor) -> bool {
        t.datum_type() == f32::datum_type() && t.strides() == &*Tensor::natural_strides(t.shape())
    }

    fn apply(&self, t: &mut Tensor) -> TractResult<()> {
        let row = t.shape().last().copied().unwrap_or(0);
        let mut plain = t.try_as_plain_ram_mut()?;
        kernels::softmax_rows(self.isa, plain.as_slice_mut::<f32>()?, row);
        Ok(())
    }
}

impl TypedOp for RowSoftmax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        self.tract.output_facts(inputs)
    }

    as_op!();
}

/// The kernel report's name of one of statedrive's products:
/// `statedrive_<kind>_<isa>`.
fn kernel_name(kind: &str, isa: Isa) -> String {
    format!("statedrive_{kind}_{}", isa.name().replace('+', "_"))
}

/// `fill` into a session's kept output tensor of `shape`, handed to tract
/// as a shared value: refilled in place once tract has let go of last
/// frame's, a new one only while it has not. The ops with an output of
/// their own (conv, linear, attention) all run through it.
fn refill(
    out: &mut Arc<Tensor>,
    shape: &[usize],
    fill: impl FnOnce(&mut Tensor) -> TractResult<()>,
) -> TractResult<TVec<TValue>> {
    if Arc::get_mut(out).is_none() {
        *out = Arc::new(Tensor::zero::<f32>(shape)?);
    }
    let Some(t) = Arc::get_mut(out) else {
        bail!("a statedrive op's output tensor is shared");
    };
    fill(t)?;
    Ok(tvec!(TValue::from_const(out.clone())))
}

/// A fixed 4-D shape.
fn concrete4(fact: &TypedFact) -> Option<[usize; 4]> {
    let d = fact.shape.as_concrete()?;
    (fact.datum_type == f32::datum_type() && d.len() == 4).then(|| [d[0], d[1], d[2], d[3]])
}

/// The only node reading `id`'s only output, unless that output is also
/// the model's.
fn sole_successor(model: &TypedModel, id: usize) -> Option<usize> {
    let node = model.node(id);
    let outlet = OutletId::new(id, 0);
    if node.outputs.len() != 1 || model.output_outlets().ok()?.contains(&outlet) {
        return None;
    }
    match &*node.outputs[0].successors {
        [one] => Some(one.node),
        _ => None,
    }
}

/// α, if node `id` is statedrive's ELU.
fn our_elu(model: &TypedModel, id: usize) -> Option<f32> {
    let op = model.node(id).op_as::<ElementWiseOp>()?;
    let elu = op.0.downcast_ref::<FusedElu>()?;
    Some(f32::from_bits(elu.alpha_bits))
}

/// The convolution at node `id` as [`ConvSpec`], if it is one the chain
/// computes: f32, NCHW, batch 1, OIHW constant weights and bias, one
/// group, no padding, no dilation, the same stride both ways.
fn conv_spec(model: &TypedModel, id: usize) -> TractResult<Option<ConvSpec>> {
    let node = model.node(id);
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let ps = &conv.pool_spec;
    let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|x| *x == 1));
    let strides: TVec<usize> = ps.strides.clone().unwrap_or_else(|| tvec![1, 1]);
    let unpadded = match &ps.padding {
        PaddingSpec::Valid => true,
        PaddingSpec::Explicit(b, a) => b.iter().chain(a.iter()).all(|p| *p == 0),
        _ => false,
    };
    if ps.data_format != DataFormat::NCHW
        || conv.kernel_fmt != KernelFormat::OIHW
        || conv.group != 1
        || conv.q_params.is_some()
        || ps.kernel_shape.len() != 2
        || !ones(&ps.dilations)
        || strides.len() != 2
        || strides[0] != strides[1]
        || !unpadded
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let Some([1, _, _, _]) = concrete4(model.outlet_fact(node.inputs[0])?) else {
        return Ok(None);
    };
    let (Some(kernel), Some(bias)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(None);
    };
    let (c_out, c_in) = (ps.output_channels, ps.input_channels);
    let (kh, kw) = (ps.kernel_shape[0], ps.kernel_shape[1]);
    if kernel.datum_type() != f32::datum_type()
        || bias.datum_type() != f32::datum_type()
        || kernel.shape() != [c_out, c_in, kh, kw]
        || bias.len() != c_out
    {
        return Ok(None);
    }
    let plain = |t: &Tensor| -> TractResult<Vec<f32>> {
        Ok(t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
    };
    Ok(Some(ConvSpec {
        weight: plain(&kernel)?,
        bias: plain(&bias)?,
        c_out,
        c_in,
        kh,
        kw,
        stride: strides[0],
        elu: None,
    }))
}

/// A product by constant weights: `(W [k, n] row-major, m, k, n)`.
type Product = (Vec<f32>, usize, usize, usize);

/// The [`Product`] if node `id` is an f32 `EinSum` of a
/// non-constant `[.., m, k]` by a constant `[.., k, n]` into `[.., m, n]`,
/// every other axis of size 1 (a contraction over several axes, as the
/// attention's output projection `mbk,bkn->amn`, counts as one of their
/// product, when they lie in the same order in both).
fn linear_product(model: &TypedModel, id: usize) -> TractResult<Option<Product>> {
    let node = model.node(id);
    let Some(op) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let (a_fact, w_fact) = (
        model.outlet_fact(node.inputs[0])?,
        model.outlet_fact(node.inputs[1])?,
    );
    let out_fact = model.outlet_fact(OutletId::new(id, 0))?;
    let (Some(a_shape), Some(w), Some(o_shape)) = (
        a_fact.shape.as_concrete(),
        w_fact.konst.clone(),
        out_fact.shape.as_concrete(),
    ) else {
        return Ok(None);
    };
    if a_fact.konst.is_some()
        || w.datum_type() != f32::datum_type()
        || a_fact.datum_type != f32::datum_type()
    {
        return Ok(None);
    }
    let expr = op.axes.to_string();
    let Some((ins, out)) = expr.split_once("->") else {
        return Ok(None);
    };
    let Some((a, wl)) = ins.split_once(',') else {
        return Ok(None);
    };
    // Each operand's axes of size above 1, with their sizes.
    let keep = |letters: &str, shape: &[usize]| -> Option<Vec<(char, usize)>> {
        let l: Vec<char> = letters.chars().collect();
        (l.len() == shape.len()).then(|| {
            l.into_iter()
                .zip(shape.iter().copied())
                .filter(|(_, d)| *d > 1)
                .collect()
        })
    };
    let (Some(a), Some(wk), Some(o)) = (keep(a, a_shape), keep(wl, w.shape()), keep(out, o_shape))
    else {
        return Ok(None);
    };
    // out = [m, n]; a = [m, ks..]; w = [ks.., n]. A single row (m = 1) has
    // lost its m: out = [n], a = [ks..].
    let Some(((n_l, n), ks_w)) = wk.split_last() else {
        return Ok(None);
    };
    let (m, ks_a) = match o.as_slice() {
        [(m_l, m), (o_n, _)]
            if o_n == n_l && a.first().is_some_and(|(l, d)| l == m_l && d == m) =>
        {
            (*m, &a[1..])
        }
        [(o_n, _)] if o_n == n_l => (1, &a[..]),
        _ => return Ok(None),
    };
    if o.last().map(|(_, d)| d) != Some(n) || ks_a != ks_w || ks_a.is_empty() {
        return Ok(None);
    }
    // Every letter of size 1 somewhere is of size 1 everywhere (no broadcast).
    let k: usize = ks_a.iter().map(|(_, d)| d).product();
    if a_shape.iter().product::<usize>() != m * k
        || w.len() != k * n
        || o_shape.iter().product::<usize>() != m * n
    {
        return Ok(None);
    }
    let weight = w.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    Ok(Some((weight, m, k, *n)))
}

/// The bias, if node `id` adds a constant of `n` values along the last
/// axis (every other axis 1) to `from`'s output.
fn const_add(
    model: &TypedModel,
    id: usize,
    from: usize,
    n: usize,
) -> TractResult<Option<Vec<f32>>> {
    let node = model.node(id);
    let Some(bin) = node.op_as::<TypedBinOp>() else {
        return Ok(None);
    };
    if !bin.0.is::<tract_onnx::tract_core::ops::math::Add>() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let other = if node.inputs[0].node == from {
        node.inputs[1]
    } else {
        node.inputs[0]
    };
    let Some(c) = model.outlet_fact(other)?.konst.clone() else {
        return Ok(None);
    };
    let shape = c.shape();
    if c.datum_type() != f32::datum_type() || c.len() != n || shape.last() != Some(&n) {
        return Ok(None);
    }
    // The sum's shape must be the product's (no broadcast that grows it).
    let (ours, sum) = (
        model.outlet_fact(OutletId::new(from, 0))?,
        model.outlet_fact(OutletId::new(id, 0))?,
    );
    if ours.shape != sum.shape {
        return Ok(None);
    }
    Ok(Some(c.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()))
}

/// The other operand, if node `id` adds a non-constant tensor of exactly
/// `fact`'s shape to `from`'s output.
fn residual_add(
    model: &TypedModel,
    id: usize,
    from: usize,
    fact: &TypedFact,
) -> TractResult<Option<OutletId>> {
    let node = model.node(id);
    let Some(bin) = node.op_as::<TypedBinOp>() else {
        return Ok(None);
    };
    if !bin.0.is::<tract_onnx::tract_core::ops::math::Add>() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let other = if node.inputs[0].node == from {
        node.inputs[1]
    } else {
        node.inputs[0]
    };
    if other.node == from {
        return Ok(None);
    }
    let f = model.outlet_fact(other)?;
    let sum = model.outlet_fact(OutletId::new(id, 0))?;
    if f.konst.is_some()
        || f.datum_type != f32::datum_type()
        || f.shape != fact.shape
        || sum.shape != fact.shape
    {
        return Ok(None);
    }
    Ok(Some(other))
}

/// The only successor of `id`'s output, if it is `want`.
fn only_into(model: &TypedModel, id: usize, want: usize) -> bool {
    sole_successor(model, id) == Some(want)
}

/// `(qkv outlet, shape, the node whose output the core gives)` if Softmax
/// node `sm` closes an attention core as the exporter writes it.
fn attention_core(
    model: &TypedModel,
    sm: usize,
) -> TractResult<Option<(OutletId, Attention, usize)>> {
    let node = model.node(sm);
    let Some(op) = node.op_as::<Softmax>() else {
        return Ok(None);
    };
    let einsum = |id: usize, expr: &str| {
        model.node(id).op_as::<EinSum>().is_some_and(|e| {
            e.q_params.is_none()
                && e.operating_dt == f32::datum_type()
                && e.axes.to_string() == expr
        })
    };
    // softmax ← Mul(q kᵀ, scale); · v after it.
    let Some(e2) = sole_successor(model, sm) else {
        return Ok(None);
    };
    let mul = node.inputs[0].node;
    if op.kind != SoftmaxKind::Softmax
        || *op.axes != [2]
        || !einsum(e2, "bmk,kcbn->mbn")
        || model.node(e2).inputs[0].node != sm
    {
        return Ok(None);
    }
    let mul_node = model.node(mul);
    let Some(bin) = mul_node.op_as::<TypedBinOp>() else {
        return Ok(None);
    };
    if !bin.0.is::<tract_onnx::tract_core::ops::math::Mul>()
        || mul_node.inputs.len() != 2
        || !only_into(model, mul, sm)
    {
        return Ok(None);
    }
    let e1 = mul_node.inputs[0].node;
    let Some(scale) = model.outlet_fact(mul_node.inputs[1])?.konst.clone() else {
        return Ok(None);
    };
    if scale.datum_type() != f32::datum_type()
        || scale.len() != 1
        || !einsum(e1, "mdbk,ncbk->bmn")
        || !only_into(model, e1, mul)
    {
        return Ok(None);
    }
    let scale = scale.try_as_plain_ram()?.as_slice::<f32>()?[0];
    // q, k, v: slices 0..1, 1..2, 2..3 of axis 1 of one reshape of qkv.
    let slice_of = |outlet: OutletId, i: usize| -> Option<usize> {
        let n = model.node(outlet.node);
        let s = n.op_as::<Slice>()?;
        (s.axis == 1 && s.start == TDim::from(i as i64) && s.end == TDim::from(i as i64 + 1))
            .then_some(n.inputs[0].node)
    };
    let e1n = model.node(e1);
    let (Some(rq), Some(rk), Some(rv)) = (
        slice_of(e1n.inputs[0], 0),
        slice_of(e1n.inputs[1], 1),
        model.node(e2).inputs.get(1).and_then(|o| slice_of(*o, 2)),
    ) else {
        return Ok(None);
    };
    if rq != rk
        || rk != rv
        || !only_into(model, e1n.inputs[0].node, e1)
        || !only_into(model, e1n.inputs[1].node, e1)
    {
        return Ok(None);
    }
    let v_slice = model.node(e2).inputs[1].node;
    if !only_into(model, v_slice, e2) {
        return Ok(None);
    }
    // The reshape: [t, 3·h·d] → [t, 3, h, d], row-major (the same memory).
    let reshape = model.node(rq);
    let Some(AxisOp::Reshape(..)) = reshape.op_as::<AxisOp>() else {
        return Ok(None);
    };
    let qkv = reshape.inputs[0];
    let (Some(i), Some(o), Some(out)) = (
        model
            .outlet_fact(qkv)?
            .shape
            .as_concrete()
            .map(|s| s.to_vec()),
        model
            .outlet_fact(OutletId::new(rq, 0))?
            .shape
            .as_concrete()
            .map(|s| s.to_vec()),
        model
            .outlet_fact(OutletId::new(e2, 0))?
            .shape
            .as_concrete()
            .map(|s| s.to_vec()),
    ) else {
        return Ok(None);
    };
    let [t, h3d] = i[..] else {
        return Ok(None);
    };
    let [t2, 3, h, d] = o[..] else {
        return Ok(None);
    };
    if t2 != t
        || h3d != 3 * h * d
        || out != [t, h, d]
        || model.outlet_fact(qkv)?.datum_type != f32::datum_type()
    {
        return Ok(None);
    }
    let att = Attention {
        tokens: t,
        heads: h,
        dim: d,
        scale,
    };
    Ok(Some((qkv, att, e2)))
}

/// The attention core as one op: [`Attention::run`].
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionOp {
    att: Attention,
    isa: Isa,
}

/// As [`ConvChainOp`]'s (the scale is compared as a float).
impl Eq for AttentionOp {}

impl Op for AttentionOp {
    fn name(&self) -> StaticName {
        "StatedriveAttention".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let a = &self.att;
        Ok(vec![format!(
            "{} tokens, {} heads of {}, scale {}; kernel: {}",
            a.tokens,
            a.heads,
            a.dim,
            a.scale,
            self.isa.name()
        )])
    }

    op_as_typed_op!();
}

impl AttentionOp {
    /// Its kernel's name in the kernel report: `statedrive_attention_<isa>`.
    pub fn kernel_name(&self) -> String {
        kernel_name("attention", self.isa)
    }

    fn shape(&self) -> [usize; 3] {
        [self.att.tokens, self.att.heads, self.att.dim]
    }

    fn compute(
        &self,
        scratch: &mut AttentionScratch,
        input: &Tensor,
        out: &mut Tensor,
    ) -> TractResult<()> {
        let input = input.try_as_plain_ram()?;
        let mut plain = out.try_as_plain_ram_mut()?;
        self.att
            .run(
                self.isa,
                scratch,
                input.as_slice::<f32>()?,
                plain.as_slice_mut::<f32>()?,
            )
            .map_err(|e| format_err!("{e}"))
    }
}

impl EvalOp for AttentionOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let mut scratch = self.att.scratch();
        let mut out = Tensor::zero::<f32>(&self.shape())?;
        self.compute(&mut scratch, &input, &mut out)?;
        Ok(tvec!(out.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(AttentionState {
            scratch: self.att.scratch(),
            out: Arc::new(Tensor::zero::<f32>(&self.shape())?),
        })))
    }
}

/// A session's packed operands and output tensor for one [`AttentionOp`].
#[derive(Debug, Clone)]
struct AttentionState {
    scratch: AttentionScratch,
    out: Arc<Tensor>,
}

impl OpState for AttentionState {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let Some(op) = op.downcast_ref::<AttentionOp>() else {
            bail!("StatedriveAttention state given another op: {}", op.name());
        };
        let input = args_1!(inputs);
        let scratch = &mut self.scratch;
        refill(&mut self.out, &op.shape(), |out| {
            op.compute(scratch, &input, out)
        })
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

impl TypedOp for AttentionOp {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.shape())))
    }

    as_op!();
}

/// A product by constant weights, its bias and residual adds: [`ConvChain::run_rows`].
#[derive(Debug, Clone)]
pub struct LinearOp {
    chain: Arc<ConvChain>,
    isa: Isa,
    shape: TVec<usize>,
}

impl PartialEq for LinearOp {
    fn eq(&self, other: &LinearOp) -> bool {
        self.isa == other.isa && self.shape == other.shape && self.chain == other.chain
    }
}

/// As [`ConvChainOp`]'s.
impl Eq for LinearOp {}

impl Op for LinearOp {
    fn name(&self) -> StaticName {
        "StatedriveLinear".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{}; kernel: {}",
            self.chain.describe(),
            self.isa.name()
        )])
    }

    op_as_typed_op!();
}

impl LinearOp {
    /// Its kernel's name in the kernel report: `statedrive_linear_<isa>`.
    pub fn kernel_name(&self) -> String {
        kernel_name("linear", self.isa)
    }

    fn compute(&self, inputs: &[TValue], out: &mut Tensor) -> TractResult<()> {
        let Some(x) = inputs.first() else {
            bail!("StatedriveLinear: no input");
        };
        let x = x.try_as_plain_ram()?;
        let r = inputs.get(1).map(|r| r.try_as_plain_ram()).transpose()?;
        let r = match &r {
            Some(r) => Some(r.as_slice::<f32>()?),
            None => None,
        };
        let mut plain = out.try_as_plain_ram_mut()?;
        self.chain
            .run_rows(
                self.isa,
                x.as_slice::<f32>()?,
                r,
                plain.as_slice_mut::<f32>()?,
            )
            .map_err(|e| format_err!("{e}"))
    }
}

impl EvalOp for LinearOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let mut out = Tensor::zero::<f32>(&self.shape)?;
        self.compute(&inputs, &mut out)?;
        Ok(tvec!(out.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(LinearState {
            out: Arc::new(Tensor::zero::<f32>(&self.shape)?),
        })))
    }
}

/// A session's output tensor for one [`LinearOp`], refilled in place.
#[derive(Debug, Clone)]
struct LinearState {
    out: Arc<Tensor>,
}

impl OpState for LinearState {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let Some(op) = op.downcast_ref::<LinearOp>() else {
            bail!("StatedriveLinear state given another op: {}", op.name());
        };
        refill(&mut self.out, &op.shape, |out| op.compute(&inputs, out))
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

impl TypedOp for LinearOp {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&*self.shape)))
    }

    as_op!();
}

/// A chain of convolutions (with their ELUs) as one op: [`ConvChain`] on
/// an NCHW f32 tensor of batch 1.
#[derive(Debug, Clone)]
pub struct ConvChainOp {
    chain: Arc<ConvChain>,
    isa: Isa,
    shape: [usize; 4],
}

impl PartialEq for ConvChainOp {
    fn eq(&self, other: &ConvChainOp) -> bool {
        self.isa == other.isa && self.shape == other.shape && self.chain == other.chain
    }
}

/// Weights are compared as floats: a weight that is NaN makes two chains
/// unequal, which only costs tract a merge it would not do anyway.
impl Eq for ConvChainOp {}

impl Op for ConvChainOp {
    fn name(&self) -> StaticName {
        "StatedriveConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{}; kernel: {}",
            self.chain.describe(),
            self.isa.name()
        )])
    }

    op_as_typed_op!();
}

impl ConvChainOp {
    /// Its kernel's name in the kernel report: `statedrive_conv_<isa>`.
    pub fn kernel_name(&self) -> String {
        kernel_name("conv", self.isa)
    }

    fn compute(
        &self,
        scratch: &mut ChainScratch,
        input: &Tensor,
        out: &mut Tensor,
    ) -> TractResult<()> {
        let input = input.try_as_plain_ram()?;
        let mut plain = out.try_as_plain_ram_mut()?;
        self.chain
            .run(
                self.isa,
                scratch,
                input.as_slice::<f32>()?,
                plain.as_slice_mut::<f32>()?,
            )
            .map_err(|e| format_err!("{e}"))
    }
}

impl EvalOp for ConvChainOp {
    op_out_of_plan!();

    /// Outside a plan (or a plan without state): fresh buffers.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let mut scratch = self.chain.scratch();
        let mut out = Tensor::zero::<f32>(&self.shape)?;
        self.compute(&mut scratch, &input, &mut out)?;
        Ok(tvec!(out.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(ConvChainState {
            scratch: self.chain.scratch(),
            out: Arc::new(Tensor::zero::<f32>(&self.shape)?),
        })))
    }
}

/// A session's buffers for one [`ConvChainOp`], and its output tensor,
/// handed to tract as a shared value and refilled in place next frame
/// once tract has let go of it (a new one only if it has not).
#[derive(Debug, Clone)]
struct ConvChainState {
    scratch: ChainScratch,
    out: Arc<Tensor>,
}

impl OpState for ConvChainState {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let Some(op) = op.downcast_ref::<ConvChainOp>() else {
            bail!("StatedriveConv state given another op: {}", op.name());
        };
        let input = args_1!(inputs);
        let scratch = &mut self.scratch;
        refill(&mut self.out, &op.shape, |out| {
            op.compute(scratch, &input, out)
        })
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

impl TypedOp for ConvChainOp {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_op_lists() {
        assert_eq!(FastOps::parse("all"), Ok(FastOps::ALL));
        assert_eq!(FastOps::parse("none"), Ok(FastOps::NONE));
        assert_eq!(
            FastOps::parse("softmax"),
            Ok(FastOps {
                elu: false,
                softmax: true,
                conv: false,
                linear: false,
                attention: false,
            })
        );
        assert_eq!(
            FastOps::parse("elu, softmax,conv,linear,attention"),
            Ok(FastOps::ALL)
        );
        assert!(
            FastOps::parse("gelu")
                .unwrap_err()
                .contains("elu, softmax, conv, linear, attention")
        );
        for list in ["all", "none", "elu", "conv", "elu,conv", "softmax,conv"] {
            let ops = FastOps::parse(list).unwrap();
            assert_eq!(FastOps::parse(&ops.name()), Ok(ops));
        }
    }

    /// A one-op model, [rows, len], under tract's op and ours: the same
    /// outputs on random inputs and odd lengths.
    #[test]
    fn row_softmax_matches_tracts_softmax() {
        for (rows, len) in [(1usize, 1usize), (3, 7), (5, 73), (2, 8), (4, 129)] {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact([rows, len])).unwrap();
            let y = model
                .wire_node(
                    "sm",
                    Softmax::new(tvec![1], None, SoftmaxKind::Softmax),
                    &[x],
                )
                .unwrap();
            model.select_output_outlets(&y).unwrap();
            let data: Vec<f32> = (0..rows * len)
                .map(|i| ((i * 48271 % 1009) as f32 / 1009.0 - 0.5) * 20.0)
                .collect();
            let input = Tensor::from_shape(&[rows, len], &data).unwrap();
            let stock = model.clone().into_runnable().unwrap();
            let want = stock.run(tvec![input.clone().into_tvalue()]).unwrap();
            let mut ours = model;
            assert_eq!(FastOps::ALL.rewrite(&mut ours).unwrap(), 1);
            let ours = ours.into_runnable().unwrap();
            let got = ours.run(tvec![input.into_tvalue()]).unwrap();
            let want = want[0].try_as_plain_ram().unwrap();
            let want = want.as_slice::<f32>().unwrap();
            let got = got[0].try_as_plain_ram().unwrap();
            let got = got.as_slice::<f32>().unwrap();
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() <= 1e-6, "[{rows}, {len}]: {g} vs {w}");
            }
        }
    }

    /// A model of convolutions (`(c_out, k, stride, padding)` each, ELU
    /// after each) on `[1, c, h, w]`, weights from a fixed sequence.
    fn conv_model(
        c: usize,
        h: usize,
        w: usize,
        layers: &[(usize, usize, usize, usize)],
    ) -> TypedModel {
        let mut model = TypedModel::default();
        let mut x = model.add_source("x", f32::fact([1, c, h, w])).unwrap();
        let mut c_in = c;
        let mut seed = 1u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12345);
            ((seed >> 8) % 1000) as f32 / 1000.0 - 0.5
        };
        for (i, &(c_out, k, stride, pad)) in layers.iter().enumerate() {
            let weight: Vec<f32> = (0..c_out * c_in * k * k).map(|_| next() * 0.5).collect();
            let bias: Vec<f32> = (0..c_out).map(|_| next() * 0.2).collect();
            let kernel = model
                .add_const(
                    format!("k{i}"),
                    Tensor::from_shape(&[c_out, c_in, k, k], &weight).unwrap(),
                )
                .unwrap();
            let bias = model
                .add_const(
                    format!("b{i}"),
                    Tensor::from_shape(&[c_out], &bias).unwrap(),
                )
                .unwrap();
            let padding = if pad == 0 {
                PaddingSpec::Valid
            } else {
                PaddingSpec::Explicit(tvec![pad, pad], tvec![pad, pad])
            };
            let pool = tract_onnx::tract_core::ops::cnn::PoolSpec {
                data_format: DataFormat::NCHW,
                kernel_shape: tvec![k, k],
                padding,
                dilations: None,
                strides: Some(tvec![stride, stride]),
                input_channels: c_in,
                output_channels: c_out,
            };
            let conv = Conv::new(pool, KernelFormat::OIHW, 1, None);
            x = model
                .wire_node(format!("conv{i}"), conv, &[x, kernel, bias])
                .unwrap()[0];
            let elu = ElementWiseOp(
                Box::new(FusedElu {
                    alpha_bits: 1.0f32.to_bits(),
                    isa: Isa::detect(),
                }),
                None,
            );
            x = model.wire_node(format!("elu{i}"), elu, &[x]).unwrap()[0];
            c_in = c_out;
        }
        model.select_output_outlets(&[x]).unwrap();
        model.into_decluttered().unwrap()
    }

    /// How many convolutions were swapped, the output of a session's third
    /// run, and whether its three outputs lay at one address.
    fn run_model(mut model: TypedModel, ops: FastOps, input: &Tensor) -> (usize, Vec<f32>, bool) {
        let swapped = ops.rewrite_decluttered(&mut model).unwrap();
        model.optimize().unwrap();
        let plan = model.into_runnable().unwrap();
        let mut state = TypedSimpleState::new(&plan).unwrap();
        let mut at = vec![];
        let mut out = vec![];
        for _ in 0..3 {
            let o = state.run(tvec![input.clone().into_tvalue()]).unwrap();
            at.push(o[0].as_arc_tensor().map(|a| Arc::as_ptr(a) as usize));
            out = o[0]
                .try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .to_vec();
        }
        (swapped, out, at.windows(2).all(|w| w[0] == w[1]))
    }

    /// The backbone's shapes and odd ones, under tract's convolution and
    /// ours: the same outputs; a padded convolution keeps tract's.
    #[test]
    fn conv_chain_matches_tracts_conv() {
        type Case = (
            usize,
            usize,
            usize,
            &'static [(usize, usize, usize, usize)],
            usize,
        );
        let cases: [Case; 5] = [
            (
                3,
                88,
                200,
                &[
                    (24, 5, 2, 0),
                    (36, 5, 2, 0),
                    (48, 5, 2, 0),
                    (64, 3, 1, 0),
                    (64, 3, 1, 0),
                ],
                5,
            ),
            (5, 13, 17, &[(7, 3, 2, 0), (19, 2, 1, 0)], 2),
            (2, 9, 9, &[(3, 2, 3, 0)], 1),
            // tract's declutter turns a 1 × 1 convolution into a matrix product first.
            (2, 9, 9, &[(3, 1, 1, 0)], 0),
            // The padded second layer stays tract's; the first is ours.
            (4, 12, 12, &[(9, 3, 1, 0), (6, 3, 1, 1)], 1),
        ];
        for (c, h, w, layers, expect) in cases {
            let model = conv_model(c, h, w, layers);
            let data: Vec<f32> = (0..c * h * w)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let input = Tensor::from_shape(&[1, c, h, w], &data).unwrap();
            let (none, want, _) = run_model(model.clone(), FastOps::NONE, &input);
            let (swapped, got, same_tensor) = run_model(model, FastOps::ALL, &input);
            assert_eq!((none, swapped), (0, expect), "{layers:?}");
            // Where our op gives the model's output, every frame refills one
            // tensor: nothing allocated per frame.
            if swapped == layers.len() {
                assert!(same_tensor, "{layers:?}: a new output tensor each run");
            }
            assert_eq!(got.len(), want.len());
            // Two f32 summation orders over up to 600 terms a layer and five
            // layers (values near 3 here): a few ulp a layer apart. Each is
            // held to the f64 definition in `conv`'s own tests.
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                    "{layers:?}: {g} vs {w}"
                );
            }
        }
    }

    /// `x [1, m, k] · W [k, n]`, optionally `+ bias`, optionally `+ r`
    /// (a second input), as the exporter's decluttered stages have them.
    fn linear_model(
        m: usize,
        k: usize,
        n: usize,
        expr: &str,
        bias: bool,
        residual: bool,
    ) -> TypedModel {
        use tract_onnx::tract_core::ops::math::add;
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([1, m, k])).unwrap();
        let w: Vec<f32> = (0..k * n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.01)
            .collect();
        let w = model
            .add_const("w", Tensor::from_shape(&[k, n], &w).unwrap())
            .unwrap();
        let einsum = EinSum::new(expr.parse().unwrap(), f32::datum_type());
        let mut y = model.wire_node("mm", einsum, &[x, w]).unwrap()[0];
        let out_shape = model
            .outlet_fact(y)
            .unwrap()
            .shape
            .as_concrete()
            .unwrap()
            .to_vec();
        if bias {
            let mut shape = vec![1; out_shape.len()];
            shape[out_shape.len() - 1] = n;
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.01).collect();
            let b = model
                .add_const("b", Tensor::from_shape(&shape, &b).unwrap())
                .unwrap();
            y = model.wire_node("bias", add(), &[y, b]).unwrap()[0];
        }
        if residual {
            let r = model.add_source("r", f32::fact(&*out_shape)).unwrap();
            y = model.wire_node("res", add(), &[r, y]).unwrap()[0];
        }
        model.select_output_outlets(&[y]).unwrap();
        model
    }

    #[test]
    fn linear_matches_tracts_product_and_fuses_its_adds() {
        for (m, k, n, expr, bias, residual) in [
            (73, 64, 576, "amk,kn->mn", false, false),
            (73, 64, 64, "amk,kn->amn", true, true),
            (7, 3, 5, "amk,kn->amn", true, false),
            (1, 128, 64, "amk,kn->amn", false, true),
        ] {
            let model = linear_model(m, k, n, expr, bias, residual);
            let x: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let x = Tensor::from_shape(&[1, m, k], &x).unwrap();
            let out_shape = model
                .output_fact(0)
                .unwrap()
                .shape
                .as_concrete()
                .unwrap()
                .to_vec();
            let r: Vec<f32> = (0..m * n).map(|i| (i % 7) as f32 * 0.1).collect();
            let r = Tensor::from_shape(&out_shape, &r).unwrap();
            let inputs: TVec<TValue> = if residual {
                tvec![x.into_tvalue(), r.into_tvalue()]
            } else {
                tvec![x.into_tvalue()]
            };
            let run = |ops: FastOps| {
                let mut model = model.clone();
                let swapped = ops.rewrite_linear(&mut model).unwrap();
                model.optimize().unwrap();
                let nodes: Vec<String> = model
                    .nodes()
                    .iter()
                    .map(|n| n.op().name().to_string())
                    .collect();
                let plan = model.into_runnable().unwrap();
                let out = plan.run(inputs.clone()).unwrap();
                let out = out[0]
                    .try_as_plain_ram()
                    .unwrap()
                    .as_slice::<f32>()
                    .unwrap()
                    .to_vec();
                (swapped, nodes, out)
            };
            let (none, _, want) = run(FastOps::NONE);
            let (swapped, nodes, got) = run(FastOps::ALL);
            assert_eq!(
                (none, swapped),
                (0, 1),
                "{expr} {m} {k} {n} {bias} {residual}"
            );
            // The adds went into our op: no binary op is left.
            assert!(!nodes.iter().any(|n| n == "Add"), "{expr}: {nodes:?}");
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                    "{expr}: {g} vs {w}"
                );
            }
        }
    }

    /// The shipped model's stage 1, decluttered, under tract's ops and with
    /// our attention core: three of four layers swapped (the last one's
    /// softmax gives the attention map too), the same outputs.
    #[test]
    fn the_attention_core_matches_tracts_on_the_shipped_stage() {
        let path = format!(
            "{}/reference/follow_lane/stage1.onnx",
            env!("CARGO_MANIFEST_DIR")
        );
        let mut m = FastOps::NONE.framework().model_for_path(path).unwrap();
        m.set_input_fact(0, f32::fact([1usize, 72, 64]).into())
            .unwrap();
        m.set_input_fact(1, f32::fact([1usize, 4]).into()).unwrap();
        let model = m.into_typed().unwrap().into_decluttered().unwrap();
        let features: Vec<f32> = (0..72 * 64)
            .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
            .collect();
        let inputs = tvec![
            Tensor::from_shape(&[1, 72, 64], &features)
                .unwrap()
                .into_tvalue(),
            Tensor::from_shape(&[1, 4], &[3.0f32, 0.0, 0.0, 0.0])
                .unwrap()
                .into_tvalue(),
        ];
        let run = |ops: FastOps| {
            let mut model = model.clone();
            let n = ops.rewrite_attention(&mut model).unwrap();
            model.optimize().unwrap();
            let out = model.into_runnable().unwrap().run(inputs.clone()).unwrap();
            let out: Vec<Vec<f32>> = out
                .iter()
                .map(|o| {
                    o.try_as_plain_ram()
                        .unwrap()
                        .as_slice::<f32>()
                        .unwrap()
                        .to_vec()
                })
                .collect();
            (n, out)
        };
        let (none, want) = run(FastOps::NONE);
        let only = FastOps {
            attention: true,
            ..FastOps::NONE
        };
        let (swapped, got) = run(only);
        assert_eq!((none, swapped), (0, 3));
        for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
            assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
        }
    }

    #[test]
    fn a_softmax_over_another_axis_keeps_tracts_op() {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([4, 6])).unwrap();
        let y = model
            .wire_node(
                "sm",
                Softmax::new(tvec![0], None, SoftmaxKind::Softmax),
                &[x],
            )
            .unwrap();
        model.select_output_outlets(&y).unwrap();
        assert_eq!(FastOps::ALL.rewrite(&mut model).unwrap(), 0);
        assert_eq!(FastOps::NONE.rewrite(&mut model).unwrap(), 0);
    }
}
